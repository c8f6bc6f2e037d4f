// The rig config (JSON): devices and back ends, calibration, LED directions,
// storage, server and sequencer options, and the capture protocols. Loading
// throws ConfigError naming the file and the field; main() reports it.
// Thread-safety: reentrant.
#pragma once

#include <sys/types.h>

#include <filesystem>
#include <map>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/common/pattern.h"
#include "polarig/drivers/link_supervisor.h"
#include "polarig/drivers/registry.h"
#include "polarig/sequencer/sequencer.h"

namespace polarig::config {

class ConfigError : public std::runtime_error {
 public:
  ConfigError(const std::string& file, const std::string& field, const std::string& what)
      : std::runtime_error(file + ": " + field + ": " + what), file_(file), field_(field) {}
  const std::string& file() const { return file_; }
  const std::string& field() const { return field_; }

 private:
  std::string file_, field_;
};

struct StorageConfig {
  std::filesystem::path root;
  std::string frame_format = "pgm";  // pgm | png | tiff
  int writer_threads = 2;
  bool sync = true;
  // Mode and group of every file and directory polarigd creates under root.
  mode_t file_mode = 0640;
  mode_t dir_mode = 0750;
  gid_t group = static_cast<gid_t>(-1);  // -1: the daemon's own group
  std::string group_name;                // as given in the config
};

// A TCP or HTTP listener's address ("127.0.0.1:7610", "[::1]:7611", "7611"
// for loopback, ":7611" for every interface).
struct ListenAddress {
  std::string host;   // an IP literal; "0.0.0.0" when the config gave no host
  int port = 0;       // 0: any free port (tests)
  std::string field;  // "server.tcp", for errors
};
// "HOST:PORT", "[V6]:PORT", "PORT" (loopback) or ":PORT" (every interface);
// host an IP literal or "localhost". ConfigError naming `field` otherwise.
ListenAddress parseListenAddress(const std::string& text, const std::string& source, const std::string& field);

struct ServerConfig {
  std::string socket;               // empty: resolve by PROTOCOL.md's order
  std::optional<ListenAddress> tcp;   // off unless set
  std::optional<ListenAddress> http;  // off unless set
  std::filesystem::path console_dir;  // empty: the built-in default (docs/config.md)
  double login_timeout_s = 10;
  std::size_t max_connections = 128;  // per listener
  std::size_t event_buffer = 1024;
  int io_nice = 0;  // the server I/O thread's nice value, best effort (docs/config.md)
};

struct AuthConfig {
  std::filesystem::path tokens_file;  // empty: none (TCP and HTTP then refused at start)
};

// reconstruction.slurm: how the slurm runner submits (docs/config.md).
struct SlurmOptions {
  std::string partition, account, time_limit = "01:00:00", mem;  // sbatch --partition ...; empty: not passed
  int cpus_per_task = 2;                 // also the reconstruction's --threads
  std::vector<std::string> extra_args;   // more sbatch arguments, as given
  int max_retries = 2;                   // a failed camera task is resubmitted this often
  double poll_interval_s = 2.0;          // squeue/scontrol polling
  std::string polarig_command = "polarig";  // the command on the nodes
  std::string bin_dir;                   // where sbatch, scontrol, scancel are; empty: PATH
  double probe_timeout_s = 300;          // the start-up probe job (the shared storage check)
};

struct RigConfig {
  std::string source;  // file path, or "<embedded sim rig>"
  std::string name;
  std::vector<Vec3> leds;
  std::vector<drivers::DeviceConfig> devices;
  StorageConfig storage;
  ServerConfig server;
  AuthConfig auth;
  sequencer::SequencerOptions sequencer;
  drivers::LinkSupervisorOptions links;  // lost devices: how often checked, how soon reconnected
  std::map<std::string, CaptureProtocol> protocols;
  std::string default_protocol = "polarized-gradient-15";
  nlohmann::json sim = nlohmann::json::object();  // shared sim-world options
  double motion_retake_threshold = 0.02;          // used by reconstruction QC
  bool reconstruct_after_take = true;             // the daemon reconstructs each complete take
  std::size_t reconstruction_queue = 4;           // takes waiting for reconstruction, at most
  // Normal filters (pixels); unset: the reconstruction library's defaults.
  std::optional<double> diffuse_normal_sigma_px, specular_normal_sigma_px;
  std::string reconstruction_runner = "local";    // "local" (in polarigd) or "slurm"
  SlurmOptions slurm;
  // reconstruction.geometry.pairs: stereo pairs (reference, other camera id);
  // empty: each camera with its nearest by baseline (docs/config.md).
  std::vector<std::pair<std::string, std::string>> geometry_pairs;
  // A calibration file (`polarig calibrate`, SESSION_FORMAT.md "Calibration");
  // empty: none. Every take copies its cameras' calibration into take.json.
  std::filesystem::path calibration_file;
};

// The embedded simulated rig (config/rig.sim.json, compiled in).
RigConfig loadEmbeddedRig();
// A rig config file; protocols from its "protocols" entries (files relative to
// it) plus the shipped ones.
RigConfig loadRigFile(const std::filesystem::path& file);
// Parses rig JSON text; `source` names it in errors; `base_dir` resolves paths.
RigConfig parseRig(const std::string& text, const std::string& source,
                   const std::filesystem::path& base_dir);
// One protocol JSON document for a rig with these LED directions: point:N
// names LED N of the rig, or, when the protocol has "led_layout", LED N of
// that reference layout, lit as the rig LED nearest to it in direction (two
// points on one rig LED are an error naming both).
CaptureProtocol parseProtocol(const nlohmann::json& j, const std::string& source, const std::vector<Vec3>& leds);
// The same for a rig whose LEDs are the Fibonacci sphere of `led_count`.
CaptureProtocol parseProtocol(const nlohmann::json& j, const std::string& source, int led_count);
// The shipped protocols (config/protocols/*.json, compiled in) that this rig
// can light; one it cannot (e.g. lambertian-3 on a rig of two LEDs) is left out.
std::map<std::string, CaptureProtocol> shippedProtocols(const std::vector<Vec3>& leds);
// The same for a rig whose LEDs are the Fibonacci sphere of `led_count`.
std::map<std::string, CaptureProtocol> shippedProtocols(int led_count);

// Deterministic, near-uniform LED directions on the sphere (Fibonacci lattice).
std::vector<Vec3> fibonacciSphere(int count);

}  // namespace polarig::config
