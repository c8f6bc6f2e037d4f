// Software-capture pulse bus. A UVC camera has no trigger input, so the rig's
// trigger pulse reaches a "v4l2" camera as a host monotonic time published
// here; the camera then picks the free-running frame that belongs to that
// pulse (docs/backends/v4l2.md, "Software capture"). The "v4l2_software"
// trigger back end publishes on fire(); another trigger back end (or the
// sequencer) can publish its own fire() time the same way.
// Thread-safety: thread-safe. Listeners run on the publishing thread, under
// the bus lock, so unsubscribe() returning means no call is running.
#pragma once

#include <functional>
#include <map>
#include <mutex>

#include "polarig/common/clock.h"

namespace polarig::drivers::v4l2 {

class PulseBus {
 public:
  using Listener = std::function<void(TimeNs)>;
  int subscribe(Listener l);
  void unsubscribe(int token);
  void publish(TimeNs pulse_ns);
  std::size_t listeners() const;

 private:
  mutable std::mutex mutex_;
  int next_ = 1;
  std::map<int, Listener> listeners_;
};

// The process-wide bus used by registerV4l2Backends(registry).
PulseBus& defaultPulseBus();

}  // namespace polarig::drivers::v4l2
