// The command thread: runs the requests that touch a device or the disk one
// at a time, in the order they arrived, so the server's I/O thread never
// waits for them. Bounded: while `max_waiting` wait, a request is refused at
// once (-32001 busy) and counted.
// Thread-safety: thread-safe.
#pragma once

#include <atomic>
#include <cstddef>
#include <cstdint>
#include <functional>

#include <nlohmann/json.hpp>

#include "polarig/common/result.h"
#include "worker.h"

namespace polarig::daemon {

// Answers a request exactly once, from any thread.
using Answer = std::function<void(Result<nlohmann::json>)>;
// A request's work once its parameters are checked; its result is the answer.
using Command = std::function<Result<nlohmann::json>()>;

class CommandQueue {
 public:
  // `after_each` runs on the command thread after every command, before its
  // answer (the capture service refreshes its status snapshot there).
  explicit CommandQueue(std::size_t max_waiting, std::function<void()> after_each = nullptr);
  ~CommandQueue() { close(); }

  // Answers `command` at once if it is an error (bad parameters) or cannot
  // queue; otherwise runs it on the command thread and answers its result.
  void submit(Result<Command> command, Answer answer);
  // Internal follow-up work (what runs after a take): after what is queued,
  // not counted against the bound. Dropped once closed.
  void post(std::function<void()> task);
  // Commands already queued still run; later ones are refused ("the daemon
  // is stopping"). Joins the thread. Idempotent.
  void close();

  std::size_t waiting() const { return waiting_.load(); }
  std::uint64_t refused() const { return refused_.load(); }

 private:
  const std::size_t max_waiting_;
  std::function<void()> after_each_;
  std::atomic<std::size_t> waiting_{0};
  std::atomic<std::uint64_t> refused_{0};
  std::atomic<bool> closed_{false};
  Worker worker_;  // last: its thread starts once the rest is ready
};

}  // namespace polarig::daemon
