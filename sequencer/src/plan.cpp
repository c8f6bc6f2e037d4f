#include "polarig/sequencer/plan.h"

#include <algorithm>

#include "polarig/drivers/registry.h"

namespace polarig::sequencer {

Latencies latenciesOf(const drivers::Rig& rig) {
  Latencies lat;
  lat.light_settle_ns = rig.light().timing().latency_ns;
  lat.polarizer_switch_ns = rig.polarizer().timing().latency_ns;
  lat.trigger_jitter_ns = rig.trigger().timing().latency_ns;
  TimeNs camera_jitter = 0;
  for (const drivers::Camera* camera : rig.cameras()) {
    const drivers::CameraModel model = camera->model();
    lat.trigger_to_exposure_ns = std::max(lat.trigger_to_exposure_ns, model.trigger_to_exposure_ns);
    lat.exposure_ns = std::max(lat.exposure_ns, model.exposure_ns);
    lat.readout_ns = std::max(lat.readout_ns, model.readout_ns);
    camera_jitter = std::max(camera_jitter, model.trigger_jitter_ns);
  }
  lat.trigger_jitter_ns += camera_jitter;  // a late pulse and a slow camera add up
  return lat;
}

StepTiming stepTiming(const Latencies& lat, const PlannedShot* previous, TimeNs previous_trigger_ns,
                      bool polarizer_moves, TimeNs take_start_ns) {
  StepTiming step{};
  // The next setup may start once the previous exposure is over: the light
  // and polarizer change during the cameras' readout.
  step.setup_ns = previous ? previous_trigger_ns + lat.trigger_jitter_ns + lat.trigger_to_exposure_ns +
                                 lat.exposure_ns
                           : take_start_ns;
  TimeNs ready = step.setup_ns + lat.light_settle_ns;
  if (polarizer_moves) ready = std::max(ready, step.setup_ns + lat.polarizer_switch_ns);
  // Exposure (not the pulse) must start after everything has settled.
  step.trigger_ns = std::max(step.setup_ns, ready - lat.trigger_to_exposure_ns);
  if (previous) {
    // A camera takes a pulse only once it has read out the previous frame:
    // that is trigger-to-exposure + exposure + readout after the last pulse.
    // A late pulse (up to the jitter) makes the camera busy that much longer.
    step.trigger_ns = std::max(step.trigger_ns, previous_trigger_ns + lat.trigger_jitter_ns +
                                                    lat.trigger_to_exposure_ns + lat.exposure_ns + lat.readout_ns);
  }
  return step;
}

Plan makePlan(const CaptureProtocol& protocol, const Latencies& lat, Polarization current,
              bool keep_order) {
  const int count = static_cast<int>(protocol.shots.size());
  std::vector<int> order;
  order.reserve(protocol.shots.size());
  if (keep_order) {
    for (int i = 0; i < count; ++i) order.push_back(i);
  } else {
    // Shots in the current state first, so the take needs no switch to start
    // and at most one per polarization change in the protocol's set.
    for (int i = 0; i < count; ++i) {
      if (protocol.shots[static_cast<std::size_t>(i)].polarization == current) order.push_back(i);
    }
    for (int i = 0; i < count; ++i) {
      if (protocol.shots[static_cast<std::size_t>(i)].polarization != current) order.push_back(i);
    }
  }

  Plan plan;
  plan.start_state = current;
  plan.shots.reserve(order.size());
  Polarization state = current;
  const PlannedShot* previous = nullptr;
  TimeNs previous_trigger = 0;
  for (int index : order) {
    PlannedShot shot;
    shot.index = index;
    shot.spec = protocol.shots[static_cast<std::size_t>(index)];
    shot.polarizer_moves = shot.spec.polarization != state;
    const StepTiming step = stepTiming(lat, previous, previous_trigger, shot.polarizer_moves, 0);
    shot.setup_offset_ns = step.setup_ns;
    shot.trigger_offset_ns = step.trigger_ns;
    state = shot.spec.polarization;
    previous_trigger = step.trigger_ns;
    plan.shots.push_back(shot);
    previous = &plan.shots.back();
  }
  plan.end_state = state;
  if (!plan.shots.empty()) {
    plan.duration_ns =
        previous_trigger + lat.trigger_to_exposure_ns + lat.exposure_ns + lat.readout_ns;
  }
  return plan;
}

nlohmann::json Plan::toJson() const {
  nlohmann::json order = nlohmann::json::array();
  nlohmann::json list = nlohmann::json::array();
  for (const PlannedShot& shot : shots) {
    order.push_back(shot.index);
    list.push_back({{"index", shot.index},
                    {"pattern", shot.spec.pattern.name()},
                    {"polarization", toString(shot.spec.polarization)},
                    {"polarizer_moves", shot.polarizer_moves},
                    {"setup_ms", nsToMs(shot.setup_offset_ns)},
                    {"trigger_ms", nsToMs(shot.trigger_offset_ns)}});
  }
  return {{"order", order},
          {"shots", list},
          {"duration_ms", nsToMs(duration_ns)},
          {"start_state", toString(start_state)},
          {"end_state", toString(end_state)}};
}

}  // namespace polarig::sequencer
