// Errors as values across module boundaries, shaped like C++23 std::expected.
// Thread-safety: reentrant (plain values).
#pragma once

#include <string>
#include <utility>
#include <variant>

namespace polarig {

// One code per kind of failure. protocol/ maps each to a JSON-RPC error code
// (see protocol/src/errors.cpp), so the table of codes lives in one place.
enum class ErrorCode {
  InvalidParams,   // -32602: data.field names the field
  NotAllowed,      // -32001: wrong state (busy, no_session, timeout, ...)
  DeviceFault,     // -32002: data.device names the device
  NotFound,        // -32003
  Locked,          // -32004
  Unauthorized,    // -32005
  Storage,         // -32006
  Internal,        // -32603
};

struct Error {
  ErrorCode code = ErrorCode::Internal;
  std::string reason;   // stable machine-readable slug, e.g. "timeout"
  std::string message;  // one sentence an operator can act on
  std::string device;   // device id, for DeviceFault
  std::string field;    // parameter or config field, for InvalidParams

  // Prefixes context on the way up: "storage: " + message.
  Error&& context(const std::string& where) && {
    message = where + ": " + message;
    return std::move(*this);
  }
};

inline Error makeError(ErrorCode code, std::string reason, std::string message) {
  Error e;
  e.code = code;
  e.reason = std::move(reason);
  e.message = std::move(message);
  return e;
}

inline Error deviceError(std::string device, std::string reason, std::string message) {
  Error e = makeError(ErrorCode::DeviceFault, std::move(reason), std::move(message));
  e.device = std::move(device);
  return e;
}

inline Error paramError(std::string field, std::string reason, std::string message) {
  Error e = makeError(ErrorCode::InvalidParams, std::move(reason), std::move(message));
  e.field = std::move(field);
  return e;
}

template <typename T>
class [[nodiscard]] Result {
 public:
  Result(T value) : v_(std::move(value)) {}          // NOLINT(implicit)
  Result(Error error) : v_(std::move(error)) {}      // NOLINT(implicit)

  bool ok() const { return v_.index() == 0; }
  explicit operator bool() const { return ok(); }
  T& value() & { return std::get<0>(v_); }
  const T& value() const& { return std::get<0>(v_); }
  T&& value() && { return std::get<0>(std::move(v_)); }
  T* operator->() { return &value(); }
  const T* operator->() const { return &value(); }
  T& operator*() & { return value(); }
  const Error& error() const& { return std::get<1>(v_); }
  Error&& error() && { return std::get<1>(std::move(v_)); }

 private:
  std::variant<T, Error> v_;
};

template <>
class [[nodiscard]] Result<void> {
 public:
  Result() = default;
  Result(Error error) : error_(std::move(error)), ok_(false) {}  // NOLINT(implicit)

  bool ok() const { return ok_; }
  explicit operator bool() const { return ok_; }
  const Error& error() const& { return error_; }
  Error&& error() && { return std::move(error_); }

 private:
  Error error_;
  bool ok_ = true;
};

using Status = Result<void>;

}  // namespace polarig
