// What every subcommand shares: the options, the connection (made on first
// use), error reporting and result printing. Internal to the polarig command.
// Thread-safety: thread-bound.
#pragma once

#include <functional>
#include <nlohmann/json.hpp>
#include <ostream>
#include <string>

#include "polarig/cli/app.h"
#include "polarig/cli/client.h"

namespace polarig::cli {

using Formatter = std::function<std::string(const nlohmann::json&)>;

class Context {
 public:
  Context(GlobalOptions options, std::ostream& out, std::ostream& err,
          const volatile std::sig_atomic_t* interrupt);

  const GlobalOptions& options() const { return options_; }
  std::ostream& out() { return out_; }
  std::ostream& err() { return err_; }
  Client& client() { return client_; }
  const std::string& socketPath() const { return path_; }
  Millis callTimeout() const;

  // Connects unless connected. kExitOk, or the exit code after saying why
  // (naming the socket path tried and how to start the daemon).
  int connect();

  // Calls `method` with the lock key added. On success fills `result` and
  // returns kExitOk; otherwise reports the failure and returns its exit code.
  int call(const std::string& method, const nlohmann::json& params, nlohmann::json& result);
  int call(const std::string& method, const nlohmann::json& params, nlohmann::json& result,
           Millis timeout);
  // The raw outcome, for callers that treat some errors specially.
  CallResult rawCall(const std::string& method, const nlohmann::json& params, Millis timeout);

  // Prints a failed call's diagnosis to err and returns its exit code.
  int report(const CallResult& r, const std::string& method);

  // --json: the result as one line; otherwise the formatter's text.
  void print(const nlohmann::json& result, const Formatter& human);

 private:
  GlobalOptions options_;
  std::ostream& out_;
  std::ostream& err_;
  std::string path_;
  Client client_;
};

// The long-running subcommands (watch.cpp).
// After a complete take whose reconstruction is pending, waits up to
// `recon_wait_s` more (within the overall timeout) for its verdict.
int runCaptureStartWait(Context& ctx, const nlohmann::json& start_params, double wait_timeout_s,
                        double recon_wait_s, bool progress_tty);
int runEvents(Context& ctx, const std::vector<std::string>& topics);
// Prints a capture.wait result and turns its status into an exit code.
int reportTakeOutcome(Context& ctx, const nlohmann::json& outcome,
                      const nlohmann::json& reconstruction_metrics);

}  // namespace polarig::cli
