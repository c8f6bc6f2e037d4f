// The subcommands that follow the event stream: `capture start --wait` and
// `events`. Both wait in slices of at most a second so Ctrl-C and the overall
// deadline are noticed promptly whatever the daemon does.

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>

#include "context.h"
#include "polarig/cli/format.h"

namespace polarig::cli {

using nlohmann::json;

namespace {

using SteadyClock = std::chrono::steady_clock;

constexpr Millis kSlice{1000};
// With no event for this long, ask rig.status whether the take is still
// running: covers a terminal event lost to an events.dropped overflow.
constexpr Millis kQuietBeforePoll{3000};

bool isTerminal(const std::string& type) {
  return type == "take.completed" || type == "take.failed" || type == "take.aborted" ||
         type == "take.interrupted";
}

int shotsFrom(const json& obj) {
  if (!obj.is_object()) return -1;
  if (auto s = obj.find("shots"); s != obj.end()) {
    if (s->is_number_integer()) return s->get<int>();
    if (s->is_array()) return static_cast<int>(s->size());
  }
  if (auto p = obj.find("protocol"); p != obj.end() && p->is_object()) return shotsFrom(*p);
  return -1;
}

std::string stringField(const json& obj, const char* key) {
  if (!obj.is_object()) return {};
  auto it = obj.find(key);
  return it != obj.end() && it->is_string() ? it->get<std::string>() : std::string();
}

// Why a take did not complete, from whichever field the daemon used.
std::string outcomeReason(const json& outcome) {
  if (!outcome.is_object()) return {};
  for (const char* key : {"reason", "error", "message", "why"}) {
    auto it = outcome.find(key);
    if (it == outcome.end()) continue;
    if (it->is_string()) return it->get<std::string>();
    if (it->is_object()) {
      std::string msg = stringField(*it, "message");
      const std::string reason = stringField(*it, "reason");
      if (!reason.empty()) msg += msg.empty() ? reason : " (" + reason + ")";
      if (!msg.empty()) return msg;
    }
  }
  return {};
}

// The live shot display: a redrawn bar on a terminal, one line per shot
// otherwise (logs, CI, pipes).
class Progress {
 public:
  Progress(std::ostream& err, bool tty) : err_(err), tty_(tty) {}
  ~Progress() { finish(); }

  void setTotal(int total) {
    if (total > 0) total_ = total;
  }
  int total() const { return total_; }
  void started() {
    if (tty_) draw(formatProgressBar(done_, total_, "", "", -1));
  }
  // `done` is the daemon's count of stored shots when it sends one (it
  // survives dropped events); otherwise shots seen so far are counted.
  void shot(int done, const std::string& pattern, const std::string& polarization, long long ms) {
    done_ = done > 0 ? done : done_ + 1;
    if (tty_)
      draw(formatProgressBar(done_, total_, pattern, polarization, ms));
    else
      err_ << formatShotLine(done_, total_, pattern, polarization) << "\n" << std::flush;
  }
  // A message between bar redraws (a failed shot being re-shot).
  void note(const std::string& line) {
    finish();
    err_ << line << "\n" << std::flush;
  }
  // Ends the bar's line so later messages start on their own.
  void finish() {
    if (tty_ && drawn_) err_ << "\n" << std::flush;
    drawn_ = false;
  }

 private:
  void draw(const std::string& line) {
    err_ << "\r\033[K" << line << std::flush;
    drawn_ = true;
  }

  std::ostream& err_;
  bool tty_;
  bool drawn_ = false;
  int done_ = 0;
  int total_ = -1;
};

}  // namespace

int reportTakeOutcome(Context& ctx, const json& outcome, const json& reconstruction_metrics) {
  std::string advice = retakeAdvice(outcome.is_object() ? outcome.value("qc", json()) : json());
  if (advice.empty()) advice = retakeAdvice(reconstruction_metrics);
  if (ctx.options().json) {
    ctx.print(outcome, formatTakeOutcome);
    if (!advice.empty()) ctx.err() << "polarig: " << advice << "\n";
  } else {
    ctx.out() << formatTakeOutcome(outcome);
    if (!advice.empty()) ctx.out() << "advice: " << advice << "\n";
    ctx.out().flush();
  }
  const std::string status = stringField(outcome, "status");
  if (status == "complete") return kExitOk;
  const std::string reason = outcomeReason(outcome);
  ctx.err() << "polarig: take " << scalarText(outcome.value("take_id", json())) << " "
            << (status.empty() ? std::string("ended without a status") : status)
            << (reason.empty() ? std::string() : ": " + reason) << "\n";
  return kExitRpcError;
}

int runCaptureStartWait(Context& ctx, const json& start_params, double wait_timeout_s,
                        double recon_wait_s, bool progress_tty) {
  if (int rc = ctx.connect(); rc != kExitOk) return rc;
  json ignored;
  // Subscribe before starting, so not even take.started can be missed.
  if (int rc = ctx.call("events.subscribe", {{"topics", {"take.", "shot.", "reconstruction."}}},
                        ignored);
      rc != kExitOk)
    return rc;
  json started;
  if (int rc = ctx.call("capture.start", start_params, started); rc != kExitOk) return rc;
  const json take_id = started.value("take_id", json());
  const int accepted_shots = shotsFrom(started);  // polarigd says how many on accepting
  const std::string take_text = scalarText(take_id);
  ctx.err() << "polarig: take " << take_text << " started ("
            << scalarText(start_params.value("expression", json())) << ")\n"
            << std::flush;

  const auto start = SteadyClock::now();
  const auto deadline = start + Millis(static_cast<Millis::rep>(wait_timeout_s * 1000.0));
  Progress progress(ctx.err(), progress_tty);
  progress.setTotal(accepted_shots);
  json reconstruction;
  auto last_activity = start;
  auto last_shot_steady = start;
  double last_shot_time = -1.0;  // event clock, when the daemon's times parse
  bool asked_total = false;
  bool ended = false;

  auto refreshFromStatus = [&]() -> int {  // kExitOk, or a transport failure
    CallResult r = ctx.rawCall("rig.status", json::object(), ctx.callTimeout());
    if (!r.ok()) return r.status == ClientStatus::kRpcError ? kExitOk : ctx.report(r, "rig.status");
    const json take = r.result.value("take", json());
    if (!take.is_object() || take.value("take_id", json()) != take_id)
      ended = true;
    else
      progress.setTotal(shotsFrom(take));
    return kExitOk;
  };

  auto handle = [&](const json& ev) -> int {
    if (!ev.is_object() || ev.value("take_id", json()) != take_id) return kExitOk;
    const std::string type = stringField(ev, "type");
    const double t = eventTimeSeconds(ev.value("time", json()));
    if (type == "take.started") {
      progress.setTotal(shotsFrom(ev));
      progress.started();
      if (t >= 0) last_shot_time = t;
      last_shot_steady = SteadyClock::now();
    } else if (type == "shot.completed") {
      if (progress.total() <= 0 && !asked_total) {
        asked_total = true;  // take.started did not say; rig.status's take does
        if (int rc = refreshFromStatus(); rc != kExitOk) return rc;
        ended = false;  // this event proves the take was ours and running
      }
      const auto now = SteadyClock::now();
      long long ms = std::chrono::duration_cast<Millis>(now - last_shot_steady).count();
      if (t >= 0 && last_shot_time >= 0) ms = std::llround((t - last_shot_time) * 1000.0);
      last_shot_steady = now;
      if (t >= 0) last_shot_time = t;
      progress.setTotal(shotsFrom(ev));
      const json done = ev.value("shots_done", json());
      progress.shot(done.is_number_integer() ? done.get<int>() : 0,
                    patternName(ev.value("pattern", json())), stringField(ev, "polarization"), ms);
    } else if (type == "shot.failed") {
      std::string why = stringField(ev, "message");
      if (why.empty()) why = stringField(ev, "reason");
      progress.note("polarig: shot " + scalarText(ev.value("shot", json())) + " failed" +
                    (ev.contains("attempt") ? " (attempt " + scalarText(ev["attempt"]) + ")"
                                            : std::string()) +
                    (why.empty() ? std::string() : ": " + why));
    } else if (isTerminal(type)) {
      ended = true;
    } else if (type == "reconstruction.completed") {
      reconstruction = ev.value("metrics", ev);
    }
    return kExitOk;
  };

  while (!ended) {
    const auto now = SteadyClock::now();
    if (now >= deadline) {
      progress.finish();
      ctx.err() << "polarig: take " << take_text << " still running after " << wait_timeout_s
                << " s; it goes on in the daemon (polarig capture wait " << take_text << ")\n";
      return kExitTimeout;
    }
    const Millis left = std::chrono::ceil<Millis>(deadline - now);
    EventResult ev = ctx.client().nextEvent(std::min(kSlice, left));
    switch (ev.status) {
      case ClientStatus::kOk:
        last_activity = SteadyClock::now();
        if (int rc = handle(ev.params); rc != kExitOk) return rc;
        break;
      case ClientStatus::kTimeout:
        if (SteadyClock::now() - last_activity >= kQuietBeforePoll) {
          if (int rc = refreshFromStatus(); rc != kExitOk) return rc;
          last_activity = SteadyClock::now();
        }
        break;
      case ClientStatus::kInterrupted:
        progress.finish();
        ctx.err() << "polarig: stopped waiting; take " << take_text
                  << " goes on in the daemon (polarig capture wait " << take_text
                  << ", or capture abort)\n";
        return kExitInterrupted;
      default: {
        progress.finish();
        CallResult failed;
        failed.status = ev.status;
        failed.detail = ev.detail;
        return ctx.report(failed, "capture start --wait");
      }
    }
  }
  progress.finish();

  // The take has ended, so capture.wait answers at once; the timeout only
  // guards against a daemon that disagrees.
  const double left_s =
      std::max(1.0, std::chrono::duration<double>(deadline - SteadyClock::now()).count());
  json outcome;
  if (int rc = ctx.call(
          "capture.wait", {{"take_id", take_id}, {"timeout_s", std::ceil(left_s)}}, outcome,
          Millis(static_cast<Millis::rep>(std::ceil(left_s) * 1000.0)) + ctx.callTimeout());
      rc != kExitOk)
    return rc;
  // The daemon reconstructs a complete take after it ends (qc.state
  // "pending"): wait for the verdict, bounded, so the operator learns at
  // once whether to retake. Events already here are read without waiting.
  const json qc = outcome.is_object() ? outcome.value("qc", json()) : json();
  bool pending = qc.is_object() && stringField(qc, "state") == "pending" && reconstruction.is_null();
  const auto recon_deadline =
      std::min(deadline, SteadyClock::now() + Millis(static_cast<Millis::rep>(recon_wait_s * 1000.0)));
  if (pending && recon_wait_s > 0) ctx.err() << "polarig: reconstructing take " << take_text << "...\n" << std::flush;
  std::string recon_failure;
  for (;;) {
    const auto now = SteadyClock::now();
    const bool waiting = pending && now < recon_deadline;
    const Millis slice = waiting ? std::min(kSlice, std::chrono::ceil<Millis>(recon_deadline - now)) : Millis(0);
    EventResult ev = ctx.client().nextEvent(slice);
    if (ev.status == ClientStatus::kTimeout && waiting) continue;
    if (!ev.ok()) break;  // drained, interrupted or disconnected: report what is known
    if (!ev.params.is_object() || ev.params.value("take_id", json()) != take_id) continue;
    const std::string type = stringField(ev.params, "type");
    if (type == "reconstruction.completed") {
      reconstruction = ev.params.value("metrics", ev.params);
      pending = false;
      const json secs = ev.params.value("seconds", json());
      char took[32] = "?";
      if (secs.is_number()) std::snprintf(took, sizeof took, "%.1f", secs.get<double>());
      ctx.err() << "polarig: reconstructed in " << took << " s: maps in " << stringField(outcome, "path")
                << "/recon/\n";
      const json geometry = ev.params.value("geometry", json());
      if (geometry.is_object()) {
        const json meshes = geometry.value("outputs", json::object());
        for (const auto& [cam, mesh] : meshes.items())
          ctx.err() << "polarig: mesh of " << cam << ": " << stringField(mesh, "mesh") << "\n";
        if (geometry.contains("error"))
          ctx.err() << "polarig: geometry failed: " << stringField(geometry, "error") << "\n";
      }
    } else if (type == "reconstruction.failed") {
      recon_failure = stringField(ev.params, "message");
      pending = false;
    }
  }
  if (!recon_failure.empty()) ctx.err() << "polarig: reconstruction failed: " << recon_failure << "\n";
  if (!pending && qc.is_object()) {
    // The verdict is in take.json now: show the stored qc, not "pending".
    CallResult again = ctx.rawCall("capture.wait", {{"take_id", take_id}, {"timeout_s", 1}}, ctx.callTimeout());
    if (again.ok() && again.result.is_object()) outcome = again.result;
  }
  if (pending && recon_wait_s > 0)
    ctx.err() << "polarig: reconstruction of take " << take_text << " not finished after " << recon_wait_s
              << " s; its verdict goes into take.json \"qc\" (polarig capture wait " << take_text << ")\n";
  return reportTakeOutcome(ctx, outcome, reconstruction);
}

int runEvents(Context& ctx, const std::vector<std::string>& topics) {
  json params = json::object();
  if (!topics.empty()) params["topics"] = topics;
  json subscribed;
  if (int rc = ctx.call("events.subscribe", params, subscribed); rc != kExitOk) return rc;
  if (!ctx.options().json) {
    ctx.err() << "polarig: following events from " << ctx.socketPath()
              << " (topics: " << (topics.empty() ? std::string("all") : scalarText(json(topics)))
              << "); Ctrl-C stops\n"
              << std::flush;
  }
  for (;;) {
    EventResult ev = ctx.client().nextEvent(kSlice);
    switch (ev.status) {
      case ClientStatus::kOk:
        if (ctx.options().json)
          ctx.out() << ev.params.dump(-1, ' ', false, json::error_handler_t::replace) << "\n";
        else
          ctx.out() << formatEvent(ev.params) << "\n";
        ctx.out().flush();
        break;
      case ClientStatus::kTimeout:
        break;
      case ClientStatus::kInterrupted:
        return kExitOk;  // Ctrl-C is how following ends
      case ClientStatus::kClosed:
        ctx.err() << "polarig: polarigd at " << ctx.socketPath()
                  << " closed the connection (did it stop?)\n";
        return kExitNoDaemon;
      default: {
        CallResult failed;
        failed.status = ev.status;
        failed.detail = ev.detail;
        return ctx.report(failed, "events");
      }
    }
  }
}

}  // namespace polarig::cli
