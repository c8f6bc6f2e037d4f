// Deterministic stub back ends for the sequencer's unit tests: a trigger that
// makes every stub camera deliver its frame at once (timestamp = trigger +
// trigger_to_exposure), a light and a polarizer with configurable latencies,
// and failures scripted by the test. Thread-safety: thread-safe.
#pragma once

#include <condition_variable>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "polarig/common/clock.h"
#include "polarig/common/pattern.h"
#include "polarig/drivers/registry.h"
#include "polarig/sequencer/sequencer.h"

namespace polarig::test {

// What the test scripts for one camera. Counts are "next N triggers".
struct CameraScript {
  int drop = 0;        // deliver nothing
  int drop_after = -1; // start dropping on this trigger number (0-based), for `drop` triggers
  int corrupt = 0;     // deliver a Corrupt frame
  int late = 0;        // timestamp shifted by late_ns
  TimeNs late_ns = 0;
  int extra = 0;       // also deliver a frame stamped long before the trigger
  // Not a count: from now on every frame reaches the sequencer this long after
  // its trigger (a busy host, a slow link), from the camera's own thread.
  TimeNs delivery_delay_ns = 0;
};

struct StubTimings {
  int cameras = 2;
  TimeNs trigger_to_exposure_ns = 0;
  TimeNs exposure_ns = 1 * kMillisecond;
  TimeNs readout_ns = 2 * kMillisecond;
  TimeNs settle_ns = 200 * kMicrosecond;
  TimeNs switch_ns = 1 * kMillisecond;
  TimeNs camera_timeout_ns = 20 * kMillisecond;
  TimeNs polarizer_timeout_ns = 10 * kMillisecond;
};

class StubCamera;

// Shared state of the stub devices, read and scripted by the test.
class StubWorld {
 public:
  explicit StubWorld(Clock& clock) : clock_(clock) {}
  Clock& clock() { return clock_; }

  // Scripts (take effect on the next trigger / command).
  void scriptCamera(const std::string& id, CameraScript s);
  void failLight(int count);            // next `count` setPattern calls fail (timeout)
  void disconnectLightAt(int call);     // setPattern call number `call` (0-based) loses the link
  void setPolarizerStuck(bool stuck);   // a move never reports in position
  void failTrigger(int count);
  // The stub light as a hardware-sequenced controller: it holds a table and
  // each pulse shows the armed entry, then arms the next (wrapping).
  void makeLightSequencing();
  void skipLightAdvances(int count);  // the next `count` pulses do not advance

  // What happened.
  std::vector<Pattern> lightHistory() const;
  std::optional<Pattern> lightNow() const;
  std::vector<TimeNs> triggers() const;
  std::vector<Polarization> moves() const;
  int prepared() const;
  std::vector<std::size_t> liveEntries() const;  // per pulse, while a table is loaded
  int tableSelects() const;

  // Called by the stub back ends.
  bool lightSequencing() const;
  Status uploadTable(std::size_t entries);
  Status selectEntry(std::size_t entry);
  Result<std::size_t> liveEntry() const;
  void registerCamera(StubCamera* c);
  TimeNs fire();
  Status setPattern(const std::string& id, const Pattern& p);
  bool lightDisconnected() const;
  Status moveTo(Polarization target);
  drivers::PolarizerReading readPolarizer(TimeNs switch_ns) const;
  CameraScript takeScript(const std::string& id, int trigger_number);
  void notePrepared();

 private:
  Clock& clock_;
  mutable std::mutex mutex_;
  std::vector<StubCamera*> cameras_;
  std::map<std::string, CameraScript> scripts_;
  std::vector<Pattern> light_history_;
  int light_fail_ = 0;
  int light_calls_ = 0;
  int light_disconnect_at_ = -1;
  bool light_disconnected_ = false;
  Polarization target_ = Polarization::Cross;
  TimeNs moved_at_ = -1;  // before any move: in position
  bool stuck_ = false;
  std::vector<Polarization> moves_;
  std::vector<TimeNs> triggers_;
  int trigger_fail_ = 0;
  int prepared_ = 0;
  bool sequencing_ = false;
  std::size_t table_size_ = 0, armed_ = 0;
  std::optional<std::size_t> live_;
  std::vector<std::size_t> live_log_;
  int skip_advances_ = 0, selects_ = 0;
};

// The rig of stub devices: cam0..camN-1, light0, pol0, trig0, all opened.
std::unique_ptr<drivers::Rig> buildStubRig(StubWorld& world, const StubTimings& t);

// The shipped protocols, built in code.
CaptureProtocol polarizedGradient15();

// Records every callback; waitEnded() blocks (real time) for onTakeEnded.
class RecordingObserver : public sequencer::TakeObserver {
 public:
  struct Captured {
    int index = 0;
    int attempt = 0;
    std::vector<std::string> cameras;
    std::vector<TimeNs> timestamps;
    TimeNs trigger_ns = 0;
    TimeNs deadline_ns = 0;
    TimeNs planned_offset_ns = 0;
    TimeNs planned_trigger_ns = 0;
    TimeNs take_start_ns = 0;
    TimeNs skew_ns = 0;
    nlohmann::json readback;
  };
  struct Failed {
    int index = 0;
    int attempt = 0;
    Error error;
  };

  void onTakeStarted(const sequencer::Plan& plan, TimeNs started_ns) override;
  void onShotCaptured(sequencer::ShotCapture&& shot) override;
  void onShotFailed(int index, int attempt, const Error& why) override;
  void onTakeEnded(const sequencer::TakeOutcome& outcome) override;

  bool waitEnded(int timeout_ms = 5000);
  std::vector<Captured> captured() const;
  std::vector<Failed> failed() const;
  std::optional<sequencer::TakeOutcome> outcome() const;
  std::optional<sequencer::Plan> plan() const;
  bool busyAtEnd() const { return busy_at_end_; }

  // Optional hooks run inside the callbacks, on the sequencer thread.
  std::function<void(const Captured&, std::size_t count)> on_captured;
  sequencer::Sequencer* sequencer = nullptr;

 private:
  mutable std::mutex mutex_;
  std::condition_variable cv_;
  std::optional<sequencer::Plan> plan_;
  std::vector<Captured> captured_;
  std::vector<Failed> failed_;
  std::optional<sequencer::TakeOutcome> outcome_;
  bool busy_at_end_ = false;
};

}  // namespace polarig::test
