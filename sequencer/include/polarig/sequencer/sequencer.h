// Runs takes on its own thread, on absolute deadlines of an injected Clock.
// All waiting on devices happens in one place (a private waitFor in
// sequencer.cpp), each wait bounded by the device's timeout from config and
// woken by stop requests.
// Thread-safety: thread-safe (public methods may be called from any thread;
// observer callbacks arrive on the sequencer thread).
#pragma once

#include <atomic>
#include <condition_variable>
#include <deque>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "polarig/common/clock.h"
#include "polarig/common/result.h"
#include "polarig/drivers/registry.h"
#include "polarig/sequencer/plan.h"

namespace polarig::sequencer {

enum class RetryScope { Shot, Take };

struct SequencerOptions {
  RetryScope retry_scope = RetryScope::Shot;
  int max_retries = 3;                          // re-shoots per take before it fails
  // How long a frame may be late beyond its expected read-out end, for a
  // camera whose DeviceTiming.timeout_ns is 0 (otherwise that timeout rules).
  TimeNs frame_timeout_ns = 200 * kMillisecond;
  TimeNs poll_interval_ns = 200 * kMicrosecond; // polarizer in-position polling
  std::size_t frame_inbox = 64;                 // bounded; overflow drops, counted
  // Shots whose frames may still be on their way while the next shot is set
  // up and fired. A frame that reaches the host late (a busy host, a GigE
  // resend, a sim camera rendering on loaded cores) then holds back no
  // trigger: only the sensor's own read-out, which the plan allows for, does.
  // 1 collects every shot before the next one's setup. Bounds the frames
  // held per camera by the take thread.
  std::size_t shots_in_flight = 2;
  // A frame belongs to a shot when its timestamp (start of exposure) lies in
  // [trigger, trigger + trigger_to_exposure + exposure + this].
  TimeNs timestamp_tolerance_ns = 1 * kMillisecond;
  // Setup and trigger waits sleep until this long before their deadline and
  // spin the rest: a loaded 2-core VM wakes sleepers up to milliseconds late.
  TimeNs spin_lead_ns = 1 * kMillisecond;
  // SCHED_FIFO priority of the take thread, best effort (0: normal
  // scheduling). Without the privilege it runs normally and says so once.
  int realtime_priority = 20;
  // Hardware-sequenced lights: the take's patterns are uploaded once as a
  // table and the controller advances one entry per trigger pulse; after
  // each pulse the live entry is read back and a mismatch fails the shot.
  // Needs a light whose back end can sequence (Modbus with table registers).
  bool light_table = false;
  // Schedule bounds (0: off), checked as each trigger fires; beyond either
  // the take fails at once (reason schedule_slip): a face does not hold one
  // expression much longer than planned, and re-shooting cannot bring the
  // schedule back. Re-shoots count too (they take time), so these must leave
  // room for max_retries of them.
  // A shot's slip: its trigger time minus where the plan put it.
  TimeNs max_shot_slip_ns = 2000 * kMillisecond;
  // The take's triggers may span at most this times the plan's span (its
  // first to last trigger).
  double max_take_spread_factor = 8.0;
};

enum class TakeStatus { Complete, Failed, Aborted, Interrupted };
std::string toString(TakeStatus s);

// One shot as it was taken: timing and the frames (which own pool buffers).
struct ShotCapture {
  int index = 0;             // protocol index
  ShotSpec spec;
  int attempt = 0;           // 0 first time, 1.. for re-shoots
  TimeNs planned_offset_ns = 0;   // plan's trigger offset from take start
  // Absolute: where the take's plan put this shot's trigger (re-shoots too:
  // the original plan, not a re-timed deadline). slip = trigger_ns - this.
  TimeNs planned_trigger_ns = 0;
  TimeNs trigger_deadline_ns = 0; // absolute, when it should have fired (re-timed from the last trigger)
  TimeNs trigger_ns = 0;          // absolute, when it fired
  TimeNs take_start_ns = 0;
  TimeNs skew_ns = 0;             // max - min frame timestamp across cameras
  // What the devices reported for this shot, for take.json: "light_entry"
  // (hardware-sequenced lights), "exposure_edges" [{line, offset_us}] (a
  // trigger that reads the cameras' exposure-active lines). Empty otherwise.
  nlohmann::json readback = nlohmann::json::object();
  std::vector<drivers::Frame> frames;  // one per camera, in rig camera order
};

struct TakeOutcome {
  TakeStatus status = TakeStatus::Complete;
  std::optional<Error> error;  // why it failed (names the device)
  Plan plan;
  TimeNs started_ns = 0;
  TimeNs ended_ns = 0;         // last frame in hand (or stop)
  int shots_retaken = 0;
};

// Receives what happens during a take, on the sequencer thread. Must not block
// for long: frames go to the storage queue, not to disk here.
class TakeObserver {
 public:
  virtual ~TakeObserver() = default;
  virtual void onTakeStarted(const Plan& plan, TimeNs started_ns) = 0;
  virtual void onShotCaptured(ShotCapture&& shot) = 0;
  virtual void onShotFailed(int index, int attempt, const Error& why) = 0;
  virtual void onTakeEnded(const TakeOutcome& outcome) = 0;
};

struct TakeRequest {
  std::string take_id;
  CaptureProtocol protocol;
  bool keep_order = false;
};

enum class StopRequest { None, AfterShot, Abort, Interrupt };

struct SequencerCounters {
  std::uint64_t frames_dropped = 0;     // late, corrupt, no buffer, inbox full
  std::uint64_t frames_unexpected = 0;  // arrived outside any shot
  std::uint64_t inbox_overflow = 0;     // frames the full inbox refused
  std::uint64_t shots_retaken = 0;
  std::uint64_t probe_frames = 0;       // frames of checkTrigger() pulses
  std::vector<double> trigger_error_us; // last take: actual - deadline per shot
};

// What one trigger pulse fired while idle reached: a camera that does not
// expose on the rig's trigger (a line not wired, the wrong trigger_line, a
// trigger mode the camera ignores) shows here before a take.
struct TriggerCheck {
  std::optional<Error> error;  // the check could not run (busy) or fire() failed
  struct CameraResult {
    std::string id;
    bool exposed = false;
    double latency_ms = 0;     // exposure start - pulse (frame timestamp)
  };
  std::vector<CameraResult> cameras;  // rig camera order
  bool allExposed() const;
  nlohmann::json toJson() const;  // {ok, error?, cameras: [{id, exposed, latency_ms?}]}
};

class Sequencer {
 public:
  Sequencer(drivers::Rig& rig, Clock& clock, SequencerOptions options);
  ~Sequencer();

  // Starts the cameras' acquisition into the sequencer's frame inbox.
  Status start();
  // Stops any take (as Interrupted) and joins the thread.
  void shutdown();

  // Accepts a take and returns at once; the take runs on the sequencer thread.
  // NotAllowed/busy while a take runs.
  Status startTake(TakeRequest request, TakeObserver* observer);
  // AfterShot: finish the shot in progress, then end the take Interrupted.
  // Abort: stop now, end Aborted. Interrupt: stop now, end Interrupted.
  void requestStop(StopRequest kind);
  bool busy() const;
  // Blocks until no take runs, or the deadline (clock time) passes.
  bool waitIdle(TimeNs deadline);

  // Fires the trigger once, while no take runs (a take cannot start
  // meanwhile), and waits for each camera's frame up to its frame deadline.
  // Its frames are counted in probe_frames, not as unexpected.
  TriggerCheck checkTrigger();

  Plan preview(const CaptureProtocol& protocol, bool keep_order = false) const;
  SequencerCounters counters() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace polarig::sequencer
