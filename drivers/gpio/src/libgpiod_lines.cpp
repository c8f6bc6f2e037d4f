// The real GpioLines: a thin layer over libgpiod 1.6's v1 C API. Nothing here
// decides anything; errors go up as -errno for the back ends to name.
#include <gpiod.h>
#include <unistd.h>

#include <cerrno>
#include <ctime>
#include <map>

#include "polarig/drivers/gpio/gpio_lines.h"

namespace polarig::drivers::gpio {
namespace {

int minusErrno() { return errno > 0 ? -errno : -EIO; }

std::string devicePath(const std::string& chip) {
  return !chip.empty() && chip.front() == '/' ? chip : "/dev/" + chip;
}

class LibgpiodLines final : public GpioLines {
 public:
  ~LibgpiodLines() override {
    for (auto& [h, l] : lines_) gpiod_line_release(l.line);
    for (auto& [h, c] : chips_) gpiod_chip_close(c);
  }

  int openChip(const std::string& chip) override {
    errno = 0;
    gpiod_chip* c = chip.empty() || chip.front() == '/' ? gpiod_chip_open(chip.c_str())
                                                        : gpiod_chip_open_by_name(chip.c_str());
    if (c == nullptr) return minusErrno();
    const int h = next_++;
    chips_[h] = c;
    return h;
  }

  void closeChip(Handle chip) override {
    auto it = chips_.find(chip);
    if (it == chips_.end()) return;
    for (auto l = lines_.begin(); l != lines_.end();) {
      if (l->second.chip == chip) {
        gpiod_line_release(l->second.line);
        l = lines_.erase(l);
      } else {
        ++l;
      }
    }
    gpiod_chip_close(it->second);
    chips_.erase(it);
  }

  int numLines(Handle chip) override {
    gpiod_chip* c = chipOf(chip);
    if (c == nullptr) return -EBADF;
    return static_cast<int>(gpiod_chip_num_lines(c));
  }

  int requestOutput(Handle chip, unsigned offset, bool active_low, int initial,
                    const std::string& consumer) override {
    return request(chip, offset, active_low, GPIOD_LINE_REQUEST_DIRECTION_OUTPUT, initial,
                   consumer);
  }

  int requestRisingEdges(Handle chip, unsigned offset, bool active_low,
                         const std::string& consumer) override {
    return request(chip, offset, active_low, GPIOD_LINE_REQUEST_EVENT_RISING_EDGE, 0, consumer);
  }

  void releaseLine(Handle line) override {
    auto it = lines_.find(line);
    if (it == lines_.end()) return;
    gpiod_line_release(it->second.line);
    lines_.erase(it);
  }

  int setValue(Handle line, int value) override {
    gpiod_line* l = lineOf(line);
    if (l == nullptr) return -EBADF;
    errno = 0;
    return gpiod_line_set_value(l, value) == 0 ? 0 : minusErrno();
  }

  int waitEdge(Handle line, TimeNs timeout_ns) override {
    gpiod_line* l = lineOf(line);
    if (l == nullptr) return -EBADF;
    if (timeout_ns < 0) timeout_ns = 0;
    timespec ts{};
    ts.tv_sec = static_cast<time_t>(timeout_ns / kSecond);
    ts.tv_nsec = static_cast<long>(timeout_ns % kSecond);
    errno = 0;
    const int rc = gpiod_line_event_wait(l, &ts);
    return rc < 0 ? minusErrno() : rc;
  }

  int readEdge(Handle line, GpioEdgeEvent& out) override {
    gpiod_line* l = lineOf(line);
    if (l == nullptr) return -EBADF;
    gpiod_line_event ev{};
    errno = 0;
    if (gpiod_line_event_read(l, &ev) != 0) return minusErrno();
    out.timestamp_ns = static_cast<TimeNs>(ev.ts.tv_sec) * kSecond + ev.ts.tv_nsec;
    out.rising = ev.event_type == GPIOD_LINE_EVENT_RISING_EDGE;
    return 0;
  }

  bool chipPresent(const std::string& chip) override {
    return ::access(devicePath(chip).c_str(), F_OK) == 0;
  }

  TimeNs realtimeNow() override {
    timespec ts{};
    clock_gettime(CLOCK_REALTIME, &ts);
    return static_cast<TimeNs>(ts.tv_sec) * kSecond + ts.tv_nsec;
  }

  int listChips(std::vector<GpioChipInfo>& out) override {
    out.clear();
    errno = 0;
    gpiod_chip_iter* iter = gpiod_chip_iter_new();
    if (iter == nullptr) {
      // No /dev/gpiochip* at all is an empty list, not an error.
      return errno == ENOENT || errno == 0 ? 0 : minusErrno();
    }
    gpiod_chip* chip = nullptr;
    gpiod_foreach_chip(iter, chip) {
      GpioChipInfo info;
      info.name = gpiod_chip_name(chip);
      info.label = gpiod_chip_label(chip);
      info.path = "/dev/" + info.name;
      info.num_lines = gpiod_chip_num_lines(chip);
      for (unsigned i = 0; i < info.num_lines; ++i) {
        gpiod_line* l = gpiod_chip_get_line(chip, i);
        if (l == nullptr) continue;
        GpioLineInfo li;
        li.offset = i;
        const char* name = gpiod_line_name(l);
        const char* consumer = gpiod_line_consumer(l);
        li.name = name != nullptr ? name : "";
        li.consumer = consumer != nullptr ? consumer : "";
        li.used = gpiod_line_is_used(l);
        li.output = gpiod_line_direction(l) == GPIOD_LINE_DIRECTION_OUTPUT;
        li.active_low = gpiod_line_active_state(l) == GPIOD_LINE_ACTIVE_STATE_LOW;
        info.lines.push_back(std::move(li));
      }
      out.push_back(std::move(info));
    }
    gpiod_chip_iter_free(iter);
    return 0;
  }

 private:
  struct Line {
    Handle chip;
    gpiod_line* line;
  };

  gpiod_chip* chipOf(Handle h) const {
    auto it = chips_.find(h);
    return it == chips_.end() ? nullptr : it->second;
  }
  gpiod_line* lineOf(Handle h) const {
    auto it = lines_.find(h);
    return it == lines_.end() ? nullptr : it->second.line;
  }

  int request(Handle chip, unsigned offset, bool active_low, int type, int initial,
              const std::string& consumer) {
    gpiod_chip* c = chipOf(chip);
    if (c == nullptr) return -EBADF;
    errno = 0;
    gpiod_line* l = gpiod_chip_get_line(c, offset);
    if (l == nullptr) return minusErrno();
    gpiod_line_request_config cfg{};
    cfg.consumer = consumer.c_str();
    cfg.request_type = type;
    cfg.flags = active_low ? GPIOD_LINE_REQUEST_FLAG_ACTIVE_LOW : 0;
    errno = 0;
    if (gpiod_line_request(l, &cfg, initial) != 0) return minusErrno();
    const int h = next_++;
    lines_[h] = Line{chip, l};
    return h;
  }

  int next_ = 1;
  std::map<Handle, gpiod_chip*> chips_;
  std::map<Handle, Line> lines_;
};

}  // namespace

std::shared_ptr<GpioLines> makeLibgpiodLines() { return std::make_shared<LibgpiodLines>(); }

}  // namespace polarig::drivers::gpio
