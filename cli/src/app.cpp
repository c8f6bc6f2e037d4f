#include "polarig/cli/app.h"

#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <cctype>
#include <cerrno>
#include <cstring>
#include <csignal>
#include <fstream>
#include <functional>
#include <iostream>
#include <optional>
#include <sstream>

#include "batch.h"
#include "context.h"
#include "polarig/cli/format.h"
#include "polarig/common/socket_path.h"
#include "polarig/geometry/calibration.h"
#include "polarig/geometry/geometry.h"
#include "polarig/reconstruction/reconstruct.h"

namespace polarig::cli {

using nlohmann::json;

namespace {

volatile std::sig_atomic_t gInterrupted = 0;

extern "C" void onSigint(int) { gInterrupted = 1; }

// No SA_RESTART: a blocking poll returns EINTR at once, and the client's
// sliced waits notice the flag within kInterruptPoll in any case.
void installSigintHandler() {
  struct sigaction sa {};
  sa.sa_handler = onSigint;
  sigemptyset(&sa.sa_mask);
  sa.sa_flags = 0;
  sigaction(SIGINT, &sa, nullptr);
}

Millis secondsToMillis(double s) { return Millis(static_cast<Millis::rep>(s * 1000.0 + 0.5)); }

bool allDigits(const std::string& s) {
  return !s.empty() && s.size() < 19 &&
         std::all_of(s.begin(), s.end(), [](unsigned char c) { return std::isdigit(c) != 0; });
}

std::string okOr(const json& result, const std::function<std::string(const json&)>& f) {
  if (result.is_object() && result.empty()) return "ok\n";
  return f(result);
}

}  // namespace

int exitCodeFor(const CallResult& r) {
  switch (r.status) {
    case ClientStatus::kOk:
      return kExitOk;
    case ClientStatus::kRpcError:
      // capture.wait says "timeout" as an error; to scripts it is a deadline.
      return r.error.code == -32001 && r.error.reason() == "timeout" ? kExitTimeout : kExitRpcError;
    case ClientStatus::kTimeout:
      return kExitTimeout;
    case ClientStatus::kConnectFailed:
    case ClientStatus::kClosed:
    case ClientStatus::kIoError:
      return kExitNoDaemon;
    case ClientStatus::kProtocolError:
      return kExitRpcError;
    case ClientStatus::kInterrupted:
      return kExitInterrupted;
  }
  return kExitRpcError;
}

json withLockKey(json params, const std::string& lock_key) {
  if (params.is_null()) params = json::object();
  if (!lock_key.empty() && params.is_object() && !params.contains("lock_key"))
    params["lock_key"] = lock_key;
  return params;
}

// ---- Context -------------------------------------------------------------

Context::Context(GlobalOptions options, std::ostream& out, std::ostream& err,
                 const volatile std::sig_atomic_t* interrupt)
    : options_(std::move(options)),
      out_(out),
      err_(err),
      path_(options_.connect.empty() ? resolveSocketPath(options_.socket) : options_.connect) {
  client_.setInterruptFlag(interrupt);
}

namespace {

// The token in a --token-file: its first line's last word, so the file may
// be a single token or a line copied from the daemon's tokens file.
std::optional<std::string> readToken(const std::string& file, std::string& error) {
  std::ifstream in(file);
  if (!in) {
    error = "cannot read the token file " + file + ": " + std::strerror(errno);
    return std::nullopt;
  }
  std::string line;
  while (std::getline(in, line)) {
    while (!line.empty() && std::isspace(static_cast<unsigned char>(line.back()))) line.pop_back();
    const auto first = line.find_first_not_of(" \t");
    if (first == std::string::npos || line[first] == '#') continue;
    const auto last_space = line.find_last_of(" \t");
    return last_space == std::string::npos ? line : line.substr(last_space + 1);
  }
  error = "the token file " + file + " holds no token";
  return std::nullopt;
}

}  // namespace

Millis Context::callTimeout() const { return secondsToMillis(options_.timeout_s); }

int Context::connect() {
  if (client_.connected()) return kExitOk;
  std::string error;
  const auto endpoint = parseEndpoint(path_, error);
  if (!endpoint) {
    err_ << "polarig: --connect " << error << "\n";
    return kExitUsage;
  }
  std::optional<std::string> token;
  if (endpoint->network()) {
    if (options_.token_file.empty()) {
      err_ << "polarig: " << path_ << " needs a token: --token-file FILE (or POLARIG_TOKEN_FILE)\n";
      return kExitUsage;
    }
    token = readToken(options_.token_file, error);
    if (!token) {
      err_ << "polarig: " << error << "\n";
      return kExitUsage;
    }
  }
  CallResult r = client_.connect(*endpoint, callTimeout());
  if (r.ok() && token) {
    r = client_.login(*token, callTimeout());
    if (!r.ok()) {
      client_.close();
      if (r.status == ClientStatus::kRpcError) {
        err_ << formatRpcError(r.error) << "\npolarig: the token in " << options_.token_file
             << " was not accepted by " << path_ << "\n";
        return kExitRpcError;
      }
      return report(r, "auth.login");
    }
  }
  if (r.ok()) return kExitOk;
  if (r.status == ClientStatus::kInterrupted) return kExitInterrupted;
  err_ << "polarig: cannot connect to polarigd at " << path_ << ": " << r.detail;
  if (endpoint->network())
    err_ << "\npolarig: is polarigd listening there (server.tcp / server.http in its rig config, or --http)?\n";
  else
    err_ << "\npolarig: is the daemon running? Start it with `polarigd` (or `polarigd --socket " << path_
         << "`), or point polarig at it with --socket PATH, POLARIG_SOCKET or --connect.\n";
  return kExitNoDaemon;
}

CallResult Context::rawCall(const std::string& method, const json& params, Millis timeout) {
  return client_.call(method, withLockKey(params, options_.lock_key), timeout);
}

int Context::report(const CallResult& r, const std::string& method) {
  const double secs = options_.timeout_s;
  switch (r.status) {
    case ClientStatus::kOk:
      return kExitOk;
    case ClientStatus::kRpcError:
      err_ << formatRpcError(r.error) << "\n";
      break;
    case ClientStatus::kTimeout:
      err_ << "polarig: no answer from polarigd at " << path_ << " to " << method << " within "
           << secs << " s (raise --timeout if the rig is busy)\n";
      break;
    case ClientStatus::kClosed:
    case ClientStatus::kIoError:
      err_ << "polarig: lost the connection to polarigd at " << path_ << " during " << method
           << ": " << r.detail << "\npolarig: did the daemon stop? Start it with `polarigd`.\n";
      break;
    case ClientStatus::kConnectFailed:
      err_ << "polarig: cannot connect to polarigd at " << path_ << "\n";
      break;
    case ClientStatus::kProtocolError:
      err_ << "polarig: " << path_ << " does not speak the polarig protocol: " << r.detail << "\n";
      break;
    case ClientStatus::kInterrupted:
      err_ << "polarig: interrupted\n";
      break;
  }
  return exitCodeFor(r);
}

int Context::call(const std::string& method, const json& params, json& result) {
  return call(method, params, result, callTimeout());
}

int Context::call(const std::string& method, const json& params, json& result, Millis timeout) {
  if (int rc = connect(); rc != kExitOk) return rc;
  CallResult r = rawCall(method, params, timeout);
  if (!r.ok()) return report(r, method);
  result = std::move(r.result);
  return kExitOk;
}

void Context::print(const json& result, const Formatter& human) {
  if (options_.json) {
    out_ << result.dump(-1, ' ', false, json::error_handler_t::replace) << "\n";
  } else {
    out_ << okOr(result, human);
  }
  out_.flush();
}

// ---- the command line ----------------------------------------------------

int runPolarig(int argc, char** argv, std::ostream& out, std::ostream& err) {
  gInterrupted = 0;
  installSigintHandler();

  GlobalOptions opts;
  CLI::App app{"polarig: drive polarigd, the light-stage capture daemon"};
  app.name("polarig");
  // Global options may follow the subcommand too: `polarig rig status --json`.
  app.fallthrough();
  app.require_subcommand(1);
  app.set_version_flag("--version", "polarig " POLARIG_VERSION);
  app.footer(
      "Exit codes: 0 ok; 1 the daemon returned an error (or the take did not complete); 2 usage;\n"
      "3 cannot connect / daemon gone; 4 timeout; 130 Ctrl-C while waiting. See docs/cli.md.");
  app.add_option("--socket", opts.socket,
                 "daemon socket (default: $POLARIG_SOCKET, $XDG_RUNTIME_DIR/polarig/polarigd.sock, "
                 "/run/polarig/polarigd.sock)");
  app.add_option("--connect", opts.connect,
                 "the daemon over the network: tcp://HOST:PORT (server.tcp) or ws://HOST:PORT (server.http); "
                 "beats --socket")
      ->envname("POLARIG_CONNECT");
  app.add_option("--token-file", opts.token_file, "file holding the token for --connect (auth.login)")
      ->envname("POLARIG_TOKEN_FILE");
  app.add_flag("--json", opts.json, "print the raw result JSON, one line");
  app.add_option("--timeout", opts.timeout_s,
                 "seconds to wait for the daemon per call (default 10)")
      ->check(CLI::PositiveNumber);
  app.add_option("--lock-key", opts.lock_key, "lock key sent with every call (from `lock acquire`)")
      ->envname("POLARIG_LOCK_KEY");

  // Each leaf subcommand's callback installs the action to run once parsing
  // has succeeded; the action sees all option values by reference.
  std::function<int(Context&)> action;
  auto simple = [&](CLI::App* sub, std::string method, std::function<json()> params,
                    Formatter human) {
    sub->callback([&action, method, params, human] {
      action = [method, params, human](Context& ctx) {
        json result;
        if (int rc = ctx.call(method, params(), result); rc != kExitOk) return rc;
        ctx.print(result, human);
        return kExitOk;
      };
    });
  };
  auto none = [] { return json::object(); };

  // rig
  auto* rig = app.add_subcommand("rig", "the rig as a whole")->require_subcommand(1);
  simple(rig->add_subcommand("info", "name, version, devices and protocols"), "rig.info", none,
         formatRigInfo);
  simple(rig->add_subcommand("status", "state, session, take in progress, counters"), "rig.status",
         none, formatRigStatus);

  // devices
  auto* devices =
      app.add_subcommand("devices", "cameras, lights, polarizers, triggers")->require_subcommand(1);
  simple(devices->add_subcommand("list", "every device with its state"), "devices.list", none,
         formatDevices);
  simple(devices->add_subcommand("probe",
                                 "what hardware answers (cameras, GPIO chips, FTDI bridges, Modbus units) "
                                 "against what the rig config expects"),
         "devices.probe", none, formatProbe);
  std::string dev_id, dev_pattern, dev_state;
  auto* dev_set =
      devices->add_subcommand("set", "manual control for framing and focusing (no take running)");
  dev_set->add_option("ID", dev_id, "device id")->required();
  auto* dev_what = dev_set->add_option_group("setting", "exactly one of");
  dev_what->add_option("--pattern", dev_pattern, "light pattern");
  dev_what->add_option("--state", dev_state, "polarizer state")
      ->check(CLI::IsMember({"cross", "parallel"}));
  dev_what->require_option(1);
  simple(
      dev_set, "devices.set",
      [&] {
        json p = {{"id", dev_id}};
        if (!dev_pattern.empty()) p["pattern"] = dev_pattern;
        if (!dev_state.empty()) p["state"] = dev_state;
        return p;
      },
      formatResult);

  // session
  auto* session =
      app.add_subcommand("session", "capture sessions (one subject each)")->require_subcommand(1);
  std::string subject, operator_name, notes, session_id, list_subject;
  auto* s_open = session->add_subcommand("open", "open a session for a subject");
  s_open->add_option("SUBJECT", subject, "subject name ([A-Za-z0-9._-], 1-64)")->required();
  auto* op_opt = s_open->add_option("--operator", operator_name, "operator name");
  auto* notes_opt = s_open->add_option("--notes", notes, "free text");
  simple(
      s_open, "session.open",
      [&, op_opt, notes_opt] {
        json p = {{"subject", subject}};
        if (op_opt->count()) p["operator"] = operator_name;
        if (notes_opt->count()) p["notes"] = notes;
        return p;
      },
      formatResult);
  simple(session->add_subcommand("close", "close the open session"), "session.close", none,
         formatResult);
  auto* s_get = session->add_subcommand("get", "a session's manifest (default: the open one)");
  auto* sid_opt = s_get->add_option("ID", session_id, "session id");
  simple(
      s_get, "session.get",
      [&, sid_opt] {
        json p = json::object();
        if (sid_opt->count()) p["session_id"] = session_id;
        return p;
      },
      formatResult);
  auto* s_list = session->add_subcommand("list", "sessions on disk");
  auto* subj_opt = s_list->add_option("--subject", list_subject, "only this subject's");
  simple(
      s_list, "session.list",
      [&, subj_opt] {
        json p = json::object();
        if (subj_opt->count()) p["subject"] = list_subject;
        return p;
      },
      formatSessions);

  // capture
  auto* capture = app.add_subcommand("capture", "takes")->require_subcommand(1);
  std::string expression, protocol, take_id;
  bool wait = false, immediate = false;
  double wait_timeout_s = 600.0;
  double recon_wait_s = 60.0;
  auto* c_start = capture->add_subcommand("start", "start a take of an expression");
  c_start->add_option("EXPRESSION", expression, "expression name ([A-Za-z0-9._-], 1-64)")
      ->required();
  auto* proto_opt =
      c_start->add_option("--protocol", protocol, "capture protocol (default: the rig's)");
  c_start->add_flag("--wait", wait, "follow the take's shots, then print its outcome");
  c_start
      ->add_option("--wait-timeout", wait_timeout_s,
                   "with --wait: give up waiting after S seconds (default 600)")
      ->check(CLI::PositiveNumber);
  c_start
      ->add_option("--recon-wait", recon_wait_s,
                   "with --wait: after a complete take, wait up to S seconds for the daemon's "
                   "reconstruction and its retake advice (default 60; 0: do not wait)")
      ->check(CLI::NonNegativeNumber);
  c_start->callback([&, proto_opt] {
    action = [&, proto_opt](Context& ctx) {
      json p = {{"expression", expression}};
      if (proto_opt->count()) p["protocol"] = protocol;
      if (wait) return runCaptureStartWait(ctx, p, wait_timeout_s, recon_wait_s, ::isatty(STDERR_FILENO) == 1);
      json result;
      if (int rc = ctx.call("capture.start", p, result); rc != kExitOk) return rc;
      ctx.print(result, formatResult);
      return kExitOk;
    };
  });

  double take_timeout_s = 600.0;
  auto* c_wait = capture->add_subcommand("wait", "wait for a take to end and print its outcome");
  c_wait->add_option("TAKE_ID", take_id, "take id (from capture start)")->required();
  c_wait->add_option("--timeout", take_timeout_s, "seconds to wait for the take (default 600)")
      ->check(CLI::PositiveNumber);
  c_wait->callback([&] {
    action = [&](Context& ctx) {
      json p = {{"take_id", take_id}, {"timeout_s", take_timeout_s}};
      json result;
      // The daemon holds the call for up to timeout_s; allow it the usual
      // per-call margin on top to answer.
      if (int rc = ctx.call("capture.wait", p, result,
                            secondsToMillis(take_timeout_s) + ctx.callTimeout());
          rc != kExitOk)
        return rc;
      return reportTakeOutcome(ctx, result, json());
    };
  });

  auto* c_pause = capture->add_subcommand(
      "pause", "pause after the take in progress (or now with --immediate)");
  c_pause->add_flag("--immediate", immediate,
                    "stop after the current shot; the take becomes interrupted");
  simple(
      c_pause, "capture.pause",
      [&] {
        return json{{"mode", immediate ? "immediate" : "deferred"}};
      },
      formatResult);
  simple(capture->add_subcommand("resume", "resume after a pause"), "capture.resume", none,
         formatResult);
  simple(capture->add_subcommand("abort", "stop now; the take becomes aborted, the queue stops"),
         "capture.abort", none, formatResult);

  // queue
  auto* queue = app.add_subcommand("queue", "scripted capture sequences, kept in the daemon")
                    ->require_subcommand(1);
  std::vector<std::string> q_expressions;
  std::string q_protocol, q_prompt, q_file, item_id;
  bool q_hold = false, q_front = false;
  int q_position = 0;
  auto* q_add = queue->add_subcommand("add", "add expressions to the queue");
  auto* qe_opt = q_add->add_option("EXPRESSION", q_expressions, "expressions, one item each");
  auto* qp_opt = q_add->add_option("--protocol", q_protocol, "capture protocol for these items");
  auto* qh_opt = q_add->add_flag("--hold", q_hold, "wait for `queue continue` before each item");
  auto* qpr_opt =
      q_add->add_option("--prompt", q_prompt, "what the operator tells the subject at the hold");
  auto* qf_opt =
      q_add
          ->add_option("--file", q_file,
                       "items from a JSON file: [{expression, protocol?, hold?, prompt?}]")
          ->check(CLI::ExistingFile);
  auto* qfront_opt = q_add->add_flag("--front", q_front, "add at the front");
  auto* qpos_opt = q_add->add_option("--position", q_position, "add at this index")
                       ->check(CLI::NonNegativeNumber);
  qpr_opt->needs(qh_opt);
  qfront_opt->excludes(qpos_opt);
  qf_opt->excludes(qe_opt)->excludes(qp_opt)->excludes(qh_opt)->excludes(qpr_opt);
  q_add->callback([&, qf_opt, qe_opt, qp_opt, qpos_opt] {
    if (!qf_opt->count() && !qe_opt->count()) throw CLI::RequiredError("EXPRESSION or --file");
    action = [&, qf_opt, qp_opt, qpos_opt](Context& ctx) {
      json items = json::array();
      if (qf_opt->count()) {
        std::ifstream in(q_file);
        json doc = json::parse(in, nullptr, false);
        if (doc.is_object() && doc.contains("items")) doc = doc["items"];
        if (doc.is_object()) doc = json::array({doc});
        if (!doc.is_array()) {
          ctx.err() << "polarig: " << q_file << " is not a JSON array of items\n";
          return kExitUsage;
        }
        items = doc;
      } else {
        for (const auto& e : q_expressions) {
          json item = {{"expression", e}};
          if (qp_opt->count()) item["protocol"] = q_protocol;
          if (q_hold) item["hold"] = true;
          if (q_hold && !q_prompt.empty()) item["prompt"] = q_prompt;
          items.push_back(item);
        }
      }
      json p = {{"items", items}};
      if (q_front)
        p["position"] = "front";
      else if (qpos_opt->count())
        p["position"] = q_position;
      json result;
      if (int rc = ctx.call("queue.add", p, result); rc != kExitOk) return rc;
      ctx.print(result, [](const json& r) {
        const json added = r.value("items", json::array());
        return added.empty() ? formatResult(r)
                             : formatObjectTable(
                                   added, {"item_id", "expression", "protocol", "hold", "prompt"});
      });
      return kExitOk;
    };
  });
  simple(queue->add_subcommand("list", "the queued items"), "queue.list", none, formatQueue);
  auto* q_remove = queue->add_subcommand("remove", "remove one item");
  q_remove->add_option("ITEM_ID", item_id, "item id (from queue list)")->required();
  q_remove->callback([&] {
    action = [&](Context& ctx) {
      if (int rc = ctx.connect(); rc != kExitOk) return rc;
      CallResult r = ctx.rawCall("queue.remove", {{"item_id", item_id}}, ctx.callTimeout());
      // Item ids are strings in our daemon; should one number them, a
      // numeric argument is retried as a number instead of failing.
      if (r.status == ClientStatus::kRpcError && r.error.code == -32602 && allDigits(item_id))
        r = ctx.rawCall("queue.remove", {{"item_id", std::stoll(item_id)}}, ctx.callTimeout());
      if (!r.ok()) return ctx.report(r, "queue.remove");
      ctx.print(r.result, formatResult);
      return kExitOk;
    };
  });
  simple(queue->add_subcommand("clear", "remove every item"), "queue.clear", none, formatResult);
  simple(queue->add_subcommand("start", "run the items in order in the open session"),
         "queue.start", none, formatResult);
  simple(queue->add_subcommand("continue", "go on past a hold"), "queue.continue", none,
         formatResult);
  simple(queue->add_subcommand("stop", "stop after the take in progress"), "queue.stop", none,
         formatResult);

  // events
  std::vector<std::string> topics;
  auto* events = app.add_subcommand("events", "follow the event stream until Ctrl-C");
  events->add_option("--topic", topics, "only events whose type starts with PREFIX (repeatable)")
      ->allow_extra_args(false);
  events->callback([&] { action = [&](Context& ctx) { return runEvents(ctx, topics); }; });

  // lock
  auto* lock = app.add_subcommand("lock", "one controlling client, any number of observers")
                   ->require_subcommand(1);
  std::string owner, release_key;
  auto* l_acquire = lock->add_subcommand("acquire", "take the lock; prints the key");
  l_acquire->add_option("OWNER", owner, "who holds it (shown to others)")->required();
  l_acquire->callback([&] {
    action = [&](Context& ctx) {
      json result;
      if (int rc = ctx.call("lock.acquire", {{"owner", owner}}, result); rc != kExitOk) return rc;
      ctx.print(result, formatResult);
      if (!ctx.options().json && result.contains("lock_key"))
        ctx.err() << "polarig: pass --lock-key " << scalarText(result["lock_key"])
                  << " (or export POLARIG_LOCK_KEY) to drive the rig\n";
      return kExitOk;
    };
  });
  auto* l_release = lock->add_subcommand("release", "give the lock back");
  l_release->add_option("KEY", release_key, "the key from lock acquire")->required();
  simple(
      l_release, "lock.release",
      [&] {
        return json{{"lock_key", release_key}};
      },
      formatResult);

  // sim
  auto* sim = app.add_subcommand("sim", "simulated devices")->require_subcommand(1);
  std::string fault_device, fault;
  int fault_count = 1;
  auto* s_fault = sim->add_subcommand("fault", "inject a fault into a sim device");
  s_fault->add_option("DEVICE", fault_device, "device id")->required();
  s_fault
      ->add_option("FAULT", fault,
                   "drop_frame, corrupt_frame, timeout, disconnect, reconnect, stuck, slow")
      ->required();
  auto* count_opt = s_fault->add_option("--count", fault_count, "operations affected (default 1)")
                        ->check(CLI::PositiveNumber);
  simple(
      s_fault, "sim.fault",
      [&, count_opt] {
        json p = {{"device", fault_device}, {"fault", fault}};
        if (count_opt->count()) p["count"] = fault_count;
        return p;
      },
      formatResult);

  // reconstruct: offline, no daemon (SESSION_FORMAT.md "Reconstruction outputs").
  std::string recon_dir, recon_camera;
  int recon_threads = 2;
  auto* recon = app.add_subcommand(
      "reconstruct", "normal and albedo maps of a take on disk, and its geometry when calibrated (no daemon)");
  recon->add_option("TAKE_DIR", recon_dir, "the take directory (holds take.json)");
  BatchOptions batch;
  recon->add_option("--session", batch.sessions, "every complete take of this session directory (repeatable)");
  recon->add_option("--runner", batch.runner, "with --session: local (here, default) or slurm (through polarigd)")
      ->check(CLI::IsMember({"local", "slurm"}));
  recon->add_flag("--only-missing", batch.only_missing, "with --session: skip takes that have every camera's maps");
  recon->add_option("--wait-timeout", batch.timeout_s, "with --runner slurm: seconds to wait for the last take (default 3600)")
      ->check(CLI::PositiveNumber);
  auto* recon_cam_opt = recon->add_option("--camera", recon_camera, "only this camera");
  recon->add_option("--threads", recon_threads, "threads for the per-pixel work (default 2)")
      ->check(CLI::PositiveNumber);
  double recon_sigma_d = 0, recon_sigma_s = 0;
  auto* recon_sd_opt =
      recon->add_option("--diffuse-sigma", recon_sigma_d,
                        "Gaussian filter of the diffuse normals, pixels (0: off; default: chosen per take)")
          ->check(CLI::Range(0.0, 20.0));
  auto* recon_ss_opt =
      recon->add_option("--specular-sigma", recon_sigma_s,
                        "Gaussian filter of the specular normals, pixels (0: off; default: chosen per take)")
          ->check(CLI::Range(0.0, 20.0));
  bool recon_per_region = false;
  recon->add_flag("--per-region-filter", recon_per_region,
                  "with a width chosen from the data: also a width per region of the map, blended without seams");
  bool recon_no_geometry = false, recon_geometry_only = false, recon_uncalibrated = false;
  const geometry::GeometryOptions geometry_defaults;
  double recon_lambda = geometry_defaults.refine.lambda;
  recon->add_flag("--no-geometry", recon_no_geometry, "maps only: no stereo, refinement or mesh");
  recon->add_flag("--geometry-only", recon_geometry_only, "geometry from the maps already in recon/ (no maps)");
  recon->add_flag("--uncalibrated", recon_uncalibrated,
                  "geometry from take.json's cameras even without a calibration file (e.g. a sim rig's exact numbers)");
  recon->add_option("--lambda", recon_lambda, "refinement: weight of the stereo positions against the normals")
      ->check(CLI::Range(1e-6, 1.0))
      ->capture_default_str();
  std::vector<std::string> recon_pairs;
  recon->add_option("--pair", recon_pairs,
                    "geometry: a stereo pair REF,OTHER (camera ids; repeatable; default: each camera with its nearest "
                    "by baseline)");
  recon->callback([&, recon_cam_opt, recon_sd_opt, recon_ss_opt] {
    action = [&, recon_cam_opt, recon_sd_opt, recon_ss_opt](Context& ctx) {
      reconstruction::ReconOptions o;
      if (recon_cam_opt->count()) o.camera = recon_camera;
      o.threads = recon_threads;
      if (recon_sd_opt->count()) o.diffuse_normal_sigma_px = recon_sigma_d;
      if (recon_ss_opt->count()) o.specular_normal_sigma_px = recon_sigma_s;
      o.per_region_filter = recon_per_region;
      if (!batch.sessions.empty()) {
        if (!recon_dir.empty()) {
          ctx.err() << "polarig: reconstruct: give TAKE_DIR or --session, not both\n";
          return kExitUsage;
        }
        batch.recon = o;
        return runReconstructSessions(ctx, batch);
      }
      if (recon_dir.empty()) {
        ctx.err() << "polarig: reconstruct: TAKE_DIR or --session DIR is required\n";
        return kExitUsage;
      }
      // --pair checked before anything is written.
      std::vector<std::pair<std::string, std::string>> pairs;
      for (const std::string& p : recon_pairs) {
        const auto comma = p.find(',');
        if (comma == std::string::npos || comma == 0 || comma + 1 == p.size() ||
            p.find(',', comma + 1) != std::string::npos) {
          ctx.err() << "polarig: reconstruct: --pair \"" << p << "\": want REF,OTHER (two camera ids)\n";
          return kExitUsage;
        }
        pairs.emplace_back(p.substr(0, comma), p.substr(comma + 1));
      }
      // Geometry when take.json has two calibrated cameras (SESSION_FORMAT.md
      // 1.1); decided before the maps so a bad manifest writes nothing.
      std::optional<std::string> geometry_skipped, geometry_error;
      if (recon_no_geometry) {
        geometry_skipped = "--no-geometry";
      } else if (recon_cam_opt->count() && !recon_geometry_only) {
        geometry_skipped = "--camera: one camera's maps";
      } else {
        // A manifest the maps reject is reported in the maps' words first.
        auto why = geometry::geometrySkipReason(recon_dir, !recon_uncalibrated);
        if (why)
          geometry_skipped = why.value();
        else
          geometry_error = why.error().message;
      }
      json result = json::object();
      if (!recon_geometry_only) {
        auto r = reconstruction::reconstructTake(recon_dir, o);
        if (!r) {
          // One line naming the file or shot; bad input is exit status 2.
          ctx.err() << "polarig: reconstruct: " << r.error().message << "\n";
          return kExitUsage;
        }
        result = {{"outputs", r.value().outputs}, {"metrics", r.value().metrics}, {"seconds", r.value().seconds}};
      } else if (geometry_skipped) {
        ctx.err() << "polarig: reconstruct: no geometry: " << *geometry_skipped << "\n";
        return kExitUsage;
      }
      if (geometry_error) {
        ctx.err() << "polarig: reconstruct: geometry: " << *geometry_error << "\n";
        return kExitUsage;
      }
      if (geometry_skipped) {
        result["geometry"] = {{"skipped", *geometry_skipped}};
      } else {
        geometry::GeometryOptions g;
        g.threads = recon_threads;
        // As the maps and polarigd's worker write theirs, so a take's files
        // are the same whichever ran it (the slurm runner runs this).
        g.exr_compression = o.exr_compression;
        g.refine.lambda = recon_lambda;
        g.require_calibration = !recon_uncalibrated;
        g.pairs = pairs;
        auto gr = geometry::reconstructGeometry(recon_dir, g);
        if (!gr) {
          ctx.err() << "polarig: reconstruct: geometry: " << gr.error().message << "\n";
          return kExitUsage;
        }
        result["geometry"] = {{"outputs", gr->outputs}, {"metrics", gr->metrics}, {"seconds", gr->seconds}};
      }
      ctx.print(result, [](const json& j) {
        std::ostringstream os;
        const json maps = j.value("outputs", json::object());
        for (const auto& [cam, dirs] : maps.items()) {
          const json& m = j.at("metrics").at("cameras").at(cam);
          os << cam << ": " << dirs.value("dir", "") << "\n";
          char line[200];
          std::snprintf(line, sizeof line, "  valid %.1f %%, saturated %.2f %%, specular negative %.2f %%",
                        100 * m.value("valid_fraction", 0.0), 100 * m.value("saturated_fraction", 0.0),
                        100 * m.value("specular_negative_fraction", 0.0));
          os << line;
          const json& motion = m.at("motion").at("score");
          if (motion.is_number()) os << ", motion " << motion.get<double>();
          os << "\n";
        }
        if (j.contains("metrics") && j.at("metrics").value("retake_advised", false)) {
          os << "retake advised:";
          for (const auto& reason : j.at("metrics").at("reasons")) os << " " << reason.get<std::string>() << ";";
          os << "\n";
        }
        const json& g = j.at("geometry");
        if (g.contains("skipped")) os << "geometry: skipped (" << g.value("skipped", "") << ")\n";
        const json meshes = g.value("outputs", json::object());
        for (const auto& [cam, gout] : meshes.items()) {
          const json& m = g.at("metrics").at(cam);
          char line[160];
          std::snprintf(line, sizeof line, "  coverage %.1f %%, %zu vertices, %zu triangles, %.2f s\n",
                        100 * m.value("coverage", 0.0), m.at("mesh").value("vertices", std::size_t{0}),
                        m.at("mesh").value("faces", std::size_t{0}), g.value("seconds", 0.0));
          os << "geometry " << cam << " (with " << m.at("pair").at(1).get<std::string>() << "): mesh "
             << gout.value("mesh", "") << "\n" << line;
        }
        char t[64];
        std::snprintf(t, sizeof t, "done in %.2f s\n", j.value("seconds", 0.0) + g.value("seconds", 0.0));
        os << t;
        return os.str();
      });
      return kExitOk;
    };
  });

  // calibrate: offline, no daemon (SESSION_FORMAT.md "Calibration").
  std::string cal_dir, cal_board, cal_out;
  int cal_reference = 0, cal_threads = 2;
  auto* cal = app.add_subcommand("calibrate", "camera intrinsics, distortion and rig poses from a ChArUco take (no daemon)");
  cal->add_option("TAKE_DIR", cal_dir, "the calibration take's directory (holds take.json)")->required();
  auto* cal_board_opt = cal->add_option(
      "--board", cal_board, "the board, overriding take.json: SXxSY:SQUARE_M:MARKER_M:DICT (7x5:0.04:0.03:DICT_5X5_100) or JSON");
  cal->add_option("--reference-shot", cal_reference, "the shot whose board pose fixes the rig frame (default 0)")
      ->check(CLI::NonNegativeNumber);
  auto* cal_out_opt = cal->add_option("--out", cal_out, "the calibration file to write (default TAKE_DIR/calibration.json)");
  cal->add_option("--threads", cal_threads, "threads for corner detection (default 2)")->check(CLI::PositiveNumber);
  cal->callback([&, cal_board_opt, cal_out_opt] {
    action = [&, cal_board_opt, cal_out_opt](Context& ctx) {
      geometry::CalibrateOptions o;
      if (cal_board_opt->count()) {
        auto b = geometry::parseBoardSpec(cal_board);
        if (!b) {
          ctx.err() << "polarig: calibrate: " << b.error().message << "\n";
          return kExitUsage;
        }
        o.board = b.value();
      }
      if (cal_out_opt->count()) o.out = cal_out;
      o.reference_shot = cal_reference;
      o.threads = cal_threads;
      auto r = geometry::calibrateTake(cal_dir, o);
      if (!r) {
        // One line naming the shot, camera or file; bad input is exit status 2.
        ctx.err() << "polarig: calibrate: " << r.error().message << "\n";
        return kExitUsage;
      }
      json cams = json::array();
      for (const auto& c : r->solution.cameras)
        cams.push_back({{"id", c.model.id}, {"rms_px", c.rms_px}, {"views", c.views}, {"corners", c.corners},
                        {"fx", c.model.fx}, {"fy", c.model.fy}, {"cx", c.model.cx}, {"cy", c.model.cy},
                        {"centre_m", {c.model.centre()[0], c.model.centre()[1], c.model.centre()[2]}}});
      const json result = {{"file", r->file.string()}, {"id", r->calibration.value("id", "")},
                           {"rms_px", r->solution.rms_px}, {"cameras", cams}, {"seconds", r->seconds}};
      ctx.print(result, [](const json& j) {
        std::ostringstream os;
        for (const json& c : j.at("cameras")) {
          char line[256];
          const json& p = c.at("centre_m");
          std::snprintf(line, sizeof line,
                        "%s: RMS reprojection %.3f px (%d views, %d corners); f %.1f %.1f px, c %.1f %.1f px, "
                        "centre (%.4f, %.4f, %.4f) m\n",
                        c.value("id", "").c_str(), c.value("rms_px", 0.0), c.value("views", 0), c.value("corners", 0),
                        c.value("fx", 0.0), c.value("fy", 0.0), c.value("cx", 0.0), c.value("cy", 0.0),
                        p[0].get<double>(), p[1].get<double>(), p[2].get<double>());
          os << line;
        }
        char t[512];
        std::snprintf(t, sizeof t, "wrote %s (%s) in %.2f s\n", j.value("file", "").c_str(), j.value("id", "").c_str(),
                      j.value("seconds", 0.0));
        os << t;
        return os.str();
      });
      return kExitOk;
    };
  });

  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    // --help is a "success" parse error; everything else is a usage error.
    const int rc = app.exit(e, out, err);
    return rc == 0 ? kExitOk : kExitUsage;
  }
  if (!action) {
    err << app.help();
    return kExitUsage;
  }
  Context ctx(opts, out, err, &gInterrupted);
  return action(ctx);
}

}  // namespace polarig::cli
