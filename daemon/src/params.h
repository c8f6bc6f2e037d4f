// Reading JSON-RPC params: each helper names the field in its -32602 error.
// Thread-safety: reentrant.
#pragma once

#include <optional>
#include <string>

#include <nlohmann/json.hpp>

#include "polarig/common/files.h"
#include "polarig/common/result.h"

namespace polarig::daemon {

inline Error missing(const std::string& field) {
  return paramError(field, "missing", "the parameter \"" + field + "\" is required");
}
inline Error wrongType(const std::string& field, const std::string& want) {
  return paramError(field, "wrong_type", "the parameter \"" + field + "\" must be " + want);
}

inline Result<std::optional<std::string>> optString(const nlohmann::json& p, const std::string& field) {
  if (!p.contains(field) || p.at(field).is_null()) return std::optional<std::string>();
  if (!p.at(field).is_string()) return wrongType(field, "a string");
  return std::optional<std::string>(p.at(field).get<std::string>());
}

inline Result<std::string> needString(const nlohmann::json& p, const std::string& field) {
  auto s = optString(p, field);
  if (!s) return std::move(s).error();
  if (!s.value()) return missing(field);
  return *s.value();
}

inline Result<std::string> needName(const nlohmann::json& p, const std::string& field) {
  auto s = needString(p, field);
  if (!s) return s;
  if (!isValidName(s.value()))
    return paramError(field, "invalid_name",
                      "\"" + field + "\" must be 1 to 64 characters of A-Z a-z 0-9 . _ -, not "
                      "starting with . or -");
  return s;
}

inline Result<std::optional<double>> optNumber(const nlohmann::json& p, const std::string& field) {
  if (!p.contains(field) || p.at(field).is_null()) return std::optional<double>();
  if (!p.at(field).is_number()) return wrongType(field, "a number");
  return std::optional<double>(p.at(field).get<double>());
}

inline Result<bool> optBool(const nlohmann::json& p, const std::string& field, bool dflt) {
  if (!p.contains(field) || p.at(field).is_null()) return dflt;
  if (!p.at(field).is_boolean()) return wrongType(field, "true or false");
  return p.at(field).get<bool>();
}

}  // namespace polarig::daemon
