// polarigd: the capture daemon. Loads the rig (the embedded simulated rig by
// default), opens its devices, and serves PROTOCOL.md on a Unix socket until
// SIGTERM or SIGINT, when the take in progress ends "interrupted" and
// everything written stays.
#include <csignal>
#include <cstdio>
#include <iostream>
#include <memory>

#include <CLI/CLI.hpp>
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>

#include "capture_service.h"
#include "config_check.h"
#include "hardware.h"
#include "methods.h"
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

}  // namespace

int main(int argc, char** argv) {
  using namespace polarig;
  CLI::App app{"polarigd: light-stage capture daemon"};
  std::string config_file, socket_flag, storage_flag, log_level = "info", check_config_file;
  app.add_option("--config", config_file, "rig config (JSON); default: the embedded simulated rig");
  app.add_option("--socket", socket_flag, "Unix socket path");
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

  // Block the stop signals before any thread starts, so only sigwait sees them.
  sigset_t stop_signals;
  sigemptyset(&stop_signals);
  sigaddset(&stop_signals, SIGTERM);
  sigaddset(&stop_signals, SIGINT);
  pthread_sigmask(SIG_BLOCK, &stop_signals, nullptr);
  std::signal(SIGPIPE, SIG_IGN);

  config::RigConfig cfg;
  try {
    cfg = config_file.empty() ? config::loadEmbeddedRig() : config::loadRigFile(config_file);
  } catch (const config::ConfigError& e) {
    return fail(std::string("bad config: ") + e.what(), 2);
  } catch (const std::exception& e) {
    return fail(std::string("bad config: ") + e.what(), 2);
  }
  if (!storage_flag.empty()) cfg.storage.root = std::filesystem::absolute(storage_flag).lexically_normal();
  const std::string socket_path = resolveSocketPath(socket_flag, cfg.server.socket);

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

  auto format = storage::parseFrameFormat(cfg.storage.frame_format);
  if (!format) return fail("bad config: " + format.error().message, 2);
  storage::FrameWriter writer({format.value(), cfg.storage.writer_threads, cfg.storage.sync});
  storage::SessionStore store(cfg.storage.root, writer);
  if (auto st = store.init(); !st) return fail("storage not writable: " + st.error().message);

  protocol::ServerOptions sopts;
  sopts.socket_path = socket_path;
  sopts.event_buffer = cfg.server.event_buffer;
  protocol::Server server(sopts);
  if (auto st = server.listen(); !st) return fail(st.error().message);

  if (auto st = rig.value()->openAll(); !st) {
    server.stop();
    return fail("device " + st.error().device + " cannot start: " + st.error().message);
  }
  sequencer::Sequencer seq(*rig.value(), clock, cfg.sequencer);
  if (auto st = seq.start(); !st) {
    server.stop();
    return fail("cannot start acquisition: " + st.error().message);
  }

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
                                                             record_qc);
    }
    service.setReconstruction(recon.get());
  }
  for (drivers::Device* d : rig.value()->all())
    d->setStateListener([&service](const std::string& id, drivers::DeviceState s, const std::string& why) {
      service.onDeviceState(id, s, why);
    });
  // Lost devices are noticed and reconnected by themselves (not during a take).
  drivers::LinkSupervisor links(rig.value()->all(), drivers::LinkSupervisorOptions{}, [&seq] { return !seq.busy(); });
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

  int sig = 0;
  sigwait(&stop_signals, &sig);
  spdlog::info("{}: stopping; the take in progress (if any) ends interrupted", sig == SIGTERM ? "SIGTERM" : "SIGINT");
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
