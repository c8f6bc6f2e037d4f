#include "polarig/storage/session_store.h"

#include <sys/stat.h>

#include <chrono>
#include <condition_variable>
#include <fstream>
#include <mutex>
#include <regex>
#include <thread>

#include <gtest/gtest.h>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "polarig/common/files.h"
#include "storage_test_util.h"

namespace polarig::storage {
namespace {

namespace fs = std::filesystem;

using nlohmann::json;
using test::makeFrame;
using test::ScratchDir;

constexpr int kW = 16, kH = 12, kBits = 12;

json readJsonFile(const fs::path& p) {
  auto text = readFile(p);
  EXPECT_TRUE(text) << p;
  return text ? json::parse(*text) : json();
}

// Blocks writes of frames whose path contains `pattern` until opened.
struct Gate {
  std::mutex m;
  std::condition_variable cv;
  std::string pattern;
  bool open = true;
  void hold(const std::string& p) {
    std::lock_guard<std::mutex> g(m);
    pattern = p;
    open = false;
  }
  void release() {
    {
      std::lock_guard<std::mutex> g(m);
      open = true;
    }
    cv.notify_all();
  }
  void beforeWrite(const fs::path& path) {
    std::unique_lock<std::mutex> lk(m);
    if (pattern.empty() || path.string().find(pattern) == std::string::npos) return;
    cv.wait(lk, [this] { return open; });
  }
};

class StoreTest : public ::testing::Test {
 protected:
  StoreTest()
      : pool_(drivers::BufferPool::create(64, kW * kH * 2)),
        writer_(FrameWriter::Options{FrameFormat::Pgm, 2, true,
                                     [this](const fs::path& p) { gate_.beforeWrite(p); }}),
        store_(dir_.path() / "root", writer_) {}

  fs::path root() const { return dir_.path() / "root"; }

  TakeHeader header(const std::string& expression) const {
    TakeHeader h;
    h.expression = expression;
    h.protocol = {{"name", "test-2"},
                  {"shots", {{{"pattern", "dark"}, {"polarization", "cross"}},
                             {{"pattern", "full"}, {"polarization", "cross"}}}}};
    h.leds = json::array({{0.0, 1.0, 0.0}});
    h.cameras = json::array();
    for (const char* id : {"cam0", "cam1"}) {
      h.cameras.push_back({{"id", id}, {"width", kW}, {"height", kH}, {"pixel_format", "Mono16"},
                           {"bit_depth", kBits}, {"black_level", 0},
                           {"intrinsics", {{"fx", 1}, {"fy", 1}, {"cx", 0}, {"cy", 0}}},
                           {"rotation", {1, 0, 0, 0, 1, 0, 0, 0, 1}},
                           {"translation", {0, 0, 0}}});
    }
    h.plan = {{"duration_ns", 100}};
    h.extra = {{"provenance", {{"daemon", "test"}}}, {"status", "must not win"}};
    return h;
  }

  TakeRecorder::ShotIn shot(int index, const std::string& pattern, const std::string& pol,
                            std::vector<std::string> cams = {"cam0", "cam1"}) {
    TakeRecorder::ShotIn s;
    s.index = index;
    s.pattern = pattern;
    s.polarization = pol;
    char stem[64];
    std::snprintf(stem, sizeof stem, "%02d_%s_%s", index, pattern.c_str(), pol.c_str());
    s.file_stem = stem;
    s.trigger_time_ns = 5000 + index;
    s.timing = {{"planned_offset_ns", 10 * index}, {"skew_ns", 3}, {"index", 999}};
    for (const auto& c : cams) s.frames.push_back(makeFrame(pool_, c, kW, kH, kBits, index));
    return s;
  }

  std::unique_ptr<TakeRecorder> begin(const std::string& expression) {
    auto r = store_.beginTake(header(expression));
    EXPECT_TRUE(r) << (r ? "" : r.error().message);
    return r ? std::move(r).value() : nullptr;
  }

  ScratchDir dir_;
  Gate gate_;
  std::shared_ptr<drivers::BufferPool> pool_;
  FrameWriter writer_;
  SessionStore store_;
};

// Every frame a take.json on disk names is complete: present, final name,
// the size recorded.
void expectManifestOnlyNamesCompleteFrames(const fs::path& take_dir) {
  const json m = readJsonFile(take_dir / "take.json");
  for (const auto& s : m["shots"]) {
    for (const auto& f : s["frames"]) {
      const fs::path p = take_dir / f["file"].get<std::string>();
      ASSERT_TRUE(fs::exists(p)) << p;
      EXPECT_EQ(fs::file_size(p), f["bytes"].get<std::uint64_t>()) << p;
    }
  }
}

TEST_F(StoreTest, InitCreatesRootAndListsNothing) {
  ASSERT_TRUE(store_.init());
  EXPECT_TRUE(fs::is_directory(root()));
  EXPECT_TRUE(store_.listSessions(std::nullopt).empty());
  // The write probe is gone; the lock that makes the root this store's stays.
  EXPECT_EQ(test::filesUnder(root()), std::set<std::string>{"polarigd.lock"});
  EXPECT_EQ(test::entriesUnder(root()), 1u);
}

TEST_F(StoreTest, UnwritableRootIsAStorageErrorNamingThePath) {
  // Running as root ignores permissions, so a path under a regular file is
  // what reliably cannot be created.
  const fs::path file = dir_.path() / "a-file";
  std::ofstream(file) << "x";
  FrameWriter w({});
  SessionStore bad(file / "sub", w);
  Status st = bad.init();
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().code, ErrorCode::Storage);
  EXPECT_EQ(st.error().reason, "io_error");
  EXPECT_NE(st.error().message.find((file / "sub").string()), std::string::npos)
      << st.error().message;
}

TEST_F(StoreTest, OpenCloseGetList) {
  ASSERT_TRUE(store_.init());
  auto info = store_.openSession("emily", {{"operator", "sam"}, {"notes", "first"}, {"rig", "A"}});
  ASSERT_TRUE(info) << info.error().message;
  EXPECT_TRUE(std::regex_match(info->session_id, std::regex(R"(\d{8}T\d{6}Z-[0-9a-f]{4})")))
      << info->session_id;
  EXPECT_EQ(info->subject, "emily");
  EXPECT_EQ(info->path, root() / "emily" / info->session_id);
  EXPECT_TRUE(info->path.is_absolute());
  EXPECT_FALSE(info->closed);

  auto second = store_.openSession("bob", json::object());
  ASSERT_FALSE(second);
  EXPECT_EQ(second.error().code, ErrorCode::NotAllowed);
  EXPECT_EQ(second.error().reason, "session_open");
  EXPECT_FALSE(fs::exists(root() / "bob"));

  json m = readJsonFile(info->path / "session.json");
  EXPECT_EQ(m["format"], "polarig.session/1");
  EXPECT_EQ(m["session_id"], info->session_id);
  EXPECT_EQ(m["subject"], "emily");
  EXPECT_EQ(m["operator"], "sam");
  EXPECT_EQ(m["notes"], "first");
  EXPECT_EQ(m["rig"], "A");
  EXPECT_TRUE(m["opened_at"].is_string());
  EXPECT_TRUE(m["closed_at"].is_null());
  EXPECT_EQ(m["closed"], false);
  EXPECT_EQ(m["takes"], json::array());
  EXPECT_EQ(store_.sessionManifest(std::nullopt).value(), m);
  EXPECT_EQ(store_.sessionManifest(info->session_id).value(), m);
  ASSERT_TRUE(store_.current());
  EXPECT_EQ(store_.current()->session_id, info->session_id);

  auto closed = store_.closeSession();
  ASSERT_TRUE(closed);
  EXPECT_TRUE(closed->closed);
  EXPECT_FALSE(store_.current());
  m = readJsonFile(info->path / "session.json");
  EXPECT_EQ(m["closed"], true);
  EXPECT_TRUE(m["closed_at"].is_string());
  auto again = store_.closeSession();
  ASSERT_FALSE(again);
  EXPECT_EQ(again.error().reason, "no_session");
  auto none = store_.sessionManifest(std::nullopt);
  ASSERT_FALSE(none);
  EXPECT_EQ(none.error().reason, "no_session");

  auto bob = store_.openSession("bob", json::object());
  ASSERT_TRUE(bob);
  EXPECT_NE(bob->session_id, info->session_id);

  // A later daemon run sees both, from disk.
  FrameWriter w({});
  SessionStore later(root(), w);
  ASSERT_TRUE(later.init());  // recovery marks bob's session closed
  auto all = later.listSessions(std::nullopt);
  ASSERT_EQ(all.size(), 2u);
  EXPECT_EQ(all[0].session_id, info->session_id);
  EXPECT_TRUE(all[0].closed);
  EXPECT_EQ(all[1].session_id, bob->session_id);
  auto emily = later.listSessions(std::string("emily"));
  ASSERT_EQ(emily.size(), 1u);
  EXPECT_EQ(emily[0].subject, "emily");
  EXPECT_TRUE(later.listSessions(std::string("nobody")).empty());
  EXPECT_TRUE(later.listSessions(std::string("../root")).empty());
  auto got = later.sessionManifest(info->session_id);
  ASSERT_TRUE(got);
  EXPECT_EQ((*got)["operator"], "sam");
  auto missing = later.sessionManifest(std::string("20000101T000000Z-0000"));
  ASSERT_FALSE(missing);
  EXPECT_EQ(missing.error().code, ErrorCode::NotFound);
  EXPECT_EQ(missing.error().reason, "no_such_session");
  EXPECT_EQ(later.sessionManifest(std::string("../../etc")).error().reason, "no_such_session");
}

TEST_F(StoreTest, InvalidNamesNeverCreateAnything) {
  ASSERT_TRUE(store_.init());
  for (const std::string& bad : std::vector<std::string>{"", "../evil", "a/b", "..", ".", ".hidden", "-dash", "sp ace",
                                std::string(65, 'a'), std::string("nul\0x", 5)}) {
    auto r = store_.openSession(bad, json::object());
    ASSERT_FALSE(r) << bad;
    EXPECT_EQ(r.error().code, ErrorCode::InvalidParams) << bad;
    EXPECT_EQ(r.error().reason, "invalid_name") << bad;
    EXPECT_EQ(r.error().field, "subject");
  }
  EXPECT_EQ(test::filesUnder(root()), std::set<std::string>{"polarigd.lock"});
  EXPECT_EQ(test::entriesUnder(dir_.path()), 2u);  // only root itself and its lock

  auto info = store_.openSession("emily", json::object());
  ASSERT_TRUE(info);
  for (const std::string& bad : std::vector<std::string>{"", "../x", "a/b", "..", ".smile"}) {
    auto r = store_.beginTake(header(bad));
    ASSERT_FALSE(r) << bad;
    EXPECT_EQ(r.error().reason, "invalid_name");
    EXPECT_EQ(r.error().field, "expression");
  }
  EXPECT_FALSE(fs::exists(info->path / "takes"));
  auto h = header("smile");
  h.cameras[1]["id"] = "../cam";
  auto r = store_.beginTake(h);
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().reason, "invalid_name");
  EXPECT_FALSE(fs::exists(info->path / "takes"));
  EXPECT_EQ(test::filesUnder(dir_.path()),
            (std::set<std::string>{"root/polarigd.lock", "root/emily/" + info->session_id + "/session.json"}));
}

TEST_F(StoreTest, BeginTakeNeedsASession) {
  ASSERT_TRUE(store_.init());
  auto r = store_.beginTake(header("smile"));
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, ErrorCode::NotAllowed);
  EXPECT_EQ(r.error().reason, "no_session");
}

TEST_F(StoreTest, TakesAreNumberedInTheSession) {
  ASSERT_TRUE(store_.init());
  auto info = store_.openSession("emily", json::object());
  ASSERT_TRUE(info);
  std::vector<std::string> ids;
  for (const char* e : {"smile", "smile", "neutral"}) {
    auto rec = begin(e);
    ASSERT_TRUE(rec);
    ids.push_back(rec->takeId());
    EXPECT_EQ(rec->path(), info->path / "takes" / rec->takeId());
    EXPECT_TRUE(fs::is_directory(rec->path() / "frames" / "cam0"));
    EXPECT_TRUE(fs::is_directory(rec->path() / "frames" / "cam1"));
    ASSERT_TRUE(rec->finish("complete", json::object()));
  }
  EXPECT_EQ(ids, (std::vector<std::string>{"001-smile", "002-smile", "003-neutral"}));
  const json m = readJsonFile(info->path / "session.json");
  ASSERT_EQ(m["takes"].size(), 3u);
  EXPECT_EQ(m["takes"][1],
            (json{{"take_id", "002-smile"}, {"expression", "smile"}, {"status", "complete"},
                  {"path", "takes/002-smile"}}));
  EXPECT_EQ(store_.current()->takes, 3);
  auto p = store_.takePath("002-smile");
  ASSERT_TRUE(p);
  EXPECT_EQ(*p, info->path / "takes" / "002-smile");
  EXPECT_EQ(store_.takePath("004-smile").error().reason, "no_such_take");
  EXPECT_EQ(store_.takePath("../001-smile").error().code, ErrorCode::NotFound);

  // Still found after the session is closed (capture.wait after session.close).
  ASSERT_TRUE(store_.closeSession());
  auto after = store_.takePath("003-neutral");
  ASSERT_TRUE(after);
  EXPECT_EQ(*after, info->path / "takes" / "003-neutral");
}

TEST_F(StoreTest, FirstTakeManifestHasTheSpecFields) {
  ASSERT_TRUE(store_.init());
  auto info = store_.openSession("emily", json::object());
  ASSERT_TRUE(info);
  auto rec = begin("smile");
  ASSERT_TRUE(rec);
  const json m = readJsonFile(rec->path() / "take.json");
  EXPECT_EQ(m["format"], "polarig.take/1");
  EXPECT_EQ(m["take_id"], "001-smile");
  EXPECT_EQ(m["expression"], "smile");
  EXPECT_EQ(m["session_id"], info->session_id);
  EXPECT_EQ(m["subject"], "emily");
  EXPECT_EQ(m["status"], "capturing");
  EXPECT_EQ(m["protocol"]["name"], "test-2");
  EXPECT_EQ(m["leds"].size(), 1u);
  EXPECT_EQ(m["cameras"][0]["id"], "cam0");
  EXPECT_EQ(m["plan"]["duration_ns"], 100);
  EXPECT_TRUE(m["started_at"].is_string());
  EXPECT_TRUE(m["ended_at"].is_null());
  EXPECT_EQ(m["shots"], json::array());
  EXPECT_EQ(m["provenance"]["daemon"], "test");
  EXPECT_EQ(rec->manifest(), m);
  const json s = readJsonFile(info->path / "session.json");
  EXPECT_EQ(s["takes"][0]["status"], "capturing");

  auto busy = store_.closeSession();
  ASSERT_FALSE(busy);
  EXPECT_EQ(busy.error().reason, "busy");
  ASSERT_TRUE(rec->finish("aborted", json::object()));
  EXPECT_TRUE(store_.closeSession());
}

TEST_F(StoreTest, ShotsAreStoredInOrderAndOnlyCompleteFramesAreNamed) {
  ASSERT_TRUE(store_.init());
  ASSERT_TRUE(store_.openSession("emily", json::object()));
  auto rec = begin("smile");
  ASSERT_TRUE(rec);
  const fs::path take = rec->path();
  std::mutex m;
  std::vector<json> stored;
  const std::vector<std::pair<std::string, std::string>> shots = {
      {"dark", "cross"}, {"xp", "cross"}, {"xm", "parallel"}, {"full", "parallel"}};
  for (int i = 0; i < static_cast<int>(shots.size()); ++i) {
    rec->addShot(shot(i, shots[i].first, shots[i].second),
                 [&, i](const json& entry, const std::optional<Error>& err) {
                   EXPECT_FALSE(err);
                   // Called only once take.json on disk names the shot.
                   const json on_disk = readJsonFile(take / "take.json");
                   EXPECT_GE(on_disk["shots"].size(), static_cast<std::size_t>(i + 1));
                   expectManifestOnlyNamesCompleteFrames(take);
                   std::lock_guard<std::mutex> g(m);
                   stored.push_back(entry);
                 });
  }
  rec->annotate({{"qc", {{"motion", 0.01}}}, {"shots", "must not win"}});
  ASSERT_TRUE(rec->finish("complete", {{"timing", {{"total_ms", 12.5}}}}));
  EXPECT_EQ(pool_->inUse(), 0u);

  ASSERT_EQ(stored.size(), 4u);
  for (int i = 0; i < 4; ++i) EXPECT_EQ(stored[static_cast<std::size_t>(i)]["index"], i);
  const json mf = readJsonFile(take / "take.json");
  EXPECT_EQ(mf["status"], "complete");
  EXPECT_TRUE(mf["ended_at"].is_string());
  EXPECT_EQ(mf["qc"]["motion"], 0.01);
  EXPECT_EQ(mf["timing"]["total_ms"], 12.5);
  ASSERT_EQ(mf["shots"].size(), 4u);
  const json& s0 = mf["shots"][0];
  EXPECT_EQ(s0["index"], 0);
  EXPECT_EQ(s0["pattern"], "dark");
  EXPECT_EQ(s0["polarization"], "cross");
  EXPECT_EQ(s0["trigger_time_ns"], 5000);
  EXPECT_EQ(s0["planned_offset_ns"], 0);
  EXPECT_EQ(s0["skew_ns"], 3);
  ASSERT_EQ(s0["frames"].size(), 2u);
  EXPECT_EQ(s0["frames"][0]["camera"], "cam0");
  EXPECT_EQ(s0["frames"][0]["file"], "frames/cam0/00_dark_cross.pgm");
  EXPECT_EQ(s0["frames"][1]["file"], "frames/cam1/00_dark_cross.pgm");
  EXPECT_EQ(s0["frames"][0]["timestamp_ns"], 1000);
  EXPECT_EQ(mf["shots"][2]["frames"][1]["file"], "frames/cam1/02_xm_parallel.pgm");
  expectManifestOnlyNamesCompleteFrames(take);

  const cv::Mat img = cv::imread((take / "frames/cam1/03_full_parallel.pgm").string(),
                                 cv::IMREAD_UNCHANGED);
  ASSERT_EQ(img.type(), CV_16UC1);
  EXPECT_EQ(img.at<std::uint16_t>(0, 1), test::fakePixel(1, 3, kBits));

  // No temporaries, nothing unexpected.
  std::set<std::string> expected = {"take.json"};
  for (const auto& s : mf["shots"])
    for (const auto& f : s["frames"]) expected.insert(f["file"].get<std::string>());
  EXPECT_EQ(test::filesUnder(take), expected);
  EXPECT_FALSE(test::anyTempFile(root()));
  const json sess = readJsonFile(take.parent_path().parent_path() / "session.json");
  EXPECT_EQ(sess["takes"][0]["status"], "complete");
}

TEST_F(StoreTest, OutOfOrderCompletionKeepsCaptureOrder) {
  ASSERT_TRUE(store_.init());
  ASSERT_TRUE(store_.openSession("emily", json::object()));
  auto rec = begin("smile");
  ASSERT_TRUE(rec);
  const fs::path take = rec->path();
  gate_.hold("00_dark");
  std::mutex m;
  std::vector<int> order;
  auto record = [&](const json& entry, const std::optional<Error>& err) {
    EXPECT_FALSE(err);
    std::lock_guard<std::mutex> g(m);
    order.push_back(entry["index"].get<int>());
  };
  rec->addShot(shot(0, "dark", "cross", {"cam0"}), record);
  rec->addShot(shot(1, "xp", "cross", {"cam0"}), record);
  // Shot 1's frame reaches the disk while shot 0's is held back.
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(10);
  while (writer_.framesWritten() < 1 && std::chrono::steady_clock::now() < deadline) {
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  ASSERT_EQ(writer_.framesWritten(), 1u);
  EXPECT_TRUE(fs::exists(take / "frames/cam0/01_xp_cross.pgm"));
  std::this_thread::sleep_for(std::chrono::milliseconds(20));
  {
    std::lock_guard<std::mutex> g(m);
    EXPECT_TRUE(order.empty());
  }
  EXPECT_EQ(readJsonFile(take / "take.json")["shots"], json::array());
  EXPECT_EQ(rec->manifest()["shots"], json::array());

  gate_.release();
  ASSERT_TRUE(rec->finish("complete", json::object()));
  EXPECT_EQ(order, (std::vector<int>{0, 1}));
  const json mf = readJsonFile(take / "take.json");
  ASSERT_EQ(mf["shots"].size(), 2u);
  EXPECT_EQ(mf["shots"][0]["index"], 0);
  EXPECT_EQ(mf["shots"][1]["index"], 1);
}

TEST_F(StoreTest, ReshootGetsASuffixAndSupersedesTheEarlierShot) {
  ASSERT_TRUE(store_.init());
  ASSERT_TRUE(store_.openSession("emily", json::object()));
  auto rec = begin("smile");
  ASSERT_TRUE(rec);
  rec->addShot(shot(5, "xp", "parallel"), nullptr);
  rec->addShot(shot(5, "xp", "parallel"), nullptr);
  rec->addShot(shot(5, "xp", "parallel"), nullptr);
  ASSERT_TRUE(rec->finish("complete", json::object()));
  const json mf = readJsonFile(rec->path() / "take.json");
  ASSERT_EQ(mf["shots"].size(), 3u);
  EXPECT_EQ(mf["shots"][0]["frames"][0]["file"], "frames/cam0/05_xp_parallel.pgm");
  EXPECT_EQ(mf["shots"][1]["frames"][0]["file"], "frames/cam0/05_xp_parallel_r1.pgm");
  EXPECT_EQ(mf["shots"][2]["frames"][1]["file"], "frames/cam1/05_xp_parallel_r2.pgm");
  EXPECT_EQ(mf["shots"][0]["superseded"], true);
  EXPECT_EQ(mf["shots"][1]["superseded"], true);
  EXPECT_FALSE(mf["shots"][2].contains("superseded"));
  expectManifestOnlyNamesCompleteFrames(rec->path());
  EXPECT_EQ(test::filesUnder(rec->path() / "frames").size(), 6u);
}

TEST_F(StoreTest, FrameWriteErrorLeavesTheShotOutAndIsReportedByFinish) {
  ASSERT_TRUE(store_.init());
  ASSERT_TRUE(store_.openSession("emily", json::object()));
  auto rec = begin("smile");
  ASSERT_TRUE(rec);
  rec->addShot(shot(0, "dark", "cross"), nullptr);
  ASSERT_TRUE(rec->finish("complete", json::object()));  // nothing failed
  auto rec2 = begin("smile");
  ASSERT_TRUE(rec2);
  fs::remove_all(rec2->path() / "frames" / "cam1");  // cam1's write will fail
  std::optional<Error> error;
  json failed_entry;
  rec2->addShot(shot(0, "dark", "cross"), [&](const json& e, const std::optional<Error>& err) {
    error = err;
    failed_entry = e;
  });
  rec2->addShot(shot(1, "xp", "cross", {"cam0"}), nullptr);
  Status st = rec2->finish("complete", json::object());
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().code, ErrorCode::Storage);
  EXPECT_NE(st.error().message.find("cam1"), std::string::npos) << st.error().message;
  ASSERT_TRUE(error);
  EXPECT_EQ(error->reason, "io_error");
  EXPECT_EQ(pool_->inUse(), 0u);
  const json mf = readJsonFile(rec2->path() / "take.json");
  ASSERT_EQ(mf["shots"].size(), 1u);  // only shot 1
  EXPECT_EQ(mf["shots"][0]["index"], 1);
  ASSERT_EQ(mf["failed_shots"].size(), 1u);
  EXPECT_EQ(mf["failed_shots"][0]["frames"].size(), 1u);  // cam0's frame stays named
  EXPECT_EQ(mf["failed_shots"][0]["frames"][0]["camera"], "cam0");
  EXPECT_EQ(mf["storage_error"]["reason"], "io_error");
  expectManifestOnlyNamesCompleteFrames(rec2->path());
  EXPECT_FALSE(test::anyTempFile(root()));
}

TEST_F(StoreTest, AttachmentsStayInsideTheTake) {
  ASSERT_TRUE(store_.init());
  ASSERT_TRUE(store_.openSession("emily", json::object()));
  auto rec = begin("smile");
  ASSERT_TRUE(rec);
  ASSERT_TRUE(rec->addAttachment("truth/cam0/normal.exr", "EXR"));
  auto bytes = readFile(rec->path() / "truth/cam0/normal.exr");
  ASSERT_TRUE(bytes);
  EXPECT_EQ(*bytes, "EXR");
  for (const std::string& bad : std::vector<std::string>{"../escape", "/abs/file", "truth/../../x", "take.json",
                                "frames/cam0/00_dark_cross.pgm", "", "truth/.."}) {
    Status st = rec->addAttachment(bad, "x");
    ASSERT_FALSE(st) << bad;
    EXPECT_EQ(st.error().code, ErrorCode::InvalidParams) << bad;
  }
  EXPECT_FALSE(fs::exists(rec->path().parent_path() / "escape"));
  EXPECT_FALSE(fs::exists(rec->path().parent_path().parent_path() / "x"));
  ASSERT_TRUE(rec->finish("complete", json::object()));
  const json mf = readJsonFile(rec->path() / "take.json");
  EXPECT_EQ(mf["attachments"],
            json::array({{{"file", "truth/cam0/normal.exr"}, {"bytes", 3}}}));
  EXPECT_EQ(mf["status"], "complete");
}

TEST_F(StoreTest, CrashRecoveryMarksCapturingTakesInterrupted) {
  ASSERT_TRUE(store_.init());
  auto info = store_.openSession("emily", json::object());
  ASSERT_TRUE(info);
  fs::path take;
  {
    auto rec = begin("smile");
    ASSERT_TRUE(rec);
    take = rec->path();
    rec->addShot(shot(0, "dark", "cross"), nullptr);
    ASSERT_TRUE(rec->finish("complete", json::object()));
  }
  // What a daemon killed mid-take leaves: take and session still "capturing",
  // the session still open, a temporary from a dead process.
  json t = readJsonFile(take / "take.json");
  t["status"] = "capturing";
  t["ended_at"] = nullptr;
  ASSERT_TRUE(writeFileAtomic(take / "take.json", t.dump(), false));
  json s = readJsonFile(info->path / "session.json");
  s["takes"][0]["status"] = "capturing";
  s["closed"] = false;
  ASSERT_TRUE(writeFileAtomic(info->path / "session.json", s.dump(), false));
  std::ofstream(take / "frames/cam0/.01_xp_cross.pgm.tmp.999999999.0") << "partial";

  FrameWriter w({});
  SessionStore restarted(root(), w);
  ASSERT_TRUE(restarted.init());
  const json t2 = readJsonFile(take / "take.json");
  EXPECT_EQ(t2["status"], "interrupted");
  EXPECT_EQ(t2["shots"], t["shots"]);  // frames stay named
  expectManifestOnlyNamesCompleteFrames(take);
  const json s2 = readJsonFile(info->path / "session.json");
  EXPECT_EQ(s2["takes"][0]["status"], "interrupted");
  EXPECT_EQ(s2["closed"], true);
  EXPECT_FALSE(test::anyTempFile(root()));
  EXPECT_FALSE(restarted.current());
  ASSERT_EQ(restarted.listSessions(std::nullopt).size(), 1u);
  EXPECT_TRUE(restarted.listSessions(std::nullopt)[0].closed);
}

TEST_F(StoreTest, RecorderDroppedWithoutFinishEndsInterrupted) {
  ASSERT_TRUE(store_.init());
  ASSERT_TRUE(store_.openSession("emily", json::object()));
  fs::path take;
  {
    auto rec = begin("smile");
    ASSERT_TRUE(rec);
    take = rec->path();
    rec->addShot(shot(0, "dark", "cross"), nullptr);
  }
  const json mf = readJsonFile(take / "take.json");
  EXPECT_EQ(mf["status"], "interrupted");
  EXPECT_EQ(mf["shots"].size(), 1u);
  EXPECT_EQ((store_.sessionManifest(std::nullopt).value())["takes"][0]["status"], "interrupted");
  EXPECT_TRUE(store_.closeSession());
}

TEST_F(StoreTest, FinishRejectsUnknownStatusAndSecondCall) {
  ASSERT_TRUE(store_.init());
  ASSERT_TRUE(store_.openSession("emily", json::object()));
  auto rec = begin("smile");
  ASSERT_TRUE(rec);
  EXPECT_EQ(rec->finish("done", json::object()).error().code, ErrorCode::InvalidParams);
  ASSERT_TRUE(rec->finish("failed", {{"error", {{"reason", "timeout"}}}}));
  EXPECT_EQ(rec->finish("complete", json::object()).error().reason, "take_finished");
  std::optional<Error> late;
  rec->addShot(shot(0, "dark", "cross"), [&](const json&, const std::optional<Error>& e) { late = e; });
  ASSERT_TRUE(late);
  EXPECT_EQ(late->reason, "take_finished");
  EXPECT_EQ(pool_->inUse(), 0u);
  EXPECT_EQ(readJsonFile(rec->path() / "take.json")["status"], "failed");
}

TEST_F(StoreTest, RecoveryLeavesNoTemporaryNoPendingQcAndNoUnnamedFrame) {
  ASSERT_TRUE(store_.init());
  auto info = store_.openSession("emily", json::object());
  ASSERT_TRUE(info);
  fs::path done, killed;
  {
    auto rec = begin("smile");
    ASSERT_TRUE(rec);
    done = rec->path();
    rec->addShot(shot(0, "dark", "cross"), nullptr);
    ASSERT_TRUE(rec->finish("complete", {{"qc", {{"state", "pending"}}}}));
  }
  {
    auto rec = begin("frown");
    ASSERT_TRUE(rec);
    killed = rec->path();
    rec->addShot(shot(0, "dark", "cross"), nullptr);
    ASSERT_TRUE(rec->finish("complete", json::object()));
  }
  // A daemon killed while reconstructing "smile" and while storing shot 1 of
  // "frown": a staging directory with a partial EXR, "frown" still
  // capturing with its space reserve, and shot 1's cam0 frame renamed into
  // place before the manifest named it.
  fs::create_directories(done / "recon/.cam0.tmp-Ab12Cd");
  std::ofstream(done / "recon/.cam0.tmp-Ab12Cd/normal.exr") << "partial";
  fs::create_directories(done / "recon/.cam1.tmp-Zz99Yy.old");
  json t = readJsonFile(killed / "take.json");
  t["status"] = "capturing";
  t["ended_at"] = nullptr;
  ASSERT_TRUE(writeFileAtomic(killed / "take.json", t.dump(), false));
  std::ofstream(killed / ".manifest-reserve") << std::string(4096, '\0');
  std::ofstream(killed / "frames/cam0/01_full_cross.pgm") << "P5\n16 12\n4095\n";
  json s = readJsonFile(info->path / "session.json");
  s["takes"][1]["status"] = "capturing";
  s["closed"] = false;
  ASSERT_TRUE(writeFileAtomic(info->path / "session.json", s.dump(), false));
  FrameWriter w({});
  SessionStore restarted(root(), w);  // the lock is the process's: a restart in-process may take it
  ASSERT_TRUE(restarted.init());
  EXPECT_FALSE(test::anyTempFile(root()));
  EXPECT_FALSE(fs::exists(done / "recon/.cam0.tmp-Ab12Cd"));
  // The complete take whose reconstruction never ended is handed back.
  ASSERT_EQ(restarted.takesAwaitingQc().size(), 1u);
  EXPECT_EQ(restarted.takesAwaitingQc()[0].take_id, done.filename().string());
  EXPECT_EQ(restarted.takesAwaitingQc()[0].dir, done);
  ASSERT_TRUE(restarted.setTakeQc(done, {{"state", "skipped"}, {"reason", "reconstruction_off"}}));
  const json k = readJsonFile(killed / "take.json");
  EXPECT_EQ(k["status"], "interrupted");
  EXPECT_EQ(k["shots"], t["shots"]);
  ASSERT_EQ(k["unlisted_frames"].size(), 1u);
  EXPECT_EQ(k["unlisted_frames"][0]["file"], "frames/cam0/01_full_cross.pgm");
  EXPECT_EQ(k["unlisted_frames"][0]["camera"], "cam0");
  EXPECT_EQ(k["unlisted_frames"][0]["bytes"], 14);
  // A second start finds nothing more to do.
  SessionStore again(root(), w);
  ASSERT_TRUE(again.init());
  EXPECT_TRUE(again.takesAwaitingQc().empty());
  EXPECT_EQ(readJsonFile(killed / "take.json")["unlisted_frames"].size(), 1u);
}

TEST_F(StoreTest, ATakeLeftCapturingEndsAsSessionJsonRecordedIt) {
  // The final take.json could not be written (disk full) but session.json
  // was: the restart gives the take the status and error it ended with.
  ASSERT_TRUE(store_.init());
  auto info = store_.openSession("emily", json::object());
  ASSERT_TRUE(info);
  fs::path take;
  {
    auto rec = begin("smile");
    ASSERT_TRUE(rec);
    take = rec->path();
    const json error = {{"reason", "disk_full"}, {"message", "cannot write ...: No space left on device"}, {"device", ""}};
    ASSERT_TRUE(rec->finish("failed", {{"error", error}}));
  }
  const json s = readJsonFile(info->path / "session.json");
  EXPECT_EQ(s["takes"][0]["status"], "failed");
  EXPECT_EQ(s["takes"][0]["error"]["reason"], "disk_full");
  json t = readJsonFile(take / "take.json");
  t["status"] = "capturing";
  t.erase("error");
  ASSERT_TRUE(writeFileAtomic(take / "take.json", t.dump(), false));
  ASSERT_TRUE(store_.closeSession());
  FrameWriter w({});
  SessionStore restarted(root(), w);
  ASSERT_TRUE(restarted.init());
  const json r = readJsonFile(take / "take.json");
  EXPECT_EQ(r["status"], "failed");
  EXPECT_EQ(r["error"]["reason"], "disk_full");
  EXPECT_TRUE(r.contains("recovered_at"));
}

TEST_F(StoreTest, ATakeWithoutRoomIsRefusedWithNothingCreated) {
  ASSERT_TRUE(store_.init());
  auto info = store_.openSession("emily", json::object());
  ASSERT_TRUE(info);
  // 64 cameras of 65536 x 65536 16-bit pixels: 8 GiB a frame, 1 TiB for the
  // two shots, 1.25 TiB with the re-shoot quarter. More than a test
  // machine has free is likely, not certain: compare with statvfs.
  auto h = header("huge");
  const json cam = h.cameras[0];
  h.cameras = json::array();
  for (int i = 0; i < 64; ++i) {
    json c = cam;
    c["id"] = "cam" + std::to_string(i);
    c["width"] = 65536;
    c["height"] = 65536;
    h.cameras.push_back(c);
  }
  const std::uint64_t per_frame = 32 + 65536ull * 65536ull * 2;
  const std::uint64_t needed = store_.takeBytesNeeded(h);
  EXPECT_GE(needed, 64 * 2 * per_frame * 5 / 4 + SessionStore::kTakeSlackBytes);
  EXPECT_LT(needed, 64 * 2 * per_frame * 5 / 4 + SessionStore::kTakeSlackBytes + (4u << 20));
  const auto space = fs::space(info->path);
  if (space.available >= needed) GTEST_SKIP() << "this file system has " << space.available << " bytes free";
  auto r = store_.beginTake(h);
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, ErrorCode::Storage);
  EXPECT_EQ(r.error().reason, "disk_full");
  EXPECT_NE(r.error().message.find(std::to_string(needed) + " bytes"), std::string::npos) << r.error().message;
  EXPECT_NE(r.error().message.find(" free"), std::string::npos) << r.error().message;
  EXPECT_FALSE(fs::exists(info->path / "takes"));
  EXPECT_EQ(readJsonFile(info->path / "session.json")["takes"].size(), 0u);
  // A take that fits starts, holding room for its final manifest until it ends.
  auto ok = begin("smile");
  ASSERT_TRUE(ok);
  EXPECT_GE(fs::file_size(ok->path() / ".manifest-reserve"), 64u << 10);
  ASSERT_TRUE(ok->finish("complete", json::object()));
  EXPECT_FALSE(fs::exists(ok->path() / ".manifest-reserve"));
}

TEST_F(StoreTest, FilesAndDirectoriesGetThePolicysModes) {
  const FileModes before = fileModes();
  const mode_t old_umask = ::umask(022);  // the policy, not the umask, decides
  ASSERT_TRUE(store_.init());
  auto info = store_.openSession("emily", json::object());
  ASSERT_TRUE(info);
  {
    auto rec = begin("smile");
    ASSERT_TRUE(rec);
    rec->addShot(shot(0, "dark", "cross"), nullptr);
    ASSERT_TRUE(rec->finish("complete", json::object()));
  }
  std::size_t files = 0, dirs = 0;
  for (const auto& e : fs::recursive_directory_iterator(root())) {
    const auto mode = static_cast<unsigned>(fs::status(e.path()).permissions()) & 07777u;
    if (e.is_directory()) {
      EXPECT_EQ(mode, 0750u) << e.path();
      ++dirs;
    } else {
      EXPECT_EQ(mode, 0640u) << e.path();
      ++files;
    }
  }
  EXPECT_GE(files, 4u);  // lock, session.json, take.json, two frames
  EXPECT_GE(dirs, 5u);
  // Another policy (a group-shared stage).
  setFileModes({0660, 02770, static_cast<gid_t>(-1)});
  ASSERT_TRUE(makeDirectories(root() / "shared/a"));
  ASSERT_TRUE(writeFileAtomic(root() / "shared/a/f", "x", false));
  EXPECT_EQ(static_cast<unsigned>(fs::status(root() / "shared").permissions()) & 0777u, 0770u);
  EXPECT_TRUE((fs::status(root() / "shared/a").permissions() & fs::perms::set_gid) != fs::perms::none);
  EXPECT_EQ(static_cast<unsigned>(fs::status(root() / "shared/a/f").permissions()), 0660u);
  setFileModes(before);
  ::umask(old_umask);
}

}  // namespace
}  // namespace polarig::storage
