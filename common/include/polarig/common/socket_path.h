// Where the daemon's Unix socket lives, resolved in PROTOCOL.md's order:
// --socket, $POLARIG_SOCKET, the rig config's server.socket,
// $XDG_RUNTIME_DIR/polarig/polarigd.sock, then /run/polarig/polarigd.sock.
// Thread-safety: reentrant.
#pragma once

#include <cstdlib>
#include <string>

namespace polarig {

inline std::string resolveSocketPath(const std::string& flag, const std::string& config_socket = {}) {
  if (!flag.empty()) return flag;
  if (const char* env = std::getenv("POLARIG_SOCKET"); env && *env) return env;
  if (!config_socket.empty()) return config_socket;
  if (const char* xdg = std::getenv("XDG_RUNTIME_DIR"); xdg && *xdg)
    return std::string(xdg) + "/polarig/polarigd.sock";
  return "/run/polarig/polarigd.sock";
}

}  // namespace polarig
