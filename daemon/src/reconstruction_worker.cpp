#include "reconstruction_worker.h"

#include <pthread.h>
#include <sched.h>

#include <spdlog/spdlog.h>

#include "polarig/geometry/geometry.h"
#include "polarig/reconstruction/reconstruct.h"

namespace polarig::daemon {

nlohmann::json qcFromMetrics(const nlohmann::json& metrics, double seconds) {
  nlohmann::json cameras = nlohmann::json::object();
  const nlohmann::json per_camera = metrics.value("cameras", nlohmann::json::object());
  for (const auto& [id, m] : per_camera.items()) {
    nlohmann::json c = nlohmann::json::object();
    for (const char* key : {"valid_fraction", "saturated_fraction", "specular_negative_fraction"})
      if (m.contains(key)) c[key] = m.at(key);
    c["motion_score"] = m.contains("motion") ? m.at("motion").value("score", nlohmann::json()) : nlohmann::json();
    cameras[id] = c;
  }
  return {{"state", "done"},
          {"retake_advised", metrics.value("retake_advised", false)},
          {"reasons", metrics.value("reasons", nlohmann::json::array())},
          {"motion_score", metrics.value("motion_score", nlohmann::json())},
          {"cameras", cameras},
          {"seconds", seconds}};
}

ReconstructionWorker::ReconstructionWorker(std::size_t queue_bound, reconstruction::ReconOptions options,
                                           Publish publish, RecordQc record_qc,
                                           std::vector<std::pair<std::string, std::string>> geometry_pairs)
    : bound_(queue_bound), options_(std::move(options)), publish_(std::move(publish)),
      record_qc_(std::move(record_qc)), geometry_pairs_(std::move(geometry_pairs)),
      thread_([this] { run(); }) {}

ReconstructionWorker::~ReconstructionWorker() { stop(); }

void ReconstructionWorker::submit(const std::string& take_id, const std::filesystem::path& take_dir) {
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (!stopping_ && jobs_.size() < bound_) {
      jobs_.push_back({take_id, take_dir});
      ++waiting_;
      cv_.notify_one();
      return;
    }
    ++skipped_;
  }
  spdlog::warn("[{}] reconstruction skipped: {} takes already waiting", take_id, bound_);
  recordQc({take_id, take_dir}, {{"state", "skipped"}, {"reason", "backlog_full"}});
  publish_("reconstruction.failed",
           {{"take_id", take_id}, {"path", take_dir.string()}, {"reason", "backlog_full"},
            {"message", "reconstruction is behind; run polarig reconstruct " + take_dir.string() + " later"}});
}

void ReconstructionWorker::stop() {
  std::deque<Job> never_started;
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (stopping_) return;
    stopping_ = true;
    cancel_ = true;
    skipped_ += jobs_.size();
    waiting_ -= jobs_.size();
    never_started.swap(jobs_);
    cv_.notify_one();
  }
  // Takes still waiting get their verdict too, or take.json would say
  // `pending` until the next start's recovery (at SCHED_IDLE on a busy
  // machine the worker may not even have picked up the take just captured).
  for (const Job& job : never_started) {
    spdlog::warn("[{}] reconstruction not started before shutdown; run polarig reconstruct {} later",
                 job.take_id, job.dir.string());
    recordQc(job, {{"state", "skipped"}, {"reason", "shutdown"}});
  }
  if (thread_.joinable()) {
    // SCHED_IDLE gets no CPU while anything else runs: at shutdown the
    // worker must reach its cancellation point now, not when the machine idles.
    sched_param normal{};
    pthread_setschedparam(thread_.native_handle(), SCHED_OTHER, &normal);
    thread_.join();
  }
}

void ReconstructionWorker::recordQc(const Job& job, const nlohmann::json& qc) {
  if (record_qc_) record_qc_(job.take_id, job.dir, qc);
}

// No lock: rig.status calls this on the I/O thread, and the worker thread,
// which takes mutex_, runs at SCHED_IDLE. Pre-empted while holding it (by
// anything at all), it would keep the answer waiting until the host idles;
// priority inheritance does not lift SCHED_IDLE for a normal waiter.
nlohmann::json ReconstructionWorker::counters() const {
  return {{"reconstructions_waiting", waiting_.load()},
          {"reconstructions_completed", completed_.load()},
          {"reconstructions_failed", failed_.load()},
          {"reconstructions_skipped", skipped_.load()}};
}

void ReconstructionWorker::run() {
  sched_param idle{};
  if (pthread_setschedparam(pthread_self(), SCHED_IDLE, &idle) != 0)
    spdlog::warn("reconstruction: SCHED_IDLE refused; it runs at normal priority");
  while (true) {
    Job job;
    {
      std::unique_lock<std::mutex> lock(mutex_);
      cv_.wait(lock, [&] { return stopping_ || !jobs_.empty(); });
      if (jobs_.empty()) return;  // stopping
      job = std::move(jobs_.front());
      jobs_.pop_front();
      busy_ = true;
    }
    reconstruction::ReconOptions options = options_;
    options.cancel = &cancel_;
    auto r = reconstruction::reconstructTake(job.dir, options);
    if (!r && r.error().reason == "cancelled") {
      {
        std::lock_guard<std::mutex> g(mutex_);
        busy_ = false;
        --waiting_;
        ++skipped_;
      }
      spdlog::warn("[{}] reconstruction cancelled by shutdown; run polarig reconstruct {} later", job.take_id,
                   job.dir.string());
      recordQc(job, {{"state", "skipped"}, {"reason", "shutdown"}});
      continue;
    }
    {
      std::lock_guard<std::mutex> g(mutex_);
      busy_ = false;
      --waiting_;
      ++(r ? completed_ : failed_);
    }
    // Geometry after the maps when the take has two calibrated cameras
    // (SESSION_FORMAT.md 1.1). Its failure leaves the maps complete: the
    // event says why, with the maps' outputs.
    nlohmann::json geometry;
    if (r) {
      geometry::GeometryOptions g;
      g.threads = options.threads;
      g.exr_compression = options.exr_compression;
      g.cancel = &cancel_;
      g.pairs = geometry_pairs_;
      geometry = geometry::geometryForTake(job.dir, g);
      if (geometry.contains("seconds"))
        spdlog::info("[{}] geometry in {:.2f} s", job.take_id, geometry.at("seconds").get<double>());
      else if (geometry.contains("error"))
        spdlog::error("[{}] geometry failed: {}", job.take_id, geometry.at("error").get<std::string>());
    }
    if (r) {
      recordQc(job, qcFromMetrics(r->metrics, r->seconds));
      spdlog::info("[{}] reconstructed in {:.2f} s{}", job.take_id, r->seconds,
                   r->metrics.value("retake_advised", false) ? ": retake advised" : "");
      publish_("reconstruction.completed", {{"take_id", job.take_id}, {"path", job.dir.string()},
                                            {"outputs", r->outputs}, {"metrics", r->metrics},
                                            {"seconds", r->seconds}, {"geometry", geometry}});
    } else {
      spdlog::error("[{}] reconstruction failed: {}", job.take_id, r.error().message);
      recordQc(job, {{"state", "failed"}, {"reason", r.error().reason}, {"message", r.error().message}});
      publish_("reconstruction.failed", {{"take_id", job.take_id}, {"path", job.dir.string()},
                                         {"reason", r.error().reason}, {"message", r.error().message}});
    }
  }
}

}  // namespace polarig::daemon
