// The plan of a take, made before it runs: the order of shots and, from the
// device latencies, when each trigger fires and how long the take lasts (its
// critical path). Thread-safety: reentrant.
#pragma once

#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/common/clock.h"
#include "polarig/common/pattern.h"

namespace polarig::drivers {
class Rig;
}

namespace polarig::sequencer {

// Worst case over the rig's devices (slowest camera, etc.).
struct Latencies {
  TimeNs light_settle_ns = 0;
  TimeNs polarizer_switch_ns = 0;
  TimeNs trigger_to_exposure_ns = 0;
  TimeNs exposure_ns = 0;
  TimeNs readout_ns = 0;
  // How late a pulse may reach the cameras after fire() returns (the
  // trigger's latency_ms: 0 for GPIO-class lines, a few ms for a pulse sent
  // as a Modbus write), plus the largest camera trigger_jitter_ns. Added to
  // the shot spacing and the frame window.
  TimeNs trigger_jitter_ns = 0;
};

Latencies latenciesOf(const drivers::Rig& rig);

struct PlannedShot {
  int index = 0;                 // protocol index
  ShotSpec spec;
  bool polarizer_moves = false;  // a switch precedes this shot
  TimeNs setup_offset_ns = 0;    // light/polarizer commands go out (from take start)
  TimeNs trigger_offset_ns = 0;  // trigger fires (from take start)
};

struct Plan {
  std::vector<PlannedShot> shots;  // in the order they will be taken
  TimeNs duration_ns = 0;          // take start to the last frame read out
  Polarization start_state = Polarization::Cross;
  Polarization end_state = Polarization::Cross;
  nlohmann::json toJson() const;
};

// Orders shots so the take starts in `current` (shots grouped by polarization,
// protocol order kept within a group, unless `keep_order`), then times them:
// a shot's setup starts when the previous exposure ends, overlapping the
// cameras' readout; its trigger waits for the light to settle, the polarizer
// to arrive and the cameras to be ready again.
Plan makePlan(const CaptureProtocol& protocol, const Latencies& lat, Polarization current,
              bool keep_order = false);

// Earliest trigger time of `next`, given when the previous trigger fired (or
// nullopt for the first shot, set up at `setup_start`). Shared by the planner
// and the executor so actual timing follows the plan's rules exactly.
struct StepTiming {
  TimeNs setup_ns;    // when to issue light / polarizer commands
  TimeNs trigger_ns;  // when to fire
};
StepTiming stepTiming(const Latencies& lat, const PlannedShot* previous, TimeNs previous_trigger_ns,
                      bool polarizer_moves, TimeNs take_start_ns);

}  // namespace polarig::sequencer
