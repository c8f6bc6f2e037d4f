// Registers every PROTOCOL.md method on the server, each a thin adapter from
// JSON-RPC params to the capture service.
#pragma once

#include "capture_service.h"
#include "polarig/protocol/server.h"

namespace polarig::daemon {

void registerMethods(protocol::Server& server, CaptureService& service);

}  // namespace polarig::daemon
