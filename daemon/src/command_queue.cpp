#include "command_queue.h"

#include <memory>
#include <string>

namespace polarig::daemon {

CommandQueue::CommandQueue(std::size_t max_waiting, std::function<void()> after_each)
    : max_waiting_(max_waiting), after_each_(std::move(after_each)) {}

void CommandQueue::submit(Result<Command> command, Answer answer) {
  if (!command) return answer(std::move(command).error());
  if (closed_) return answer(makeError(ErrorCode::NotAllowed, "busy", "the daemon is stopping"));
  if (waiting_.fetch_add(1) >= max_waiting_) {
    --waiting_;
    ++refused_;
    return answer(makeError(ErrorCode::NotAllowed, "busy",
                            "too many requests are waiting (" + std::to_string(max_waiting_) +
                                "); try again when the daemon has answered some"));
  }
  // Shared so that a task the worker drops (closed meanwhile) still answers.
  auto pending = std::make_shared<Answer>(std::move(answer));
  const std::uint64_t id = worker_.post([this, cmd = std::move(command).value(), pending] {
    --waiting_;
    Result<nlohmann::json> r = cmd();
    if (after_each_) after_each_();  // the answer never precedes the state it implies
    Answer a = std::move(*pending);
    *pending = nullptr;
    a(std::move(r));
  });
  if (id == 0) {  // closed between the check and the post
    --waiting_;
    if (*pending) (*pending)(makeError(ErrorCode::NotAllowed, "busy", "the daemon is stopping"));
  }
}

void CommandQueue::post(std::function<void()> task) {
  if (closed_) return;
  worker_.post(std::move(task));
}

void CommandQueue::close() {
  closed_ = true;
  worker_.stop();
}

}  // namespace polarig::daemon
