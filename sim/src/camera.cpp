// The sim camera: triggered acquisition on its own thread, rendering what the
// World says was physically true at each exposure start (see sim/README.md).
#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <thread>

#include <pthread.h>
#include <sched.h>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <spdlog/spdlog.h>

#include "faults.h"
#include "polarig/sim/board.h"
#include "polarig/sim/lens.h"
#include "polarig/sim/scene.h"
#include "random.h"
#include "polarig/sim/devices.h"

namespace polarig::sim {
namespace {

constexpr int kSlowFactor = 10;
constexpr TimeNs kLateExtra = 500 * kMillisecond;

enum class RenderMode { Physical, TestPattern };

// Reads an optional number from params; errors name the field.
Result<double> number(const drivers::DeviceConfig& c, const char* key, double fallback) {
  if (!c.params.is_object() || !c.params.contains(key)) return fallback;
  const auto& v = c.params.at(key);
  if (!v.is_number())
    return paramError(c.where + ".params." + key, "bad_type",
                      c.where + ": params." + key + " must be a number");
  return v.get<double>();
}

// OpenCV reads and writes EXR only when this is set (since 4.5.2); it is read
// once, on first use, so set it before any EXR call unless the user chose.
void enableOpenExr() {
  static const bool once = [] {
    setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0);
    return true;
  }();
  (void)once;
}

Result<std::string> encode(const std::string& ext, const cv::Mat& m, const std::vector<int>& flags) {
  std::vector<uchar> buf;
  try {
    if (!cv::imencode(ext, m, buf, flags))
      return makeError(ErrorCode::Internal, "encode_failed", "cannot encode " + ext);
  } catch (const cv::Exception& e) {
    return makeError(ErrorCode::Internal, "encode_failed", std::string("cannot encode ") + ext + ": " + e.what());
  }
  return std::string(buf.begin(), buf.end());
}

// Camera. Thread-safety: thread-safe; the wrapper serialises the control
// calls, triggers arrive on the firing thread, frames leave on the
// acquisition thread.
class SimCamera final : public drivers::CameraBackend {
 public:
  SimCamera(std::shared_ptr<World> world, const drivers::DeviceConfig& c)
      : world_(std::move(world)), id_(c.id),
        faults_(c.id, "camera", {"drop_frame", "corrupt_frame", "timeout", "slow"}, counters_) {}

  ~SimCamera() override { close(); }

  Status configure(const drivers::DeviceConfig& c) {
    const auto& cal = c.calibration;
    if (cal.width <= 0 || cal.height <= 0 || cal.fx <= 0 || cal.fy <= 0)
      return paramError(c.where + ".calibration", "bad_calibration",
                        c.where + ": a sim camera needs width, height, fx and fy");
    model_.calibration = cal;
    // The renderer inverts the lens model per pixel: it must not fold over
    // inside the frame (checked on the border, where distortion is largest).
    const LensModel lens{cal.distortion};
    for (int i = 0; i <= 32; ++i)
      for (const auto& [px, py] : {std::pair{i * (cal.width - 1) / 32.0, 0.0},
                                   std::pair{i * (cal.width - 1) / 32.0, cal.height - 1.0},
                                   std::pair{0.0, i * (cal.height - 1) / 32.0},
                                   std::pair{cal.width - 1.0, i * (cal.height - 1) / 32.0}}) {
        double x = 0, y = 0;
        if (!lens.undistort((px - cal.cx) / cal.fx, (py - cal.cy) / cal.fy, x, y))
          return paramError(c.where + ".calibration.distortion", "bad_calibration",
                            c.where + ": the lens distortion cannot be inverted at pixel (" +
                                std::to_string(static_cast<int>(px)) + ", " +
                                std::to_string(static_cast<int>(py)) + ") (the model folds over in the frame)");
      }
    model_.pixel_format = "Mono16";
    auto get = [&](const char* key, double fallback, double& out) -> Status {
      auto r = number(c, key, fallback);
      if (!r) return std::move(r).error();
      out = r.value();
      return {};
    };
    // A sensor preset (params.sensor) sets the defaults of the sensor's keys;
    // the camera's own keys still override them.
    SensorParams sensor;
    if (c.params.is_object() && c.params.contains("sensor")) {
      const auto& v = c.params.at("sensor");
      if (!v.is_string() || !sensorPreset(v.get<std::string>(), sensor))
        return paramError(c.where + ".params.sensor", "bad_value",
                          c.where + ": sensor must be \"machine-vision\" or \"stills-14bit\"");
      sensor_preset_ = v.get<std::string>();
    }
    double exposure_ms = 0, readout_ms = 0, t2e_ms = 0, bit_depth = 0, black = 0, gain = 0,
           seed = 0, render_priority = 0;
    const double t2e_default = c.timing.latency_ns > 0 ? nsToMs(c.timing.latency_ns) : 0.05;
    for (Status st : {get("exposure_ms", 5.0, exposure_ms), get("readout_ms", 10.0, readout_ms),
                      get("trigger_to_exposure_ms", t2e_default, t2e_ms),
                      get("bit_depth", sensor.bit_depth, bit_depth), get("black_level", sensor.black_level, black),
                      get("gain", 1.0, gain), get("ambient", 0.01, ambient_),
                      get("read_noise_dn", sensor.read_noise_dn, read_noise_dn_),
                      get("electrons_per_dn", sensor.electrons_per_dn, electrons_per_dn_), get("seed", 0, seed),
                      get("render_priority", 10, render_priority)})
      if (!st) return st;
    if (render_priority < 0 || render_priority > 98 || std::floor(render_priority) != render_priority)
      return paramError(c.where + ".params.render_priority", "bad_value",
                        c.where + ": render_priority must be 0 (normal scheduling) or 1..98");
    render_priority_ = static_cast<int>(render_priority);
    if (bit_depth < 8 || bit_depth > 16 || std::floor(bit_depth) != bit_depth)
      return paramError(c.where + ".params.bit_depth", "bad_value", c.where + ": bit_depth must be 8..16");
    model_.bit_depth = static_cast<int>(bit_depth);
    max_value_ = static_cast<float>((1 << model_.bit_depth) - 1);
    if (black < 0 || black >= max_value_)
      return paramError(c.where + ".params.black_level", "bad_value", c.where + ": black_level out of range");
    model_.black_level = static_cast<int>(black);
    if (exposure_ms <= 0 || readout_ms < 0 || t2e_ms < 0)
      return paramError(c.where + ".params", "bad_value", c.where + ": timings must be positive");
    model_.exposure_ns = msToNs(exposure_ms);
    model_.readout_ns = msToNs(readout_ms);
    model_.trigger_to_exposure_ns = msToNs(t2e_ms);
    double scale = 0;
    if (Status st = get("scale", 1.2 * (max_value_ - black), scale); !st) return st;
    dn_per_radiance_ = static_cast<float>(gain * scale);
    seed_ = seed != 0 ? static_cast<std::uint64_t>(seed)
                      : std::hash<std::string>{}(id_) ^ (world_->head().seed * 0x9E3779B97F4A7C15ull);
    std::string render = "physical";
    if (c.params.is_object() && c.params.contains("render")) {
      if (!c.params.at("render").is_string())
        return paramError(c.where + ".params.render", "bad_type", c.where + ": render must be a string");
      render = c.params.at("render").get<std::string>();
    }
    if (render == "physical") mode_ = RenderMode::Physical;
    else if (render == "test_pattern") mode_ = RenderMode::TestPattern;
    else
      return paramError(c.where + ".params.render", "bad_value",
                        c.where + ": render must be \"physical\" or \"test_pattern\"");
    rng_ = Xoshiro256(seed_);
    return faults_.armFromConfig(c.params, c.where);
  }

  // --- BackendBase ---------------------------------------------------------
  Status open() override {
    if (faults_.disconnected()) return faults_.disconnectedError("open");
    if (mode_ == RenderMode::Physical && !view_) {
      // The ray cast is static: once per camera, outside any timed burst.
      const TimeNs t0 = SteadyClock::instance().now();
      head_ = std::make_shared<const HeadModel>(world_->head());
      view_ = std::make_shared<const CameraView>(CameraView::build(*head_, model_.calibration));
      const TimeNs spent = SteadyClock::instance().now() - t0;
      counters_.add("raycast_us", static_cast<std::uint64_t>(spent / kMicrosecond));
      spdlog::debug("sim camera {}: ray cast {}x{} in {:.1f} ms, {} pixels on the head", id_,
                    model_.calibration.width, model_.calibration.height, nsToMs(spent), view_->size());
    }
    if (listener_ == 0)
      listener_ = world_->addTriggerListener([this](TimeNs t) { onTrigger(t); });
    return {};
  }

  void close() override {
    stop();
    if (listener_ != 0) {
      world_->removeTriggerListener(listener_);
      listener_ = 0;
    }
  }

  Status recover() override {
    if (faults_.disconnected()) return faults_.disconnectedError("recover");
    return {};
  }
  bool disconnected() const override { return faults_.disconnected(); }
  Status injectFault(const std::string& fault, int count) override {
    Status st = faults_.arm(fault, count);
    if (st && (fault == "disconnect" || fault == "outage")) cv_.notify_all();
    return st;
  }

  nlohmann::json info() const override {
    return {{"model", "polarig sim camera"},
            {"render", mode_ == RenderMode::Physical ? "physical" : "test_pattern"},
            {"width", model_.calibration.width}, {"height", model_.calibration.height},
            {"sensor", sensor_preset_},
            {"bit_depth", model_.bit_depth}, {"black_level", model_.black_level},
            {"exposure_ms", nsToMs(model_.exposure_ns)}, {"readout_ms", nsToMs(model_.readout_ns)},
            {"trigger_to_exposure_ms", nsToMs(model_.trigger_to_exposure_ns)},
            {"dn_per_radiance", dn_per_radiance_}, {"ambient", ambient_},
            {"read_noise_dn", read_noise_dn_}, {"electrons_per_dn", electrons_per_dn_},
            {"faults_armed", faults_.armedJson()}};
  }
  nlohmann::json counters() const override { return counters_.toJson(); }

  // --- CameraBackend -------------------------------------------------------
  drivers::CameraModel model() const override { return model_; }

  Status prepareTake(const drivers::TakeContext& ctx) override {
    if (faults_.disconnected()) return faults_.disconnectedError("prepare");
    if (mode_ != RenderMode::Physical || !view_) return {};
    if (ctx.board) return prepareBoardTake(*ctx.board, static_cast<int>(ctx.patterns.size()));
    {
      std::lock_guard<PiMutex> g(mutex_);
      board_.reset();  // the head is back on the stage
    }
    // Precompute every pattern of the take, so a shot costs a blend and noise.
    const TimeNs t0 = SteadyClock::instance().now();
    std::map<std::string, std::shared_ptr<const Shading>> fresh;
    for (const Pattern& p : ctx.patterns) {
      const std::string key = p.name();
      if (fresh.count(key)) continue;
      {
        std::lock_guard<std::mutex> g(cache_mutex_);
        if (auto it = cache_.find(key); it != cache_.end()) {
          fresh[key] = it->second;
          continue;
        }
      }
      fresh[key] = std::make_shared<const Shading>(shade(*view_, p, world_->leds(), *head_));
    }
    counters_.add("prepare_us_total",
                  static_cast<std::uint64_t>((SteadyClock::instance().now() - t0) / kMicrosecond));
    std::lock_guard<std::mutex> g(cache_mutex_);
    cache_ = std::move(fresh);  // bounded: only the current take's patterns
    return {};
  }

  Status start(drivers::FrameSink sink, std::shared_ptr<drivers::BufferPool> pool) override {
    if (faults_.disconnected()) return faults_.disconnectedError("start");
    if (!pool || pool->bufferBytes() < model_.frameBytes())
      return deviceError(id_, "bad_pool", id_ + ": frame buffers are smaller than a frame");
    std::lock_guard<PiMutex> g(mutex_);
    if (thread_.joinable())
      return makeError(ErrorCode::NotAllowed, "already_started", id_ + ": acquisition already running");
    sink_ = std::move(sink);
    pool_ = std::move(pool);
    stopping_ = false;
    running_ = true;
    thread_ = std::thread([this] { run(); });
    return {};
  }

  void stop() override {
    {
      std::lock_guard<PiMutex> g(mutex_);
      if (!thread_.joinable()) return;
      stopping_ = true;
      running_ = false;
    }
    cv_.notify_all();
    thread_.join();
    std::lock_guard<PiMutex> g(mutex_);
    if (!pending_.empty()) counters_.add("frames_cancelled", pending_.size());
    pending_.clear();
    sink_ = nullptr;
    pool_.reset();
  }

  std::vector<drivers::Attachment> takeAttachments() override {
    if (mode_ != RenderMode::Physical || !view_ || faults_.disconnected()) return {};
    if (auto board = currentBoard()) return boardTruth(*board);
    std::lock_guard<std::mutex> g(cache_mutex_);
    if (attachments_.empty()) {
      auto r = encodeTruth();
      if (!r) {
        spdlog::warn("sim camera {}: cannot encode ground truth: {}", id_, r.error().message);
        return {};
      }
      attachments_ = std::move(r.value());
    }
    return attachments_;
  }

 private:
  // A calibration take: the board replaces the head, one pose per pulse.
  struct BoardTake {
    std::shared_ptr<const BoardModel> model;
    std::vector<BoardPose> poses;
    std::vector<std::vector<float>> albedo;  // per pose, full frame (renderBoard)
    std::uint64_t first_pulse = 0;           // World::pulses() when prepared
  };
  struct Shot {
    std::uint64_t sequence = 0;
    TimeNs exposure_start = 0;
    bool corrupt = false;
    std::shared_ptr<const BoardTake> board;  // set in a calibration take
    int board_pose = -1;
  };
  static constexpr std::size_t kBoardRecord = 4096;  // pulses recorded per take, at most

  std::shared_ptr<const BoardTake> currentBoard() {
    std::lock_guard<PiMutex> g(mutex_);
    return board_;
  }

  // Renders every pose of the take's board once, before the timed burst.
  Status prepareBoardTake(const BoardSpec& spec, int shots) {
    const TimeNs t0 = SteadyClock::instance().now();
    std::shared_ptr<const BoardModel> model;
    {
      std::lock_guard<PiMutex> g(mutex_);
      if (board_model_ && board_model_->spec().squares_x == spec.squares_x &&
          board_model_->spec().squares_y == spec.squares_y && board_model_->spec().square_m == spec.square_m &&
          board_model_->spec().marker_m == spec.marker_m && board_model_->spec().dictionary == spec.dictionary)
        model = board_model_;
    }
    if (!model) {
      auto m = BoardModel::make(spec);
      if (!m) return deviceError(id_, "bad_board", id_ + ": " + m.error().message);
      model = std::make_shared<const BoardModel>(std::move(m).value());
    }
    auto take = std::make_shared<BoardTake>();
    take->model = model;
    take->poses = boardPoses(std::max(1, shots));
    std::shared_ptr<const PixelCorners> corners;
    {
      std::lock_guard<PiMutex> g(mutex_);
      corners = pixel_corners_;
    }
    if (!corners) corners = std::make_shared<const PixelCorners>(PixelCorners::build(model_.calibration));
    for (const BoardPose& pose : take->poses)
      take->albedo.push_back(renderBoard(*model, pose, model_.calibration, *corners, kBoardSupersample));
    take->first_pulse = world_->pulses();
    counters_.add("prepare_us_total",
                  static_cast<std::uint64_t>((SteadyClock::instance().now() - t0) / kMicrosecond));
    std::lock_guard<PiMutex> g(mutex_);
    board_model_ = model;
    pixel_corners_ = corners;
    board_ = std::move(take);
    board_pulses_.clear();
    return {};
  }

  // Calibration-take truth: the camera's calibration and, per pulse this
  // camera exposed, the board's pose (SESSION_FORMAT.md 1.1, sim/README.md).
  std::vector<drivers::Attachment> boardTruth(const BoardTake& board) {
    const BoardSpec& b = board.model->spec();
    nlohmann::json poses = nlohmann::json::array();
    for (std::size_t i = 0; i < board.poses.size(); ++i)
      poses.push_back({{"index", i}, {"rotation", board.poses[i].rotation},
                       {"translation", board.poses[i].translation}});
    nlohmann::json pulses = nlohmann::json::array();
    {
      std::lock_guard<PiMutex> g(mutex_);
      for (const auto& [t, pose] : board_pulses_) pulses.push_back({{"trigger_time_ns", t}, {"pose", pose}});
    }
    const nlohmann::json truth = {
        {"format", "polarig.sim-board/1"},
        {"board", {{"type", b.type}, {"squares_x", b.squares_x}, {"squares_y", b.squares_y},
                   {"square_m", b.square_m}, {"marker_m", b.marker_m}, {"dictionary", b.dictionary},
                   {"margin_m", 0.5 * b.square_m}, {"albedo_black", BoardModel::kBlack},
                   {"albedo_white", BoardModel::kWhite}}},
        {"frame", "X_rig = R X_board + t; board frame: origin at the board centre, +x along squares_x, "
                  "+y up the print, +z out of the print; from OpenCV 4.6's ChArUco object points "
                  "(origin top-left, y down, z into the print): X_board = diag(1, -1, -1) (X_opencv - "
                  "(squares_x, squares_y) * square_m / 2)"},
        {"poses", poses},
        {"pulses", pulses}};
    const std::string dir = "truth/" + id_ + "/";
    return {{dir + "camera.json", cameraTruth().dump(2) + "\n"}, {dir + "board.json", truth.dump(2) + "\n"}};
  }

  // On the firing thread: decide what becomes of this pulse.
  void onTrigger(TimeNs t) {
    std::lock_guard<PiMutex> g(mutex_);
    if (faults_.disconnected()) {
      counters_.add("triggers_while_disconnected");
      return;
    }
    if (!running_) {
      counters_.add("triggers_while_stopped");
      return;
    }
    if (t < busy_until_) {  // still exposing or reading out: a real sensor ignores it
      counters_.add("triggers_ignored");
      return;
    }
    counters_.add("triggers_accepted");
    Shot s;
    s.sequence = sequence_++;
    s.exposure_start = t + model_.trigger_to_exposure_ns;
    if (board_) {
      // The simulated operator moves the board once per pulse, in pose order.
      const std::uint64_t k = world_->pulses() - 1 - board_->first_pulse;
      s.board = board_;
      s.board_pose = static_cast<int>(k % board_->poses.size());
      if (board_pulses_.size() < kBoardRecord) board_pulses_.emplace_back(t, s.board_pose);
      else counters_.add("board_pulses_unrecorded");
    }
    const TimeNs readout = faults_.consume("slow") ? model_.readout_ns * kSlowFactor : model_.readout_ns;
    busy_until_ = s.exposure_start + model_.exposure_ns + readout;
    TimeNs due = busy_until_;
    if (faults_.consume("drop_frame")) {
      counters_.add("frames_dropped_fault");
      return;
    }
    s.corrupt = faults_.consume("corrupt_frame");
    if (faults_.consume("timeout"))
      due = s.exposure_start + kSlowFactor * (model_.exposure_ns + model_.readout_ns) + kLateExtra;
    pending_.emplace(due, s);
    ++generation_;
    cv_.notify_all();
  }

  // The acquisition thread: deliver each pending shot when it is due.
  void run() {
    raiseRenderPriority();
    std::unique_lock<PiMutex> lk(mutex_);
    Clock& clock = world_->clock();
    while (!stopping_) {
      if (pending_.empty()) {
        cv_.wait(lk, [&] { return stopping_ || !pending_.empty(); });
        continue;
      }
      const TimeNs due = pending_.begin()->first;
      if (clock.now() < due) {
        const std::uint64_t gen = generation_;
        clock.waitUntil(lk, cv_, due, [&] { return stopping_ || generation_ != gen; });
        continue;
      }
      Shot s = pending_.begin()->second;
      pending_.erase(pending_.begin());
      drivers::FrameSink sink = sink_;
      std::shared_ptr<drivers::BufferPool> pool = pool_;
      lk.unlock();
      deliver(s, sink, *pool);
      lk.lock();
    }
  }

  // A real camera's sensor and link do not share the host's cores; this
  // one renders on them. At SCHED_FIFO (below the sequencer's take thread)
  // its frames arrive when due however loaded the host is, so what the
  // sequencer's timing shows is the daemon's, not the simulator's. Best
  // effort: without the privilege it renders at normal priority.
  void raiseRenderPriority() {
    if (render_priority_ <= 0) return;
    sched_param param{};
    param.sched_priority = render_priority_;
    if (const int rc = pthread_setschedparam(pthread_self(), SCHED_FIFO, &param); rc != 0)
      spdlog::debug("sim camera {}: renders at normal priority ({})", id_, std::strerror(rc));
  }

  void deliver(const Shot& s, const drivers::FrameSink& sink, drivers::BufferPool& pool) {
    if (faults_.disconnected()) {
      counters_.add("frames_lost_disconnected");
      return;
    }
    drivers::PooledBuffer buf = pool.tryAcquire();
    if (!buf) {
      counters_.add("frames_dropped_no_buffer");
      return;
    }
    const TimeNs t0 = SteadyClock::instance().now();
    auto* px = reinterpret_cast<std::uint16_t*>(buf.data());
    if (s.corrupt) renderGarbage(px);
    else if (mode_ == RenderMode::TestPattern) renderTestPattern(s, px);
    else renderPhysical(s, px);
    const TimeNs spent = SteadyClock::instance().now() - t0;
    counters_.add("frames_rendered");
    counters_.add("render_us_total", static_cast<std::uint64_t>(spent / kMicrosecond));

    drivers::Frame f;
    f.camera = id_;
    f.sequence = s.sequence;
    f.timestamp_ns = s.exposure_start;
    f.width = model_.calibration.width;
    f.height = model_.calibration.height;
    f.bit_depth = model_.bit_depth;
    f.status = s.corrupt ? drivers::FrameStatus::Corrupt : drivers::FrameStatus::Ok;
    f.pixels = std::move(buf);
    f.delivered_ns = world_->clock().now();
    if (sink) sink(std::move(f));
  }

  std::shared_ptr<const Shading> shadingFor(const Pattern& p) {
    const std::string key = p.name();
    {
      std::lock_guard<std::mutex> g(cache_mutex_);
      if (auto it = cache_.find(key); it != cache_.end()) return it->second;
    }
    // Not prepared: shade now (costs time inside the burst, hence counted).
    counters_.add("shading_cache_misses");
    auto sh = std::make_shared<const Shading>(shade(*view_, p, world_->leds(), *head_));
    std::lock_guard<std::mutex> g(cache_mutex_);
    cache_[key] = sh;
    return sh;
  }

  // The matte board (no specular) under the light's blend of patterns:
  // diffuse albedo (a + 2/3 b.n) with n the board's normal (README.md).
  void renderBoardFrame(const Shot& s, const LightState& light, std::uint16_t* out) {
    const float g = dn_per_radiance_;
    const BoardPose& pose = s.board->poses[static_cast<std::size_t>(s.board_pose)];
    const Vec3 n{pose.rotation[2], pose.rotation[5], pose.rotation[8]};
    double k = 0;
    for (const LightComponent& c : light.components) {
      if (c.pattern.kind == Pattern::Kind::Dark || c.weight <= 0) continue;
      double a = 1.0, bn = 0.0;
      if (c.pattern.kind == Pattern::Kind::Gradient) {
        a = 0.5;
        bn = 0.5 * c.pattern.sign * n[static_cast<std::size_t>(c.pattern.axis)];
      } else if (c.pattern.kind == Pattern::Kind::Point) {
        const auto& leds = world_->leds();
        if (c.pattern.led < 0 || static_cast<std::size_t>(c.pattern.led) >= leds.size()) continue;
        const Vec3& w = leds[static_cast<std::size_t>(c.pattern.led)];
        a = std::max(0.0, w[0] * n[0] + w[1] * n[1] + w[2] * n[2]) * world_->head().point_scale;
      }
      k += c.weight * (a + (2.0 / 3.0) * bn);
    }
    const float wd = g * static_cast<float>(k) * 0.5f;  // cross passes half the diffuse
    const float base = g * static_cast<float>(ambient_);
    const std::vector<float>& albedo = s.board->albedo[static_cast<std::size_t>(s.board_pose)];
    const std::size_t n_px = albedo.size();
    signal_.resize(n_px);
    for (std::size_t i = 0; i < n_px; ++i) signal_[i] = base + wd * albedo[i];
    addNoiseAndQuantize(out, n_px);
  }

  void renderPhysical(const Shot& s, std::uint16_t* out) {
    const LightState light = world_->lightAt(s.exposure_start);
    const PolarizerState pol = world_->polarizerAt(s.exposure_start);
    if (!light.settled) counters_.add("frames_light_unsettled");
    if (!pol.in_position) counters_.add("frames_polarizer_moving");
    if (s.board) return renderBoardFrame(s, light, out);
    const float f = static_cast<float>(pol.specular_fraction);
    const float g = dn_per_radiance_;
    const std::size_t n = static_cast<std::size_t>(model_.calibration.width) * model_.calibration.height;
    signal_.assign(n, g * static_cast<float>(ambient_));
    const CameraView& view = *view_;
    const float base = g * static_cast<float>(ambient_);
    bool first = true;
    for (const LightComponent& c : light.components) {
      if (c.pattern.kind == Pattern::Kind::Dark || c.weight <= 0) continue;
      const auto sh = shadingFor(c.pattern);
      const float wd = g * static_cast<float>(c.weight) * 0.5f;  // cross passes half the diffuse
      const float ws = g * static_cast<float>(c.weight) * f;
      const float* d = sh->diffuse.data();
      const float* sp = sh->specular.data();
      const std::uint32_t* pix = view.pixel.data();
      const std::size_t m = view.size();
      if (first) {
        for (std::size_t i = 0; i < m; ++i) signal_[pix[i]] = base + wd * d[i] + ws * sp[i];
        first = false;
      } else {
        for (std::size_t i = 0; i < m; ++i) signal_[pix[i]] += wd * d[i] + ws * sp[i];
      }
    }
    addNoiseAndQuantize(out, n);
  }

  // Photon noise (Gaussian, variance signal / electrons_per_dn), read noise,
  // black level, rounding, clipping at 2^bit_depth - 1.
  void addNoiseAndQuantize(std::uint16_t* out, std::size_t n) {
    const float black = static_cast<float>(model_.black_level);
    const float maxv = max_value_;
    const bool noisy = electrons_per_dn_ > 0 || read_noise_dn_ > 0;
    if (!noisy) {
      for (std::size_t i = 0; i < n; ++i)
        out[i] = static_cast<std::uint16_t>(std::clamp(signal_[i] + black + 0.5f, 0.0f, maxv));
      return;
    }
    const float inv_epd = electrons_per_dn_ > 0 ? static_cast<float>(1.0 / electrons_per_dn_) : 0.0f;
    const float rn2 = static_cast<float>(read_noise_dn_ * read_noise_dn_);
    const float* table = normalTable().data();
    std::size_t i = 0;
    while (i < n) {
      std::uint64_t bits = rng_.next();
      for (int k = 0; k < 4 && i < n; ++k, ++i, bits >>= 16) {
        const float sig = signal_[i];
        const float sigma = std::sqrt(sig * inv_epd + rn2);
        const float v = sig + sigma * table[bits & 0xFFFF] + black + 0.5f;
        out[i] = static_cast<std::uint16_t>(std::clamp(v, 0.0f, maxv));
      }
    }
  }

  // A cheap moving ramp for throughput runs: no geometry, no physics.
  void renderTestPattern(const Shot& s, std::uint16_t* out) {
    const int w = model_.calibration.width, h = model_.calibration.height;
    const std::uint32_t mask = static_cast<std::uint32_t>(max_value_) >> 1;
    for (int y = 0; y < h; ++y) {
      const std::uint32_t base = static_cast<std::uint32_t>(y) + static_cast<std::uint32_t>(s.sequence) * 13u;
      std::uint16_t* row = out + static_cast<std::size_t>(y) * w;
      for (int x = 0; x < w; ++x)
        row[x] = static_cast<std::uint16_t>(((base + static_cast<std::uint32_t>(x)) & mask) +
                                            static_cast<std::uint32_t>(model_.black_level));
    }
  }

  void renderGarbage(std::uint16_t* out) {
    const std::size_t n = static_cast<std::size_t>(model_.calibration.width) * model_.calibration.height;
    std::size_t i = 0;
    while (i < n) {
      std::uint64_t bits = rng_.next();
      for (int k = 0; k < 4 && i < n; ++k, ++i, bits >>= 16) out[i] = static_cast<std::uint16_t>(bits);
    }
  }

  // The calibration this camera really renders with, in the calibration
  // file's camera form (SESSION_FORMAT.md 1.1), for scoring a calibration.
  nlohmann::json cameraTruth() const {
    const auto& k = model_.calibration;
    return {{"format", "polarig.sim-camera/1"}, {"id", id_}, {"width", k.width}, {"height", k.height},
            {"intrinsics", {{"fx", k.fx}, {"fy", k.fy}, {"cx", k.cx}, {"cy", k.cy}}},
            {"distortion", k.distortion}, {"rotation", k.rotation}, {"translation", k.translation}};
  }

  // The ground truth files of SESSION_FORMAT.md, full frame.
  Result<std::vector<drivers::Attachment>> encodeTruth() const {
    enableOpenExr();
    const CameraView& v = *view_;
    cv::Mat normal(v.height, v.width, CV_32FC3, cv::Scalar::all(0));
    cv::Mat albedo(v.height, v.width, CV_32FC1, cv::Scalar::all(0));
    cv::Mat specular(v.height, v.width, CV_32FC1, cv::Scalar::all(0));
    cv::Mat mask(v.height, v.width, CV_8UC1, cv::Scalar::all(0));
    cv::Mat position(v.height, v.width, CV_32FC3, cv::Scalar::all(0));
    cv::Mat depth(v.height, v.width, CV_32FC1, cv::Scalar::all(0));
    const auto& cal = model_.calibration;
    const auto& R = cal.rotation;
    for (std::size_t i = 0; i < v.size(); ++i) {
      const int y = static_cast<int>(v.pixel[i] / static_cast<std::uint32_t>(v.width));
      const int x = static_cast<int>(v.pixel[i] % static_cast<std::uint32_t>(v.width));
      // OpenCV stores channels as B, G, R: put z, y, x so the file's R = x.
      normal.at<cv::Vec3f>(y, x) = cv::Vec3f(v.nz[i], v.ny[i], v.nx[i]);
      position.at<cv::Vec3f>(y, x) = cv::Vec3f(v.pz[i], v.py[i], v.px[i]);
      // Depth: camera z of the point, X_cam = R X_rig + t.
      depth.at<float>(y, x) = static_cast<float>(R[6] * v.px[i] + R[7] * v.py[i] + R[8] * v.pz[i] +
                                                 cal.translation[2]);
      albedo.at<float>(y, x) = v.albedo[i];
      specular.at<float>(y, x) = v.specular[i];
      mask.at<std::uint8_t>(y, x) = 255;
    }
    const std::vector<int> exr{cv::IMWRITE_EXR_TYPE, cv::IMWRITE_EXR_TYPE_FLOAT};
    const std::string dir = "truth/" + id_ + "/";
    std::vector<drivers::Attachment> out;
    std::vector<std::pair<const char*, const cv::Mat*>> exrs = {
        {"normal.exr", &normal}, {"albedo_diffuse.exr", &albedo}, {"albedo_specular.exr", &specular},
        {"position.exr", &position}, {"depth.exr", &depth}};
    // With skin: the diffuse response's own normal (normal.exr stays the
    // surface's, which the specular sees) and the per-pixel Phong exponent.
    cv::Mat normal_diffuse, exponent;
    if (!v.dnx.empty()) {
      normal_diffuse = cv::Mat(v.height, v.width, CV_32FC3, cv::Scalar::all(0));
      exponent = cv::Mat(v.height, v.width, CV_32FC1, cv::Scalar::all(0));
      for (std::size_t i = 0; i < v.size(); ++i) {
        const int y = static_cast<int>(v.pixel[i] / static_cast<std::uint32_t>(v.width));
        const int x = static_cast<int>(v.pixel[i] % static_cast<std::uint32_t>(v.width));
        normal_diffuse.at<cv::Vec3f>(y, x) = cv::Vec3f(v.dnz[i], v.dny[i], v.dnx[i]);
        exponent.at<float>(y, x) = v.exponent[i];
      }
      exrs.emplace_back("normal_diffuse.exr", &normal_diffuse);
      exrs.emplace_back("specular_exponent.exr", &exponent);
    }
    for (const auto& [name, mat] : exrs) {
      auto bytes = encode(".exr", *mat, exr);
      if (!bytes) return std::move(bytes).error();
      out.push_back({dir + name, std::move(bytes.value())});
    }
    auto png = encode(".png", mask, {});
    if (!png) return std::move(png).error();
    out.push_back({dir + "mask.png", std::move(png.value())});
    out.push_back({dir + "camera.json", cameraTruth().dump(2) + "\n"});
    return out;
  }

  std::shared_ptr<World> world_;
  std::string id_;
  drivers::CameraModel model_;
  RenderMode mode_ = RenderMode::Physical;
  float dn_per_radiance_ = 1.0f;
  float max_value_ = 4095.0f;
  double ambient_ = 0.01;
  double read_noise_dn_ = 2.0;
  int render_priority_ = 10;  // SCHED_FIFO of the acquisition thread; 0: normal
  double electrons_per_dn_ = 4.0;
  std::string sensor_preset_ = "machine-vision";
  std::uint64_t seed_ = 0;
  drivers::Counters counters_;
  FaultSet faults_;

  static constexpr int kBoardSupersample = 4;  // rays per pixel side where the print changes
  std::shared_ptr<const HeadModel> head_;   // set in open() with view_, then immutable
  std::shared_ptr<const CameraView> view_;  // set in open(), then immutable
  int listener_ = 0;

  std::mutex cache_mutex_;
  std::map<std::string, std::shared_ptr<const Shading>> cache_;
  std::vector<drivers::Attachment> attachments_;

  PiMutex mutex_;  // onTrigger runs on the take thread (SCHED_FIFO): no inversion
  std::condition_variable_any cv_;
  bool running_ = false;
  bool stopping_ = false;
  TimeNs busy_until_ = std::numeric_limits<TimeNs>::min();
  std::uint64_t sequence_ = 0;
  std::uint64_t generation_ = 0;
  std::multimap<TimeNs, Shot> pending_;  // by delivery time
  std::shared_ptr<const BoardTake> board_;         // a calibration take is prepared
  std::shared_ptr<const BoardModel> board_model_;  // kept for the next calibration take
  std::shared_ptr<const PixelCorners> pixel_corners_;  // the lens inverted, kept likewise
  std::vector<std::pair<TimeNs, int>> board_pulses_;  // (trigger time, pose), this take
  drivers::FrameSink sink_;
  std::shared_ptr<drivers::BufferPool> pool_;
  std::thread thread_;

  // Acquisition-thread only.
  Xoshiro256 rng_{0};
  std::vector<float> signal_;
};

}  // namespace

Result<std::unique_ptr<drivers::CameraBackend>> makeSimCamera(std::shared_ptr<World> world,
                                                               const drivers::DeviceConfig& c) {
  auto cam = std::make_unique<SimCamera>(std::move(world), c);
  Status st = cam->configure(c);
  if (!st) return std::move(st).error();
  return std::unique_ptr<drivers::CameraBackend>(std::move(cam));
}

}  // namespace polarig::sim
