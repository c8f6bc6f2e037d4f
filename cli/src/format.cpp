#include "polarig/cli/format.h"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdio>
#include <ctime>
#include <map>
#include <set>

namespace polarig::cli {

using nlohmann::json;

namespace {

bool isArrayOfObjects(const json& v) { return v.is_array() && !v.empty() && v.front().is_object(); }

std::string upper(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(),
                 [](unsigned char c) { return static_cast<char>(std::toupper(c)); });
  return s;
}

std::string padRight(const std::string& s, std::size_t width) {
  return s.size() >= width ? s : s + std::string(width - s.size(), ' ');
}

void flattenInto(const json& obj, const std::string& prefix, KeyValues& out, bool skip_tables) {
  for (auto it = obj.begin(); it != obj.end(); ++it) {
    const std::string key = prefix + it.key();
    const json& v = it.value();
    if (v.is_object() && !v.empty()) {
      flattenInto(v, key + ".", out, false);
    } else if (isArrayOfObjects(v)) {
      if (!skip_tables) out.emplace_back(key, "(" + std::to_string(v.size()) + " items)");
    } else {
      out.emplace_back(key, scalarText(v));
    }
  }
}

// Key-value lines for `first` keys in that order, then every other key, then a
// titled table for each top-level array of objects (columns from `tables`).
std::string formatOrdered(const json& obj, const std::vector<std::string>& first,
                          const std::map<std::string, std::vector<std::string>>& tables) {
  if (!obj.is_object()) return scalarText(obj) + "\n";
  if (obj.empty()) return "ok\n";
  KeyValues kv;
  std::set<std::string> done;
  auto add = [&](const std::string& key) {
    auto it = obj.find(key);
    if (it == obj.end() || isArrayOfObjects(*it)) return;
    json one = json::object();
    one[key] = *it;
    flattenInto(one, "", kv, true);
  };
  for (const auto& k : first) {
    add(k);
    done.insert(k);
  }
  for (auto it = obj.begin(); it != obj.end(); ++it)
    if (!done.count(it.key())) add(it.key());
  std::string out = formatKeyValues(kv);
  for (auto it = obj.begin(); it != obj.end(); ++it) {
    if (!isArrayOfObjects(it.value())) continue;
    auto cols = tables.find(it.key());
    if (!out.empty()) out += "\n";
    out += it.key() + ":\n";
    out += formatObjectTable(it.value(),
                             cols != tables.end() ? cols->second : std::vector<std::string>{});
  }
  return out;
}

std::string quoteIfNeeded(const std::string& s) {
  if (!s.empty() && s.find_first_of(" \t\"=") == std::string::npos) return s;
  return json(s).dump();
}

std::string firstString(const json& obj, std::initializer_list<const char*> keys) {
  if (!obj.is_object()) return {};
  for (const char* k : keys) {
    auto it = obj.find(k);
    if (it == obj.end()) continue;
    if (it->is_string()) return it->get<std::string>();
    if (it->is_object()) {
      std::string nested = firstString(*it, {"message", "reason"});
      if (!nested.empty()) return nested;
    }
  }
  return {};
}

bool truthy(const json& v) {
  if (v.is_boolean()) return v.get<bool>();
  if (v.is_number()) return v.get<double>() != 0.0;
  if (v.is_string()) return v == "yes" || v == "true" || v == "advised";
  if (v.is_object()) return v.contains("advised") ? truthy(v["advised"]) : !v.empty();
  return false;
}

}  // namespace

std::string scalarText(const json& v) {
  switch (v.type()) {
    case json::value_t::null:
      return "-";
    case json::value_t::string:
      return v.get<std::string>();
    case json::value_t::boolean:
      return v.get<bool>() ? "yes" : "no";
    case json::value_t::array: {
      if (v.empty()) return "-";
      if (isArrayOfObjects(v)) return "(" + std::to_string(v.size()) + " items)";
      std::string s;
      for (const auto& e : v) {
        if (!s.empty()) s += ", ";
        s += scalarText(e);
      }
      return s;
    }
    case json::value_t::object: {
      if (v.empty()) return "-";
      std::string s;
      for (auto it = v.begin(); it != v.end(); ++it) {
        if (!s.empty()) s += " ";
        s += it.key() + "=" + quoteIfNeeded(scalarText(it.value()));
      }
      return s;
    }
    default:
      return v.dump(-1, ' ', false, json::error_handler_t::replace);
  }
}

KeyValues flatten(const json& obj, const std::string& prefix) {
  KeyValues out;
  if (obj.is_object()) flattenInto(obj, prefix, out, false);
  return out;
}

std::string formatKeyValues(const KeyValues& kv) {
  std::size_t width = 0;
  for (const auto& [k, v] : kv) width = std::max(width, k.size() + 1);
  std::string out;
  for (const auto& [k, v] : kv) out += padRight(k + ":", width + 1) + v + "\n";
  return out;
}

std::string formatTable(const std::vector<std::string>& headers,
                        const std::vector<std::vector<std::string>>& rows) {
  std::vector<std::size_t> width(headers.size(), 0);
  for (std::size_t c = 0; c < headers.size(); ++c) width[c] = headers[c].size();
  for (const auto& row : rows)
    for (std::size_t c = 0; c < row.size() && c < width.size(); ++c)
      width[c] = std::max(width[c], row[c].size());
  auto line = [&](const std::vector<std::string>& cells) {
    std::string s;
    for (std::size_t c = 0; c < headers.size(); ++c) {
      const std::string cell = c < cells.size() ? cells[c] : "-";
      s += c + 1 < headers.size() ? padRight(cell, width[c] + 2) : cell;
    }
    while (!s.empty() && s.back() == ' ') s.pop_back();
    return s + "\n";
  };
  std::string out = line(headers);
  for (const auto& row : rows) out += line(row);
  return out;
}

std::string formatObjectTable(const json& items, const std::vector<std::string>& columns) {
  std::vector<std::string> cols = columns;
  std::set<std::string> seen(cols.begin(), cols.end());
  for (const auto& item : items) {
    if (!item.is_object()) continue;
    for (auto it = item.begin(); it != item.end(); ++it)
      if (seen.insert(it.key()).second) cols.push_back(it.key());
  }
  std::vector<std::string> headers;
  for (const auto& c : cols) headers.push_back(upper(c));
  std::vector<std::vector<std::string>> rows;
  for (const auto& item : items) {
    std::vector<std::string> row;
    for (const auto& c : cols) {
      if (!item.is_object()) {
        row.push_back(row.empty() ? scalarText(item) : "-");
        continue;
      }
      auto it = item.find(c);
      row.push_back(it == item.end() ? "-" : scalarText(*it));
    }
    rows.push_back(std::move(row));
  }
  return formatTable(headers, rows);
}

std::string formatResult(const json& result) { return formatOrdered(result, {}, {}); }

std::string formatRigInfo(const json& result) {
  return formatOrdered(result, {"name", "version", "api", "sim", "protocols"},
                       {{"devices", {"id", "kind", "backend", "state"}}});
}

std::string formatRigStatus(const json& result) {
  if (!result.is_object()) return formatResult(result);
  KeyValues kv;
  kv.emplace_back("state", scalarText(result.value("state", json())));

  const json session = result.value("session", json());
  if (session.is_object()) {
    std::string s = scalarText(session.value("subject", json()));
    s += " (" + scalarText(session.value("session_id", json())) + ")";
    if (session.contains("takes")) s += ", " + scalarText(session["takes"]) + " takes";
    kv.emplace_back("session", s);
    if (session.contains("path")) kv.emplace_back("session.path", scalarText(session["path"]));
  } else {
    kv.emplace_back("session", "-");
  }

  const json take = result.value("take", json());
  if (take.is_object()) {
    std::string s = scalarText(take.value("expression", json()));
    if (take.contains("shot") || take.contains("shots"))
      s += " shot " + scalarText(take.value("shot", json())) + "/" +
           scalarText(take.value("shots", json()));
    s += " (" + scalarText(take.value("take_id", json())) + ")";
    kv.emplace_back("take", s);
  } else {
    kv.emplace_back("take", "-");
  }

  static const std::set<std::string> kShown = {"state", "session", "take", "status_uid"};
  for (auto it = result.begin(); it != result.end(); ++it) {
    if (kShown.count(it.key())) continue;
    json one = json::object();
    one[it.key()] = it.value();
    flattenInto(one, "", kv, false);
  }
  if (result.contains("status_uid"))
    kv.emplace_back("status_uid", scalarText(result["status_uid"]));
  return formatKeyValues(kv);
}

std::string formatDevices(const json& result) {
  const json devices = result.is_object() ? result.value("devices", json::array()) : result;
  if (!devices.is_array() || devices.empty()) return "no devices\n";
  return formatObjectTable(devices, {"id", "kind", "backend", "state"});
}

std::string formatProbe(const json& result) {
  if (!result.is_object()) return formatResult(result);
  std::string out;
  const json found = result.value("found", json::object());
  for (const char* kind : {"gige", "usb3vision", "v4l2", "gpio", "ftdi"}) {
    const json list = found.value(kind, json::array());
    out += std::string(kind) + ": " + (list.is_array() ? std::to_string(list.size()) : std::string("?")) + " found\n";
    if (list.is_array() && !list.empty()) {
      json rows = json::array();
      for (const json& item : list) {
        json row = json::object();
        for (const char* key : {"id", "address", "model", "serial", "name", "label", "path", "card", "vid", "pid"})
          if (item.is_object() && item.contains(key)) row[key] = item.at(key);
        rows.push_back(row);
      }
      std::vector<std::string> cols;
      for (const auto& [key, v] : rows.front().items()) cols.push_back(key);
      out += formatObjectTable(rows, cols);
    }
  }
  const json expected = result.value("expected", json::array());
  if (expected.is_array() && !expected.empty()) {
    out += "\nrig config:\n";
    out += formatObjectTable(expected, {"id", "kind", "backend", "state", "found", "problem"});
  }
  const json diffs = result.value("differences", json::array());
  out += "\n";
  if (!diffs.is_array() || diffs.empty()) return out + "no differences\n";
  out += "differences:\n";
  for (const json& d : diffs) out += "  " + scalarText(d) + "\n";
  return out;
}

std::string formatSessions(const json& result) {
  const json sessions = result.is_object() ? result.value("sessions", json::array()) : result;
  if (!sessions.is_array() || sessions.empty()) return "no sessions\n";
  return formatObjectTable(sessions, {"session_id", "subject", "takes", "closed", "path"});
}

std::string formatQueue(const json& result) {
  if (!result.is_object()) return formatResult(result);
  KeyValues kv;
  kv.emplace_back("running", scalarText(result.value("running", json())));
  const json current = result.value("current", json());
  kv.emplace_back("current", current.is_object() ? firstString(current, {"item_id", "expression"})
                                                 : scalarText(current));
  std::string out = formatKeyValues(kv);
  const json items = result.value("items", json::array());
  if (!items.is_array() || items.empty()) return out + "queue empty\n";
  return out + "\n" +
         formatObjectTable(items, {"item_id", "expression", "protocol", "hold", "prompt"});
}

std::string formatTakeOutcome(const json& result) {
  if (!result.is_object()) return formatResult(result);
  json shown = result;
  // shots may come as a count or as the shot entries; a count reads better.
  if (auto s = shown.find("shots"); s != shown.end() && s->is_array()) *s = s->size();
  std::string out = formatOrdered(shown, {"take_id", "status", "path", "shots"}, {});
  return out;
}

std::string formatEventTime(const json& time) {
  if (time.is_string()) return time.get<std::string>();
  if (!time.is_number()) return "-";
  // The daemon's clock is in ns internally; accept ns, ms or s since the epoch.
  const double secs = eventTimeSeconds(time);
  const auto whole = static_cast<std::time_t>(std::floor(secs));
  int millis = static_cast<int>(std::lround((secs - std::floor(secs)) * 1000.0));
  if (millis >= 1000) millis = 999;
  std::tm tm{};
  localtime_r(&whole, &tm);
  char buf[32];
  std::snprintf(buf, sizeof(buf), "%02d:%02d:%02d.%03d", tm.tm_hour, tm.tm_min, tm.tm_sec, millis);
  return buf;
}

double eventTimeSeconds(const json& time) {
  if (time.is_number()) {
    double secs = time.get<double>();
    if (secs > 1e17)
      secs /= 1e9;
    else if (secs > 1e14)
      secs /= 1e6;
    else if (secs > 1e11)
      secs /= 1e3;
    return secs;
  }
  if (time.is_string()) {
    // ISO 8601 "2026-12-12T14:38:00.123Z"; the zone is ignored, which is
    // fine for differences between events from one daemon.
    int y = 0, mo = 0, d = 0, h = 0, mi = 0;
    double s = 0;
    const std::string t = time.get<std::string>();
    if (std::sscanf(t.c_str(), "%d-%d-%dT%d:%d:%lf", &y, &mo, &d, &h, &mi, &s) == 6) {
      std::tm tm{};
      tm.tm_year = y - 1900;
      tm.tm_mon = mo - 1;
      tm.tm_mday = d;
      tm.tm_hour = h;
      tm.tm_min = mi;
      return static_cast<double>(timegm(&tm)) + s;
    }
  }
  return -1.0;
}

std::string formatEvent(const json& params) {
  if (!params.is_object()) return scalarText(params);
  std::string out = formatEventTime(params.value("time", json()));
  out += " #" + scalarText(params.value("seq", json()));
  out += " " + scalarText(params.value("type", json("event")));
  for (auto it = params.begin(); it != params.end(); ++it) {
    if (it.key() == "seq" || it.key() == "time" || it.key() == "type") continue;
    const json& v = it.value();
    std::string text;
    if (it.key() == "pattern")
      text = patternName(v);
    else if (v.is_array() && isArrayOfObjects(v))
      text = std::to_string(v.size());
    else if (v.is_object())
      text = "{" + scalarText(v) + "}";
    else
      text = scalarText(v);
    out += " " + it.key() + "=" + (v.is_object() ? text : quoteIfNeeded(text));
  }
  return out;
}

std::string formatRpcError(const RpcError& e) {
  std::string out =
      "polarig: " + (e.message.empty() ? std::string("the daemon returned an error") : e.message);
  const std::string reason = e.reason();
  if (!reason.empty())
    out += " (" + reason + ")";
  else
    out += " (code " + std::to_string(e.code) + ")";
  return out;
}

std::string patternName(const json& pattern) {
  if (pattern.is_string()) return pattern.get<std::string>();
  if (pattern.is_object()) {
    std::string s = firstString(pattern, {"name", "id", "wire"});
    if (!s.empty()) return s;
  }
  if (pattern.is_null()) return "";
  return scalarText(pattern);
}

std::string formatProgressBar(int done, int total, const std::string& pattern,
                              const std::string& polarization, long long shot_ms, int width) {
  width = std::max(width, 1);
  int filled = 0;
  if (total > 0) filled = std::clamp(done * width / total, 0, width);
  std::string out = "[" + std::string(static_cast<std::size_t>(filled), '#') +
                    std::string(static_cast<std::size_t>(width - filled), '.') + "] ";
  out += std::to_string(done) + "/" + (total > 0 ? std::to_string(total) : std::string("?"));
  std::string label = pattern;
  if (!polarization.empty()) label += (label.empty() ? "" : "/") + polarization;
  if (!label.empty()) out += " " + label;
  if (shot_ms >= 0) out += " " + std::to_string(shot_ms) + " ms";
  return out;
}

std::string formatShotLine(int done, int total, const std::string& pattern,
                           const std::string& polarization) {
  std::string out =
      "shot " + std::to_string(done) + "/" + (total > 0 ? std::to_string(total) : std::string("?"));
  if (!pattern.empty()) out += " " + pattern;
  if (!polarization.empty()) out += " " + polarization;
  return out;
}

std::string retakeAdvice(const json& m) {
  if (!m.is_object()) return {};
  for (const char* key : {"retake_advised", "retake", "advise_retake", "retake_recommended"}) {
    auto it = m.find(key);
    if (it == m.end() || !truthy(*it)) continue;
    std::string why = firstString(m, {"retake_reason", "reason", "why"});
    if (why.empty() && it->is_object()) why = firstString(*it, {"reason", "why", "message"});
    if (why.empty()) {
      for (const char* list : {"retake_reasons", "reasons"}) {
        auto r = m.find(list);
        if (r != m.end() && r->is_array() && !r->empty()) why = scalarText(*r);
      }
    }
    return why.empty() ? "retake advised" : "retake advised: " + why;
  }
  // The advice may sit one level down (qc.metrics, or a take's qc object).
  for (const char* nested : {"metrics", "qc", "reconstruction"}) {
    auto it = m.find(nested);
    if (it != m.end() && it->is_object()) {
      std::string s = retakeAdvice(*it);
      if (!s.empty()) return s;
    }
  }
  return {};
}

}  // namespace polarig::cli
