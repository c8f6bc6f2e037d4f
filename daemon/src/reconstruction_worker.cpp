#include "reconstruction_worker.h"

#include <pthread.h>
#include <sched.h>

#include <spdlog/spdlog.h>

#include "polarig/reconstruction/reconstruct.h"

namespace polarig::daemon {

ReconstructionWorker::ReconstructionWorker(std::size_t queue_bound, double motion_retake_threshold,
                                           Publish publish)
    : bound_(queue_bound), motion_threshold_(motion_retake_threshold), publish_(std::move(publish)),
      thread_([this] { run(); }) {}

ReconstructionWorker::~ReconstructionWorker() { stop(); }

void ReconstructionWorker::submit(const std::string& take_id, const std::filesystem::path& take_dir) {
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (!stopping_ && jobs_.size() < bound_) {
      jobs_.push_back({take_id, take_dir});
      cv_.notify_one();
      return;
    }
    ++skipped_;
  }
  spdlog::warn("[{}] reconstruction skipped: {} takes already waiting", take_id, bound_);
  publish_("reconstruction.failed",
           {{"take_id", take_id}, {"path", take_dir.string()}, {"reason", "backlog_full"},
            {"message", "reconstruction is behind; run polarig reconstruct " + take_dir.string() + " later"}});
}

void ReconstructionWorker::stop() {
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (stopping_) return;
    stopping_ = true;
    skipped_ += jobs_.size();
    jobs_.clear();
    cv_.notify_one();
  }
  if (thread_.joinable()) thread_.join();
}

nlohmann::json ReconstructionWorker::counters() const {
  std::lock_guard<std::mutex> g(mutex_);
  return {{"reconstructions_waiting", jobs_.size() + (busy_ ? 1 : 0)},
          {"reconstructions_completed", completed_},
          {"reconstructions_failed", failed_},
          {"reconstructions_skipped", skipped_}};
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
    reconstruction::ReconOptions options;
    options.motion_retake_threshold = motion_threshold_;
    auto r = reconstruction::reconstructTake(job.dir, options);
    {
      std::lock_guard<std::mutex> g(mutex_);
      busy_ = false;
      ++(r ? completed_ : failed_);
    }
    if (r) {
      spdlog::info("[{}] reconstructed in {:.2f} s{}", job.take_id, r->seconds,
                   r->metrics.value("retake_advised", false) ? ": retake advised" : "");
      publish_("reconstruction.completed", {{"take_id", job.take_id}, {"path", job.dir.string()},
                                            {"outputs", r->outputs}, {"metrics", r->metrics},
                                            {"seconds", r->seconds}});
    } else {
      spdlog::error("[{}] reconstruction failed: {}", job.take_id, r.error().message);
      publish_("reconstruction.failed", {{"take_id", job.take_id}, {"path", job.dir.string()},
                                         {"reason", r.error().reason}, {"message", r.error().message}});
    }
  }
}

}  // namespace polarig::daemon
