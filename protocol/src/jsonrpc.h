// JSON-RPC 2.0 message shapes shared by the server's parts (internal).
// Thread-safety: reentrant.
#pragma once

#include <string>

#include <nlohmann/json.hpp>

namespace polarig::protocol::detail {

// Codes JSON-RPC itself defines; the application codes live in errors.cpp.
constexpr int kParseError = -32700;
constexpr int kInvalidRequest = -32600;
constexpr int kMethodNotFound = -32601;
constexpr int kInvalidParams = -32602;
constexpr int kInternalError = -32603;
constexpr int kNotAllowed = -32001;

// {code, message, data: {reason, ...extra}}
nlohmann::json rpcError(int code, const std::string& reason, const std::string& message,
                        nlohmann::json extra = nlohmann::json::object());

nlohmann::json resultResponse(const nlohmann::json& id, nlohmann::json result);
nlohmann::json errorResponse(const nlohmann::json& id, nlohmann::json error);

// One line on the wire. Invalid UTF-8 coming from a handler (a file name,
// say) is replaced rather than thrown, so a response is always sent.
std::string toLine(const nlohmann::json& message);

}  // namespace polarig::protocol::detail
