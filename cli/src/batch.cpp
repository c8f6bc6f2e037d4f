// `polarig reconstruct --session DIR...`: every complete take of one or more
// sessions, in this process (--runner local) or through polarigd's
// reconstruction runner (--runner slurm: reconstruction.submit, then the
// reconstruction.* events), with a line per take as it ends and a summary.
#include "batch.h"

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <map>
#include <set>
#include <sstream>

#include "polarig/geometry/geometry.h"

namespace polarig::cli {
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

using Clock = std::chrono::steady_clock;

struct TakeEntry {
  fs::path dir;
  std::string take_id;
  std::string status;
  std::vector<std::string> cameras;
};

std::optional<json> readJson(const fs::path& p) {
  std::ifstream in(p);
  if (!in) return std::nullopt;
  json j = json::parse(in, nullptr, false);
  if (j.is_discarded() || !j.is_object()) return std::nullopt;
  return j;
}

bool hasMaps(const TakeEntry& t) {
  if (t.cameras.empty()) return false;
  std::error_code ec;
  return std::all_of(t.cameras.begin(), t.cameras.end(),
                     [&](const std::string& c) { return fs::exists(t.dir / "recon" / c / "recon.json", ec); });
}

std::string fixed(double v, int digits) {
  char b[64];
  std::snprintf(b, sizeof b, "%.*f", digits, v);
  return b;
}

}  // namespace

int runReconstructSessions(Context& ctx, const BatchOptions& opt) {
  // Every take directory of every session, in order.
  std::vector<TakeEntry> takes;
  for (const auto& session : opt.sessions) {
    const fs::path dir = fs::absolute(session).lexically_normal();
    std::error_code ec;
    if (!fs::is_directory(dir / "takes", ec)) {
      ctx.err() << "polarig: reconstruct: " << dir.string() << " is not a session directory (no takes/)\n";
      return kExitUsage;
    }
    std::vector<fs::path> dirs;
    for (const auto& e : fs::directory_iterator(dir / "takes", ec))
      if (e.is_directory()) dirs.push_back(e.path());
    std::sort(dirs.begin(), dirs.end());
    for (const auto& d : dirs) {
      TakeEntry t;
      t.dir = d;
      t.take_id = d.filename().string();
      if (auto m = readJson(d / "take.json")) {
        t.take_id = m->value("take_id", t.take_id);
        t.status = m->value("status", "");
        const json cameras = m->value("cameras", json::array());
        for (const auto& c : cameras)
          if (c.is_object() && c.contains("id") && c["id"].is_string()) t.cameras.push_back(c["id"].get<std::string>());
      } else {
        t.status = "unreadable";
      }
      takes.push_back(std::move(t));
    }
  }

  std::vector<TakeEntry*> todo;
  std::size_t not_complete = 0, already = 0;
  for (auto& t : takes) {
    if (t.status != "complete") {
      ++not_complete;
      ctx.err() << "skip " << t.take_id << ": " << t.status << "\n";
    } else if (opt.only_missing && hasMaps(t)) {
      ++already;
    } else {
      todo.push_back(&t);
    }
  }
  ctx.err() << takes.size() << " takes: " << todo.size() << " to reconstruct, " << already
            << " already have maps, " << not_complete << " not complete (runner " << opt.runner << ")\n";

  const auto t0 = Clock::now();
  std::size_t done = 0, failed = 0;
  json results = json::array();
  auto line = [&](const TakeEntry& t, bool ok, const std::string& what) {
    ++(ok ? done : failed);
    ctx.err() << "[" << done + failed << "/" << todo.size() << "] " << t.take_id << ": " << what << "\n";
  };

  if (opt.runner == "local") {
    for (TakeEntry* t : todo) {
      reconstruction::ReconOptions o = opt.recon;
      auto r = reconstruction::reconstructTake(t->dir, o);
      if (r) {
        // Geometry after the maps, decided as polarigd's runners decide it
        // (calibrated takes with two cameras); its failure leaves the maps.
        geometry::GeometryOptions g;
        g.threads = o.threads;
        g.exr_compression = o.exr_compression;
        const json geometry = geometry::geometryForTake(t->dir, g);
        std::string said;
        if (geometry.contains("seconds")) said = ", geometry in " + fixed(geometry.at("seconds").get<double>(), 2) + " s";
        const bool geometry_failed = geometry.contains("error");
        if (geometry_failed) said = ", geometry failed: " + geometry.at("error").get<std::string>();
        line(*t, !geometry_failed,
             "done in " + fixed(r->seconds, 2) + " s" +
                 (r->metrics.value("retake_advised", false) ? ", retake advised" : "") + said);
        results.push_back({{"take_id", t->take_id}, {"path", t->dir.string()},
                           {"state", geometry_failed ? "geometry_failed" : "done"}, {"seconds", r->seconds},
                           {"retake_advised", r->metrics.value("retake_advised", false)}, {"geometry", geometry}});
      } else {
        line(*t, false, "failed: " + r.error().message);
        results.push_back({{"take_id", t->take_id}, {"path", t->dir.string()}, {"state", "failed"},
                           {"message", r.error().message}});
      }
    }
  } else {
    // Through polarigd: subscribe first so no outcome is missed, then submit.
    json ignored;
    if (int rc = ctx.call("events.subscribe", {{"topics", {"reconstruction."}}}, ignored); rc != kExitOk) return rc;
    std::map<std::string, TakeEntry*> waiting;  // by path
    for (TakeEntry* t : todo) {
      json answer;
      if (int rc = ctx.call("reconstruction.submit", {{"path", t->dir.string()}}, answer); rc != kExitOk) return rc;
      if (answer.value("runner", "") != opt.runner) {
        ctx.err() << "polarig: reconstruct: polarigd's reconstruction runner is \"" << answer.value("runner", "")
                  << "\", not \"" << opt.runner << "\" (rig config reconstruction.runner)\n";
        return kExitRpcError;
      }
      waiting[answer.value("path", t->dir.string())] = t;
    }
    const auto deadline = Clock::now() + std::chrono::duration<double>(opt.timeout_s);
    while (!waiting.empty()) {
      const auto left = std::chrono::duration_cast<Millis>(deadline - Clock::now());
      if (left.count() <= 0) {
        ctx.err() << "polarig: reconstruct: " << waiting.size() << " takes still running after " << opt.timeout_s
                  << " s; their verdicts will be in take.json qc\n";
        break;
      }
      auto e = ctx.client().nextEvent(std::min(left, Millis(1000)));
      if (e.status == ClientStatus::kTimeout) continue;
      if (!e.ok()) return ctx.report({e.status, {}, {}, e.detail}, "events");
      const std::string type = e.params.value("type", "");
      auto it = waiting.find(e.params.value("path", ""));
      if (it == waiting.end()) continue;
      TakeEntry& t = *it->second;
      if (type == "reconstruction.completed") {
        std::string ids;
        const json job_ids = e.params.value("job_ids", json::array());
        for (const auto& j : job_ids) ids += (ids.empty() ? "" : ",") + j.get<std::string>();
        line(t, true, "done in " + fixed(e.params.value("seconds", 0.0), 1) + " s" +
                          (ids.empty() ? "" : " (jobs " + ids + ")"));
        results.push_back({{"take_id", t.take_id}, {"path", t.dir.string()}, {"state", "done"},
                           {"seconds", e.params.value("seconds", 0.0)}, {"job_ids", e.params.value("job_ids", json::array())}});
      } else if (type == "reconstruction.failed") {
        std::string msg = e.params.value("message", "");
        line(t, false, "failed (" + e.params.value("reason", "") + "): " + msg.substr(0, msg.find('\n')));
        results.push_back({{"take_id", t.take_id}, {"path", t.dir.string()}, {"state", "failed"},
                           {"reason", e.params.value("reason", "")}, {"message", msg}});
      } else {
        continue;
      }
      waiting.erase(it);
    }
  }
  const double wall = std::chrono::duration<double>(Clock::now() - t0).count();
  const json summary = {{"takes", takes.size()},       {"reconstructed", done}, {"failed", failed},
                        {"already_done", already},     {"not_complete", not_complete},
                        {"runner", opt.runner},        {"seconds", wall},      {"results", results}};
  ctx.print(summary, [](const json& s) {
    std::ostringstream os;
    os << s["reconstructed"].get<std::size_t>() << " reconstructed, " << s["failed"].get<std::size_t>()
       << " failed, " << s["already_done"].get<std::size_t>() << " already done, "
       << s["not_complete"].get<std::size_t>() << " not complete; " << fixed(s["seconds"].get<double>(), 1)
       << " s (runner " << s["runner"].get<std::string>() << ")\n";
    return os.str();
  });
  const std::size_t unfinished = todo.size() - done - failed;
  if (failed > 0) return kExitRpcError;
  if (unfinished > 0) return kExitTimeout;
  return kExitOk;
}

}  // namespace polarig::cli
