// polarigd: the capture daemon. Loads the rig (the embedded simulated rig by
// default), takes its storage root, opens its devices, and then serves
// PROTOCOL.md on a Unix socket until SIGTERM or SIGINT, when the take in
// progress ends "interrupted" and everything written stays. Exit status:
// 0 after a clean stop, 2 for a config, device or storage-lock problem at
// start-up (the message names the file and field), 1 for anything else.
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include <csignal>
#include <cstdio>
#include <iostream>
#include <memory>

#include <CLI/CLI.hpp>
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>

#include "capture_service.h"
#include "config_check.h"
#include "console_dir.h"
#include "hardware.h"
#include "methods.h"
#include "polarig/common/files.h"
#include "reconstruction_methods.h"
#include "reconstruction_worker.h"
#include "service_notify.h"
#include "slurm_runner.h"
#include "polarig/common/socket_path.h"
#include "polarig/config/rig_config.h"
#include "polarig/drivers/link_supervisor.h"
#include "polarig/protocol/server.h"
#include "polarig/reconstruction/reconstruct.h"
#include "polarig/sim/backends.h"
#include "polarig/sim/stage/peers.h"
#include "polarig/storage/session_store.h"

namespace {

// Start-up failures: one line, a reason, non-zero exit (PROTOCOL.md).
int fail(const std::string& why, int code = 1) {
  std::fprintf(stderr, "polarigd: %s\n", why.c_str());
  return code;
}

// What the daemon's reconstructions use: the library's defaults, with the
// rig config's "reconstruction" settings on top.
polarig::reconstruction::ReconOptions reconOptions(const polarig::config::RigConfig& cfg) {
  polarig::reconstruction::ReconOptions o;
  o.motion_retake_threshold = cfg.motion_retake_threshold;
  if (cfg.diffuse_normal_sigma_px) o.diffuse_normal_sigma_px = *cfg.diffuse_normal_sigma_px;
  if (cfg.specular_normal_sigma_px) o.specular_normal_sigma_px = *cfg.specular_normal_sigma_px;
  return o;
}

// True if a daemon answers on `path` already: checked before the devices are
// touched, so a second daemon on the same socket changes nothing. (The
// server checks again when it binds.)
bool socketAnswers(const std::string& path) {
  if (path.size() >= sizeof(sockaddr_un::sun_path)) return false;
  const int fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return false;
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  std::snprintf(addr.sun_path, sizeof addr.sun_path, "%s", path.c_str());
  const bool answers = ::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) == 0;
  ::close(fd);
  return answers;
}

// Where a device comes from in the config, for start-up errors:
// "/etc/polarig/rig.json: devices[2] (camera cam0, backend aravis)".
std::string deviceWhere(const polarig::config::RigConfig& cfg, const std::string& id) {
  for (const auto& d : cfg.devices)
    if (d.id == id) return d.where + " (" + polarig::drivers::toString(d.kind) + " " + d.id + ", backend " + d.backend + ")";
  return cfg.source + ": device " + id;
}

const char* signalName(int sig) {
  switch (sig) {
    case SIGTERM: return "SIGTERM";
    case SIGINT: return "SIGINT";
    case SIGHUP: return "SIGHUP";
    case SIGUSR1: return "SIGUSR1";
    case SIGUSR2: return "SIGUSR2";
    case SIGTSTP: return "SIGTSTP";
    default: return "signal";
  }
}

// One line an operator can read in the log (SIGUSR1).
std::string statusLine(const nlohmann::json& st) {
  std::string line = "state " + st.value("state", std::string("?"));
  if (st["take"].is_object())
    line += ", take " + st["take"].value("take_id", std::string()) + " shot " +
            std::to_string(st["take"].value("shot", 0)) + "/" + std::to_string(st["take"].value("shots", 0));
  if (st["session"].is_object()) line += ", session " + st["session"].value("session_id", std::string());
  line += ", counters " + st.value("counters", nlohmann::json::object()).dump();
  return line;
}


// A camera whose pool holds fewer frames than a take needs frames to be
// written while the take runs: when the disk (or the writer threads' share of
// a loaded CPU) falls behind, the pool runs dry and frames are dropped and
// re-shot (`frames_dropped_no_buffer`). Legal, but said once at start.
void warnOfSmallFramePools(const polarig::config::RigConfig& cfg) {
  std::size_t most_shots = 0;
  for (const auto& [name, p] : cfg.protocols) most_shots = std::max(most_shots, p.shots.size());
  const std::size_t wanted = most_shots + cfg.sequencer.shots_in_flight + 1;
  for (std::size_t i = 0; i < cfg.devices.size(); ++i) {
    const auto& d = cfg.devices[i];
    if (d.kind == polarig::drivers::DeviceKind::Camera && d.pool_frames < wanted)
      spdlog::warn("{}: devices[{}].buffer_pool_frames {} (camera {}) holds less than a take of {} shots "
                   "(+{} in flight): frames are dropped whenever storage falls behind during a take; "
                   "{} would hold a whole take",
                   cfg.source, i, d.pool_frames, d.id, most_shots, cfg.sequencer.shots_in_flight + 1, wanted);
  }
}

}  // namespace

int main(int argc, char** argv) {
  using namespace polarig;
  CLI::App app{"polarigd: light-stage capture daemon"};
  std::string config_file, socket_flag, storage_flag, log_level = "info", check_config_file, http_flag, tokens_flag;
  app.add_option("--config", config_file, "rig config (JSON); default: the embedded simulated rig");
  app.add_option("--socket", socket_flag, "Unix socket path");
  app.add_option("--http", http_flag,
                 "HTTP listener (console, WebSocket /rpc, /files): HOST:PORT, or PORT for loopback; sets server.http");
  app.add_option("--tokens", tokens_flag, "tokens file (lines \"<role> <token>\", mode 0600); sets auth.tokens_file");
  app.add_option("--storage", storage_flag, "storage root (overrides the config)");
  app.add_option("--log-level", log_level, "trace, debug, info, warn, error")
      ->check(CLI::IsMember({"trace", "debug", "info", "warn", "error", "critical", "off"}));
  app.add_option("--check-config", check_config_file,
                 "validate a rig config without opening devices; exit 0 (ok) or 2 (bad)");
  app.set_version_flag("--version", "polarigd " POLARIG_VERSION);
  CLI11_PARSE(app, argc, argv);
  if (!check_config_file.empty()) return daemon::checkConfigFile(check_config_file, std::cout, std::cerr);

  auto logger = daemon::makeDaemonLogger("polarigd");
  spdlog::set_default_logger(logger);
  spdlog::set_level(spdlog::level::from_str(log_level));
  spdlog::set_pattern("%Y-%m-%d %H:%M:%S.%e %^%l%$ %v");

  // Block the signals an operator or a service manager sends by habit before
  // any thread starts, so only the sigwait loop below sees them and none of
  // them kills a take by its default action (docs/cli.md, "Signals").
  sigset_t handled_signals;
  sigemptyset(&handled_signals);
  for (int sig : {SIGTERM, SIGINT, SIGHUP, SIGUSR1, SIGUSR2, SIGTSTP}) sigaddset(&handled_signals, sig);
  pthread_sigmask(SIG_BLOCK, &handled_signals, nullptr);
  std::signal(SIGPIPE, SIG_IGN);  // a client gone mid-answer is an EPIPE, not a death
  // A daemon started from a terminal and put in the background must not stop
  // when it writes its log there.
  std::signal(SIGTTOU, SIG_IGN);
  std::signal(SIGTTIN, SIG_IGN);

  config::RigConfig cfg;
  try {
    cfg = config_file.empty() ? config::loadEmbeddedRig() : config::loadRigFile(config_file);
  } catch (const config::ConfigError& e) {
    return fail(std::string("bad config: ") + e.what(), 2);
  } catch (const std::exception& e) {
    return fail(std::string("bad config: ") + e.what(), 2);
  }
  if (!storage_flag.empty()) cfg.storage.root = std::filesystem::absolute(storage_flag).lexically_normal();
  warnOfSmallFramePools(cfg);
  std::shared_ptr<const protocol::Tokens> tokens;
  try {
    if (!http_flag.empty()) cfg.server.http = config::parseListenAddress(http_flag, "--http", "server.http");
  } catch (const config::ConfigError& e) {
    return fail(std::string("bad config: ") + e.what(), 2);
  }
  if (!tokens_flag.empty()) cfg.auth.tokens_file = std::filesystem::absolute(tokens_flag).lexically_normal();
  if ((cfg.server.tcp || cfg.server.http) && cfg.auth.tokens_file.empty())
    return fail("bad config: " + cfg.source + ": " + (cfg.server.tcp ? "server.tcp" : "server.http") +
                    " needs auth.tokens_file (or --tokens FILE): without tokens nobody could log in",
                2);
  if (!cfg.auth.tokens_file.empty()) {
    auto loaded = protocol::Tokens::load(cfg.auth.tokens_file);
    if (!loaded) return fail("bad config: auth.tokens_file: " + loaded.error().message, 2);
    tokens = std::make_shared<const protocol::Tokens>(std::move(loaded).value());
  }
  const std::string socket_path = resolveSocketPath(socket_flag, cfg.server.socket);

  // Who may read the captures: every file and directory polarigd creates,
  // and (through the umask) what libraries write for it.
  setFileModes({cfg.storage.file_mode, cfg.storage.dir_mode, cfg.storage.group});
  ::umask(~cfg.storage.dir_mode & 0777);

  // The storage root first: a second daemon on the same root stops here,
  // before it has recovered (rewritten) anything or opened a device.
  auto format = storage::parseFrameFormat(cfg.storage.frame_format);
  if (!format) return fail("bad config: " + format.error().message, 2);
  storage::FrameWriter writer({format.value(), cfg.storage.writer_threads, cfg.storage.sync});
  storage::SessionStore store(cfg.storage.root, writer);
  if (auto st = store.init(); !st) {
    if (st.error().reason == "storage_locked") return fail(st.error().message, 2);
    return fail("storage not writable: " + st.error().message);
  }
  if (socketAnswers(socket_path))
    return fail("another polarigd is running on " + socket_path + "; stop it or choose another --socket");

  drivers::BackendRegistry registry;
  Clock& clock = SteadyClock::instance();
  auto world = sim::registerBackends(registry, clock, cfg.leds, cfg.sim);
  daemon::registerHardwareBackends(registry);
  // Simulated protocol peers (a Modbus controller on the World) come up
  // before the devices that connect to them.
  auto peers = sim::Peers::start(world, cfg.sim, cfg.devices);
  if (!peers) return fail("bad config: " + peers.error().message, 2);
  auto rig = drivers::Rig::build(cfg.devices, cfg.leds, registry);
  if (!rig) return fail("bad config: " + rig.error().message, 2);

  // The rig is ready before the socket appears: a script that waits for the
  // socket never races a device that cannot start.
  if (auto st = rig.value()->openAll(); !st) {
    rig.value()->closeAll();
    return fail("device " + deviceWhere(cfg, st.error().device) + " cannot start: " + st.error().message, 2);
  }
  // A light controller that reports how many LEDs it drives must drive the
  // rig's: found here, not at the first shot after the re-shoots.
  {
    drivers::Light& light = rig.value()->light();
    const nlohmann::json info = light.describe().value("info", nlohmann::json::object());
    const auto count = info.value("led_count", 0);
    if (count > 0 && static_cast<std::size_t>(count) != cfg.leds.size()) {
      rig.value()->closeAll();
      return fail("device " + deviceWhere(cfg, light.id()) + " drives " + std::to_string(count) +
                      " LEDs, the rig config's \"leds\" has " + std::to_string(cfg.leds.size()) +
                      " (" + cfg.source + ": leds); make them agree",
                  2);
    }
  }
  sequencer::Sequencer seq(*rig.value(), clock, cfg.sequencer);
  if (auto st = seq.start(); !st) {
    rig.value()->closeAll();
    return fail("cannot start acquisition: " + st.error().message);
  }

  protocol::ServerOptions sopts;
  sopts.socket_path = socket_path;
  sopts.event_buffer = cfg.server.event_buffer;
  sopts.max_connections = cfg.server.max_connections;
  sopts.io_nice = cfg.server.io_nice;
  auto toListen = [](const config::ListenAddress& a) { return protocol::ListenAddress{a.host, a.port, a.field}; };
  if (cfg.server.tcp) sopts.tcp = toListen(*cfg.server.tcp);
  if (cfg.server.http) sopts.http = toListen(*cfg.server.http);
  sopts.tokens = tokens;
  sopts.tokens_file = cfg.auth.tokens_file;  // re-read when it changes (docs/protocol.md)
  sopts.console_dir = cfg.server.console_dir.empty() ? daemon::defaultConsoleDir() : cfg.server.console_dir;
  sopts.files_root = cfg.storage.root;
  sopts.login_timeout = std::chrono::milliseconds(static_cast<long>(cfg.server.login_timeout_s * 1000));
  protocol::Server server(sopts);
  if (auto st = server.listen(); !st) {
    seq.shutdown();
    rig.value()->closeAll();
    // A TCP/HTTP address that cannot be bound is the config's field: status 2, like any bad field.
    const bool listener = st.error().reason == "cannot_listen" || st.error().reason == "bad_address";
    return fail(st.error().message, listener ? 2 : 1);
  }
  if (sopts.http) spdlog::info("console: http://{}/ (files from {})", server.httpAddress(), sopts.console_dir.string());

  daemon::CaptureService service(cfg, *rig.value(), seq, store, writer,
                                 [&server](const std::string& type, nlohmann::json fields) {
                                   server.publish(type, std::move(fields));
                                 });
  service.setEventsDroppedSource([&server] { return server.eventsDropped(); });
  service.setAttachmentSource([&peers] { return peers.value()->takeAttachments(); });
  service.setProber([&cfg, &rig, &registry, &seq] {
    nlohmann::json probe = daemon::probeHardware(cfg.devices, *rig.value(), registry);
    probe["trigger_check"] = seq.checkTrigger().toJson();  // does each camera expose on the rig's trigger?
    return probe;
  });
  std::unique_ptr<daemon::ReconstructionRunner> recon;
  if (cfg.reconstruct_after_take) {
    auto publish = [&server](const std::string& type, nlohmann::json fields) {
      server.publish(type, std::move(fields));
    };
    auto record_qc = [&service](const std::string& take_id, const std::filesystem::path& dir,
                                const nlohmann::json& qc) { service.recordQc(take_id, dir, qc); };
    if (cfg.reconstruction_runner == "slurm") {
      auto slurm = std::make_unique<daemon::SlurmRunner>(cfg.slurm, cfg.storage.root, daemon::reconstructFlags(cfg),
                                                         cfg.reconstruction_queue, publish, record_qc);
      slurm->start();  // probes the shared storage, then finds the jobs a previous run left
      recon = std::move(slurm);
    } else {
      recon = std::make_unique<daemon::ReconstructionWorker>(cfg.reconstruction_queue, reconOptions(cfg), publish,
                                                             record_qc, cfg.geometry_pairs);
    }
    service.setReconstruction(recon.get());
  }
  // Complete takes of an earlier run whose reconstruction never ended
  // (killed meanwhile): reconstructed again, or their qc says why not.
  for (const auto& t : store.takesAwaitingQc()) {
    if (recon) {
      spdlog::info("[{}] reconstruction of an earlier run never ended; queued again", t.take_id);
      recon->submit(t.take_id, t.dir);
    } else if (auto st = store.setTakeQc(t.dir, {{"state", "skipped"}, {"reason", "reconstruction_off"}}); !st) {
      spdlog::error("[{}] qc not recorded: {}", t.take_id, st.error().message);
    }
  }
  for (drivers::Device* d : rig.value()->all())
    d->setStateListener([&service](const std::string& id, drivers::DeviceState s, const std::string& why) {
      service.onDeviceState(id, s, why);
    });
  // Lost devices are noticed and reconnected by themselves (not during a take).
  drivers::LinkSupervisor links(rig.value()->all(), cfg.links, [&seq] { return !seq.busy(); });
  links.start();
  daemon::registerMethods(server, service);
  daemon::registerReconstructionMethods(server, recon.get(), cfg.storage.root);
  server.start();
  // Under systemd (Type=notify): ready now that the devices are open and the
  // socket listens; the watchdog pings while the socket answers.
  daemon::ServiceNotifier notifier;
  notifier.ready("rig \"" + cfg.name + "\" ready, socket " + socket_path);
  notifier.startWatchdog([socket_path](std::chrono::milliseconds deadline) {
    return daemon::socketAnswersStatus(socket_path, deadline);
  });
  spdlog::info("polarigd {} ready: rig \"{}\" ({}), {} cameras, socket {}, storage {}", POLARIG_VERSION,
               cfg.name, rig.value()->allSimulated() ? "simulated" : "hardware",
               rig.value()->cameras().size(), socket_path, cfg.storage.root.string());

  const auto configured_level = spdlog::get_level();
  int sig = 0;
  for (;;) {
    if (sigwait(&handled_signals, &sig) != 0) continue;
    if (sig == SIGTERM || sig == SIGINT) break;
    switch (sig) {
      case SIGHUP:
        // A config re-read mid-run would change devices under a take; the
        // config is read once, at start.
        spdlog::warn("SIGHUP: polarigd does not reload its config while running (a take in progress goes on); "
                     "restart it to apply changes to {}", cfg.source);
        break;
      case SIGUSR1:
        if (auto st = service.rigStatus()) spdlog::info("SIGUSR1: {}", statusLine(st.value()));
        break;
      case SIGUSR2: {
        // Toggles between the --log-level and one step more detail (debug;
        // info when started at debug or trace).
        const auto detailed = configured_level >= spdlog::level::info ? spdlog::level::debug : spdlog::level::info;
        spdlog::set_level(spdlog::get_level() == configured_level ? detailed : configured_level);
        spdlog::warn("SIGUSR2: log level now {}", spdlog::level::to_string_view(spdlog::get_level()));
        break;
      }
      case SIGTSTP:
        spdlog::warn("SIGTSTP ignored: a suspended daemon would stall the take; stop polarigd with SIGTERM");
        break;
      default: break;
    }
  }
  spdlog::info("{}: stopping; the take in progress (if any) ends interrupted", signalName(sig));
  notifier.stopping("stopping: the take in progress (if any) ends interrupted");
  notifier.stopWatchdog();
  links.stop();
  service.shutdown(clock.now() + 10 * kSecond);
  if (recon) recon->stop();
  server.stop();
  seq.shutdown();
  rig.value()->closeAll();
  spdlog::info("polarigd stopped cleanly");
  return 0;
}
