// The `polarig` command: argument parsing (CLI11), one subcommand per
// PROTOCOL.md method, output and exit codes. main() only calls runPolarig so
// the whole command can be linked into tests.
// Thread-safety: thread-bound (installs a SIGINT handler; one run at a time).
#pragma once

#include <chrono>
#include <iosfwd>
#include <nlohmann/json.hpp>
#include <string>

#include "polarig/cli/client.h"

namespace polarig::cli {

// Exit codes, the contract with scripts (docs/cli.md).
inline constexpr int kExitOk = 0;
inline constexpr int kExitRpcError = 1;  // the daemon returned an error, or a take did not complete
inline constexpr int kExitUsage = 2;     // bad command line
inline constexpr int kExitNoDaemon = 3;  // cannot connect, or the daemon went away
inline constexpr int kExitTimeout = 4;   // a deadline passed
inline constexpr int kExitInterrupted = 130;  // Ctrl-C while waiting (128 + SIGINT)

// Options that apply to every subcommand.
struct GlobalOptions {
  std::string socket;       // --socket; empty: resolveSocketPath's order
  std::string connect;      // --connect / $POLARIG_CONNECT: tcp://H:P, ws://H:P or a socket path; beats --socket
  std::string token_file;   // --token-file / $POLARIG_TOKEN_FILE: the token for tcp:// and ws://
  bool json = false;        // --json: raw result JSON, one line
  double timeout_s = 10.0;  // --timeout: connect and per-call deadline
  std::string lock_key;     // --lock-key / $POLARIG_LOCK_KEY
};

// The exit code for a failed call: transport failures map to 3/4, daemon
// errors to 1, except a capture.wait that answered "timeout" (4).
int exitCodeFor(const CallResult& r);

// Adds the lock key to a call's params unless the call already names one
// (lock.release carries the key it releases).
nlohmann::json withLockKey(nlohmann::json params, const std::string& lock_key);

// The whole command. Writes results to `out`, diagnostics and progress to
// `err`; returns the process exit code.
int runPolarig(int argc, char** argv, std::ostream& out, std::ostream& err);

}  // namespace polarig::cli
