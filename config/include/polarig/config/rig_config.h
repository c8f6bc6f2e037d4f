// The rig config (JSON): devices and back ends, calibration, LED directions,
// storage, server and sequencer options, and the capture protocols. Loading
// throws ConfigError naming the file and the field; main() reports it.
// Thread-safety: reentrant.
#pragma once

#include <filesystem>
#include <map>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/common/pattern.h"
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
};

struct ServerConfig {
  std::string socket;               // empty: resolve by PROTOCOL.md's order
  std::string tcp;                  // empty: off
  std::size_t event_buffer = 1024;
};

struct RigConfig {
  std::string source;  // file path, or "<embedded sim rig>"
  std::string name;
  std::vector<Vec3> leds;
  std::vector<drivers::DeviceConfig> devices;
  StorageConfig storage;
  ServerConfig server;
  sequencer::SequencerOptions sequencer;
  std::map<std::string, CaptureProtocol> protocols;
  std::string default_protocol = "polarized-gradient-15";
  nlohmann::json sim = nlohmann::json::object();  // shared sim-world options
  double motion_retake_threshold = 0.02;          // used by reconstruction QC
  bool reconstruct_after_take = true;             // the daemon reconstructs each complete take
  std::size_t reconstruction_queue = 4;           // takes waiting for reconstruction, at most
  // Normal filters (pixels); unset: the reconstruction library's defaults.
  std::optional<double> diffuse_normal_sigma_px, specular_normal_sigma_px;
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
// One protocol JSON document. `led_count` bounds point:N.
CaptureProtocol parseProtocol(const nlohmann::json& j, const std::string& source, int led_count);
// The three shipped protocols (config/protocols/*.json, compiled in).
std::map<std::string, CaptureProtocol> shippedProtocols(int led_count);

// Deterministic, near-uniform LED directions on the sphere (Fibonacci lattice).
std::vector<Vec3> fibonacciSphere(int count);

}  // namespace polarig::config
