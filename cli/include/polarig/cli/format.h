// Human-readable rendering of polarigd results and events for the `polarig`
// command: aligned "key: value" blocks, tables for lists, one line per event,
// the shot progress bar. Pure functions of their JSON input (no I/O), kept
// apart from main so tests can pin the output down. Tolerant by design: a
// field the daemon leaves out prints as "-", an unknown field still prints.
// Thread-safety: reentrant.
#pragma once

#include <nlohmann/json.hpp>
#include <string>
#include <utility>
#include <vector>

#include "polarig/cli/client.h"

namespace polarig::cli {

using KeyValues = std::vector<std::pair<std::string, std::string>>;

// A scalar as an operator reads it: strings unquoted, null "-", booleans
// yes/no; arrays of scalars joined with ", "; objects as compact k=v pairs.
std::string scalarText(const nlohmann::json& v);

// Nested objects flattened with dotted keys ("counters.frames_written");
// arrays of objects become "(N items)" here and are tabled separately.
KeyValues flatten(const nlohmann::json& obj, const std::string& prefix = {});

// "key: value" lines, values aligned one column past the longest key.
std::string formatKeyValues(const KeyValues& kv);

// A plain-text table: header row, then rows, columns padded to their widest
// cell (the last column is not padded, so lines carry no trailing blanks).
std::string formatTable(const std::vector<std::string>& headers,
                        const std::vector<std::vector<std::string>>& rows);

// A table of an array of objects. `columns` come first in that order; any
// other scalar keys the items carry are appended so nothing is hidden.
std::string formatObjectTable(const nlohmann::json& items, const std::vector<std::string>& columns);

// Any result object: its fields as key: value lines, then each array of
// objects as a titled table. The fallback for methods without a layout.
std::string formatResult(const nlohmann::json& result);

// Layouts of the methods whose results operators read most.
std::string formatRigInfo(const nlohmann::json& result);
std::string formatRigStatus(const nlohmann::json& result);
std::string formatDevices(const nlohmann::json& result);      // devices.list
std::string formatProbe(const nlohmann::json& result);        // devices.probe
std::string formatSessions(const nlohmann::json& result);     // session.list
std::string formatQueue(const nlohmann::json& result);        // queue.list
std::string formatTakeOutcome(const nlohmann::json& result);  // capture.wait

// One event as one line: "14:38:00.123 #42 shot.completed take_id=... shot=3".
// `time` may be an ISO string or a number of seconds (or ns) since the epoch.
std::string formatEvent(const nlohmann::json& params);
std::string formatEventTime(const nlohmann::json& time);
// An event's `time` in seconds (epoch or any fixed origin; only differences
// are used), or a negative value when it cannot be read.
double eventTimeSeconds(const nlohmann::json& time);

// "polarig: <message> (<reason>)", or without the parenthesis when the daemon
// gave no reason; data.field and data.device are named when present.
std::string formatRpcError(const RpcError& e);

// A shot's pattern as a short name whatever shape the daemon sends
// (a string, or an object carrying name/id).
std::string patternName(const nlohmann::json& pattern);

// "[#######........] 7/15 x-/cross 132 ms" (`width` cells between brackets;
// `total` <= 0 means unknown and draws an empty bar with "7/?").
std::string formatProgressBar(int done, int total, const std::string& pattern,
                              const std::string& polarization, long long shot_ms, int width = 15);
// The non-TTY form: "shot 7/15 x- cross".
std::string formatShotLine(int done, int total, const std::string& pattern,
                           const std::string& polarization);

// A retake advice found in a reconstruction.completed event's metrics or in a
// take's qc, as one sentence; "" when nothing advises a retake.
std::string retakeAdvice(const nlohmann::json& metrics_or_qc);

}  // namespace polarig::cli
