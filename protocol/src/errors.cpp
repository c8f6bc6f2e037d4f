// The one table from ErrorCode to JSON-RPC error codes (PROTOCOL.md "Errors"),
// and the JSON-RPC message shapes built on it.
#include <string>

#include "jsonrpc.h"
#include "polarig/protocol/server.h"

namespace polarig::protocol {
namespace {

struct CodeInfo {
  int rpc;
  const char* reason;   // used when an Error carries no reason of its own
  const char* message;  // used when an Error carries no message of its own
};

CodeInfo codeInfo(ErrorCode c) {
  switch (c) {
    case ErrorCode::InvalidParams: return {-32602, "invalid_params", "Invalid parameters."};
    case ErrorCode::NotAllowed: return {-32001, "not_allowed", "Not allowed in the current state."};
    case ErrorCode::DeviceFault: return {-32002, "device_fault", "A device reported a fault."};
    case ErrorCode::NotFound: return {-32003, "not_found", "Not found."};
    case ErrorCode::Locked: return {-32004, "locked", "The rig is locked by another client."};
    case ErrorCode::Unauthorized: return {-32005, "unauthorized", "Log in first."};
    case ErrorCode::Storage: return {-32006, "storage", "Storage error."};
    case ErrorCode::Internal: break;
  }
  // Internal, and any value outside the enum: a bug, never a client's fault.
  return {detail::kInternalError, "internal", "Internal error; see the daemon log."};
}

}  // namespace

int rpcCode(ErrorCode c) { return codeInfo(c).rpc; }

nlohmann::json toRpcError(const Error& e) {
  const CodeInfo info = codeInfo(e.code);
  nlohmann::json extra = nlohmann::json::object();
  if (!e.field.empty()) extra["field"] = e.field;
  if (!e.device.empty()) extra["device"] = e.device;
  return detail::rpcError(info.rpc, e.reason.empty() ? info.reason : e.reason,
                          e.message.empty() ? info.message : e.message, std::move(extra));
}

namespace detail {

nlohmann::json rpcError(int code, const std::string& reason, const std::string& message,
                        nlohmann::json extra) {
  nlohmann::json data = extra.is_object() ? std::move(extra) : nlohmann::json::object();
  data["reason"] = reason;
  return {{"code", code}, {"message", message}, {"data", std::move(data)}};
}

nlohmann::json resultResponse(const nlohmann::json& id, nlohmann::json result) {
  return {{"jsonrpc", "2.0"}, {"id", id}, {"result", std::move(result)}};
}

nlohmann::json errorResponse(const nlohmann::json& id, nlohmann::json error) {
  return {{"jsonrpc", "2.0"}, {"id", id}, {"error", std::move(error)}};
}

std::string toLine(const nlohmann::json& message) {
  std::string line = message.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
  line.push_back('\n');
  return line;
}

}  // namespace detail
}  // namespace polarig::protocol
