// The seam between the GPIO back ends and libgpiod: the few line operations
// they use, with errors as -errno, so unit tests can replace the kernel with a
// scripted mock. makeLibgpiodLines() is the real one (libgpiod 1.6, v1 uAPI).
// Thread-safety: thread-bound (each back end owns one and is called under its
// device's mutex).
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "polarig/common/clock.h"

namespace polarig::drivers::gpio {

// One edge as the kernel reported it. timestamp_ns is the kernel's clock, which
// for the v1 uAPI is CLOCK_REALTIME before Linux 5.7 and CLOCK_MONOTONIC since:
// the back end converts (see toMonotonic in gpio_common.h).
struct GpioEdgeEvent {
  TimeNs timestamp_ns = 0;
  bool rising = true;
};

struct GpioLineInfo {
  unsigned offset = 0;
  std::string name;      // "" when the chip gives lines no names
  std::string consumer;  // "" when unused
  bool used = false;
  bool output = false;
  bool active_low = false;
};

struct GpioChipInfo {
  std::string name;   // "gpiochip0"
  std::string label;  // the driver's label, e.g. "pinctrl-bcm2711"
  std::string path;   // "/dev/gpiochip0"
  unsigned num_lines = 0;
  std::vector<GpioLineInfo> lines;
};

class GpioLines {
 public:
  using Handle = int;
  virtual ~GpioLines() = default;

  // A chip by name ("gpiochip0", looked up in /dev) or by path ("/dev/...").
  // Returns a handle >= 0 or -errno (ENOENT: no such chip, EACCES: permission).
  virtual int openChip(const std::string& chip) = 0;
  virtual void closeChip(Handle chip) = 0;  // releases its remaining lines
  virtual int numLines(Handle chip) = 0;    // >= 0 or -errno

  // Line requests return a line handle >= 0 or -errno (EBUSY: another
  // consumer holds it, EINVAL: no such offset).
  virtual int requestOutput(Handle chip, unsigned offset, bool active_low, int initial,
                            const std::string& consumer) = 0;
  virtual int requestRisingEdges(Handle chip, unsigned offset, bool active_low,
                                 const std::string& consumer) = 0;
  virtual void releaseLine(Handle line) = 0;

  virtual int setValue(Handle line, int value) = 0;  // 0 or -errno (ENODEV: chip gone)
  // Waits up to timeout_ns (0: only checks) for an edge event to be queued.
  // 1: one is queued, 0: timed out, or -errno.
  virtual int waitEdge(Handle line, TimeNs timeout_ns) = 0;
  virtual int readEdge(Handle line, GpioEdgeEvent& out) = 0;  // 0 or -errno

  // Whether the chip's device node still exists (a USB GPIO expander that was
  // unplugged loses it).
  virtual bool chipPresent(const std::string& chip) = 0;
  // CLOCK_REALTIME now, to recognise and convert realtime event timestamps.
  virtual TimeNs realtimeNow() = 0;
  // Every chip in /dev and its lines; 0 or -errno. An empty list is not an error.
  virtual int listChips(std::vector<GpioChipInfo>& out) = 0;
};

std::shared_ptr<GpioLines> makeLibgpiodLines();

}  // namespace polarig::drivers::gpio
