// The human-readable output of `polarig`, pinned down line by line.

#include "polarig/cli/format.h"

#include <gtest/gtest.h>

#include <cstdlib>
#include <ctime>

#include "polarig/cli/app.h"

namespace polarig::cli {
namespace {

using nlohmann::json;

TEST(CliFormat, ScalarText) {
  EXPECT_EQ(scalarText(json()), "-");
  EXPECT_EQ(scalarText("x-"), "x-");
  EXPECT_EQ(scalarText(true), "yes");
  EXPECT_EQ(scalarText(false), "no");
  EXPECT_EQ(scalarText(42), "42");
  EXPECT_EQ(scalarText(json::array({"a", "b"})), "a, b");
  EXPECT_EQ(scalarText(json::array()), "-");
  EXPECT_EQ(scalarText(json::array({json::object({{"a", 1}})})), "(1 items)");
  EXPECT_EQ(scalarText(json({{"fw", "1.2"}, {"serial", "A 1"}})), "fw=1.2 serial=\"A 1\"");
}

TEST(CliFormat, KeyValuesAreAligned) {
  EXPECT_EQ(formatKeyValues({{"state", "idle"}, {"status_uid", "7"}}),
            "state:      idle\n"
            "status_uid: 7\n");
}

TEST(CliFormat, FlattenUsesDottedKeys) {
  const KeyValues kv = flatten(json({{"counters", {{"takes_complete", 3}}}, {"take", nullptr}}));
  ASSERT_EQ(kv.size(), 2u);
  EXPECT_EQ(kv[0], (std::pair<std::string, std::string>("counters.takes_complete", "3")));
  EXPECT_EQ(kv[1], (std::pair<std::string, std::string>("take", "-")));
}

TEST(CliFormat, TableColumnsPadToWidestCell) {
  EXPECT_EQ(formatTable({"ID", "STATE"}, {{"cam0", "ok"}, {"polarizer", "fault"}}),
            "ID         STATE\n"
            "cam0       ok\n"
            "polarizer  fault\n");
}

TEST(CliFormat, DevicesTableKeepsExtraFields) {
  const json r = {{"devices",
                   {{{"id", "cam0"}, {"kind", "camera"}, {"backend", "sim"}, {"state", "ok"}},
                    {{"id", "pol0"},
                     {"kind", "polarizer"},
                     {"backend", "sim"},
                     {"state", "fault"},
                     {"info", {{"fw", "2"}}}}}}};
  EXPECT_EQ(formatDevices(r),
            "ID    KIND       BACKEND  STATE  INFO\n"
            "cam0  camera     sim      ok     -\n"
            "pol0  polarizer  sim      fault  fw=2\n");
  EXPECT_EQ(formatDevices(json({{"devices", json::array()}})), "no devices\n");
}

TEST(CliFormat, RigStatus) {
  const json r = {
      {"state", "capturing"},
      {"session", {{"session_id", "s1"}, {"subject", "emily"}, {"path", "/data/s1"}, {"takes", 2}}},
      {"take", {{"take_id", "t3"}, {"expression", "smile"}, {"shot", 7}, {"shots", 15}}},
      {"queue", {{"items", 0}, {"running", false}}},
      {"counters", {{"frames_written", 120}, {"takes_complete", 2}}},
      {"status_uid", "u9"}};
  EXPECT_EQ(formatRigStatus(r),
            "state:                   capturing\n"
            "session:                 emily (s1), 2 takes\n"
            "session.path:            /data/s1\n"
            "take:                    smile shot 7/15 (t3)\n"
            "counters.frames_written: 120\n"
            "counters.takes_complete: 2\n"
            "queue.items:             0\n"
            "queue.running:           no\n"
            "status_uid:              u9\n");
}

TEST(CliFormat, RigStatusIdle) {
  const std::string s =
      formatRigStatus(json({{"state", "idle"}, {"session", nullptr}, {"take", nullptr}}));
  EXPECT_EQ(s,
            "state:   idle\n"
            "session: -\n"
            "take:    -\n");
}

TEST(CliFormat, RigInfoListsDevicesAsTable) {
  const json r = {
      {"name", "stage-a"},
      {"version", "0.1.0"},
      {"api", 1},
      {"sim", true},
      {"protocols", {"full15", "quick3"}},
      {"devices", {{{"id", "cam0"}, {"kind", "camera"}, {"backend", "sim"}, {"state", "ok"}}}}};
  EXPECT_EQ(formatRigInfo(r),
            "name:      stage-a\n"
            "version:   0.1.0\n"
            "api:       1\n"
            "sim:       yes\n"
            "protocols: full15, quick3\n"
            "\n"
            "devices:\n"
            "ID    KIND    BACKEND  STATE\n"
            "cam0  camera  sim      ok\n");
}

TEST(CliFormat, Sessions) {
  const json r = {{"sessions",
                   {{{"session_id", "s1"},
                     {"subject", "emily"},
                     {"path", "/d/s1"},
                     {"takes", 4},
                     {"closed", true}}}}};
  EXPECT_EQ(formatSessions(r),
            "SESSION_ID  SUBJECT  TAKES  CLOSED  PATH\n"
            "s1          emily    4      yes     /d/s1\n");
  EXPECT_EQ(formatSessions(json({{"sessions", json::array()}})), "no sessions\n");
}

TEST(CliFormat, Queue) {
  const json r = {
      {"running", true},
      {"current", "q2"},
      {"items",
       {{{"item_id", "q1"}, {"expression", "neutral"}},
        {{"item_id", "q2"}, {"expression", "smile"}, {"hold", true}, {"prompt", "Big smile"}}}}};
  EXPECT_EQ(formatQueue(r),
            "running: yes\n"
            "current: q2\n"
            "\n"
            "ITEM_ID  EXPRESSION  PROTOCOL  HOLD  PROMPT\n"
            "q1       neutral     -         -     -\n"
            "q2       smile       -         yes   Big smile\n");
  EXPECT_EQ(formatQueue(json({{"running", false}, {"current", nullptr}, {"items", json::array()}})),
            "running: no\n"
            "current: -\n"
            "queue empty\n");
}

TEST(CliFormat, TakeOutcomeCountsShotEntries) {
  const json r = {{"take_id", "t1"},
                  {"status", "complete"},
                  {"path", "/d/s1/takes/001-smile"},
                  {"shots", json::array({json::object(), json::object()})},
                  {"qc", {{"dropped", 0}}}};
  EXPECT_EQ(formatTakeOutcome(r),
            "take_id:    t1\n"
            "status:     complete\n"
            "path:       /d/s1/takes/001-smile\n"
            "shots:      2\n"
            "qc.dropped: 0\n");
}

TEST(CliFormat, EmptyResultIsOk) { EXPECT_EQ(formatResult(json::object()), "ok\n"); }

TEST(CliFormat, GenericResultTablesArraysOfObjects) {
  const json r = {{"session_id", "s1"}, {"takes", {{{"take_id", "t1"}, {"status", "complete"}}}}};
  EXPECT_EQ(formatResult(r),
            "session_id: s1\n"
            "\n"
            "takes:\n"
            "STATUS    TAKE_ID\n"
            "complete  t1\n");
}

TEST(CliFormat, EventLine) {
  ::setenv("TZ", "UTC", 1);
  ::tzset();
  const json ev = {{"seq", 42},
                   {"time", 1797000000.25},
                   {"type", "shot.completed"},
                   {"take_id", "t1"},
                   {"shot", 3},
                   {"pattern", "x-"},
                   {"polarization", "cross"},
                   {"frames", {{{"camera", "cam0"}}, {{"camera", "cam1"}}}}};
  EXPECT_EQ(
      formatEvent(ev),
      "14:40:00.250 #42 shot.completed frames=2 pattern=x- polarization=cross shot=3 take_id=t1");
  EXPECT_EQ(formatEvent(json({{"seq", 1},
                              {"time", "2026-12-12T14:38:00Z"},
                              {"type", "queue.holding"},
                              {"prompt", "Big smile, eyes open"}})),
            "2026-12-12T14:38:00Z #1 queue.holding prompt=\"Big smile, eyes open\"");
}

TEST(CliFormat, EventTimeAcceptsNanoseconds) {
  ::setenv("TZ", "UTC", 1);
  ::tzset();
  EXPECT_EQ(formatEventTime(json(1797000000250000000LL)), "14:40:00.250");
  EXPECT_EQ(formatEventTime(json()), "-");
  EXPECT_NEAR(eventTimeSeconds(json("2026-12-12T14:38:00.5Z")) -
                  eventTimeSeconds(json("2026-12-12T14:37:59Z")),
              1.5, 1e-9);
  EXPECT_LT(eventTimeSeconds(json("yesterday")), 0.0);
}

TEST(CliFormat, ProgressBar) {
  EXPECT_EQ(formatProgressBar(7, 15, "x-", "cross", 132), "[#######........] 7/15 x-/cross 132 ms");
  EXPECT_EQ(formatProgressBar(15, 15, "full", "parallel", 90),
            "[###############] 15/15 full/parallel 90 ms");
  EXPECT_EQ(formatProgressBar(0, 15, "", "", -1), "[...............] 0/15");
  EXPECT_EQ(formatProgressBar(3, 0, "x+", "", 5, 4), "[....] 3/? x+ 5 ms");
}

TEST(CliFormat, ShotLine) {
  EXPECT_EQ(formatShotLine(7, 15, "x-", "cross"), "shot 7/15 x- cross");
  EXPECT_EQ(formatShotLine(1, -1, "x-", ""), "shot 1/? x-");
}

TEST(CliFormat, PatternName) {
  EXPECT_EQ(patternName("y+"), "y+");
  EXPECT_EQ(patternName(json({{"name", "full"}, {"leds", 150}})), "full");
  EXPECT_EQ(patternName(json()), "");
}

TEST(CliFormat, RpcError) {
  RpcError e;
  e.code = -32602;
  e.message = "Subject names are 1-64 characters of A-Z a-z 0-9 . _ -.";
  e.data = {{"reason", "invalid_name"}, {"field", "subject"}};
  EXPECT_EQ(formatRpcError(e),
            "polarig: Subject names are 1-64 characters of A-Z a-z 0-9 . _ -. (invalid_name)");
  RpcError bare;
  bare.code = -32603;
  bare.message = "Internal error.";
  EXPECT_EQ(formatRpcError(bare), "polarig: Internal error. (code -32603)");
}

TEST(CliFormat, RetakeAdvice) {
  EXPECT_EQ(retakeAdvice(json({{"retake_advised", true}, {"reason", "subject moved"}})),
            "retake advised: subject moved");
  EXPECT_EQ(retakeAdvice(json({{"retake_advised", false}})), "");
  EXPECT_EQ(retakeAdvice(json(
                {{"metrics", {{"retake_advised", true}, {"retake_reasons", {"blur", "motion"}}}}})),
            "retake advised: blur, motion");
  EXPECT_EQ(retakeAdvice(json({{"retake", {{"advised", true}, {"reason", "clipped"}}}})),
            "retake advised: clipped");
  EXPECT_EQ(retakeAdvice(json()), "");
}

TEST(CliApp, ExitCodes) {
  CallResult r;
  r.status = ClientStatus::kRpcError;
  r.error.code = -32001;
  r.error.data = {{"reason", "busy"}};
  EXPECT_EQ(exitCodeFor(r), kExitRpcError);
  r.error.data = {{"reason", "timeout"}};
  EXPECT_EQ(exitCodeFor(r), kExitTimeout);
  r.status = ClientStatus::kTimeout;
  EXPECT_EQ(exitCodeFor(r), kExitTimeout);
  r.status = ClientStatus::kConnectFailed;
  EXPECT_EQ(exitCodeFor(r), kExitNoDaemon);
  r.status = ClientStatus::kClosed;
  EXPECT_EQ(exitCodeFor(r), kExitNoDaemon);
  r.status = ClientStatus::kInterrupted;
  EXPECT_EQ(exitCodeFor(r), kExitInterrupted);
}

TEST(CliApp, LockKeyIsAddedUnlessPresent) {
  EXPECT_EQ(withLockKey(json::object(), "k1"), json({{"lock_key", "k1"}}));
  EXPECT_EQ(withLockKey(json({{"lock_key", "mine"}}), "k1"), json({{"lock_key", "mine"}}));
  EXPECT_EQ(withLockKey(json(), ""), json::object());
}

}  // namespace
}  // namespace polarig::cli
