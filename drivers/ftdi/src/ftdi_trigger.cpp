// Trigger "ftdi": an FT232H-class chip in asynchronous bit-bang mode. One
// pulse is one bulk write of high_bytes active bytes and one idle byte; the
// chip clocks them onto the pins at the bit-bang rate, so the width is set by
// the chip's clock, not by the host's timing.
#include <libusb-1.0/libusb.h>

#include <cstdio>
#include <cstdlib>

#include "polarig/drivers/ftdi/backends.h"

namespace polarig::drivers::ftdi {
namespace {

std::string hex4(unsigned v) {
  char b[8];
  std::snprintf(b, sizeof b, "%04x", v & 0xFFFFu);
  return b;
}

struct Settings {
  std::uint16_t vid = 0x0403;
  std::uint16_t pid = 0x6014;
  std::string serial;  // "" = any (only one may match)
  char interface = 'A';
  unsigned line = 0;
  bool active_low = false;
  unsigned timeout_ms = 100;
  double rate_factor = 16;
  BitbangPlan plan;
  double requested_width_ns = 0;
};

class FtdiTrigger final : public TriggerBackend {
 public:
  FtdiTrigger(std::string id, std::shared_ptr<UsbBus> bus, Settings s, std::string where)
      : id_(std::move(id)), bus_(std::move(bus)), s_(std::move(s)), where_(std::move(where)) {
    ftdi_index_ = static_cast<unsigned>(s_.interface - 'A') + 1;
    usb_interface_ = static_cast<int>(ftdi_index_) - 1;
    endpoint_ =
        static_cast<std::uint8_t>(0x02 + 2 * usb_interface_);  // A 0x02, B 0x04, C 0x06, D 0x08
    mask_ = static_cast<std::uint8_t>(1u << s_.line);
    idle_ = s_.active_low ? mask_ : 0;
    const std::uint8_t active = s_.active_low ? 0 : mask_;
    pulse_.assign(s_.plan.high_bytes, active);
    pulse_.push_back(idle_);
  }
  ~FtdiTrigger() override { closeHandle(); }

  Status open() override {
    closeHandle();
    Status st = find();
    if (st) st = claim();
    if (st) st = init();
    if (!st) {
      closeHandle();
      return st;
    }
    lost_ = false;
    return {};
  }

  void close() override { closeHandle(); }

  // Re-finds the device (it may come back at a new address after a replug)
  // and sets it up from scratch.
  Status recover() override { return open(); }

  bool disconnected() const override { return lost_; }

  Result<TimeNs> fire() override {
    if (handle_ < 0) return deviceError(id_, "not_open", id_ + ": ftdi trigger is not open");
    int transferred = 0;
    const TimeNs t = SteadyClock::instance().now();
    const int rc = bus_->bulkOut(handle_, endpoint_, pulse_.data(), static_cast<int>(pulse_.size()),
                                 transferred, s_.timeout_ms);
    if (rc == LIBUSB_ERROR_TIMEOUT) {
      usb_timeouts_++;
      return usbFailure(rc, "the pulse (" + std::to_string(pulse_.size()) +
                                " bytes) was not taken within " + std::to_string(s_.timeout_ms) +
                                " ms (" + std::to_string(transferred) +
                                " sent; the pin may be left active)");
    }
    if (rc < 0) return usbFailure(rc, "pulse write failed");
    if (transferred != static_cast<int>(pulse_.size())) {
      short_writes_++;
      return deviceError(id_, "short_write",
                         id_ + ": pulse write sent " + std::to_string(transferred) + " of " +
                             std::to_string(pulse_.size()) +
                             " bytes (the pin may be left active) " + describe());
    }
    pulses_++;
    return t;
  }

  nlohmann::json info() const override {
    return {{"driver", "libusb"},
            {"vid", "0x" + hex4(s_.vid)},
            {"pid", "0x" + hex4(s_.pid)},
            {"serial", found_.serial.empty() ? s_.serial : found_.serial},
            {"interface", std::string(1, s_.interface)},
            {"line", s_.line},
            {"active_low", s_.active_low},
            {"bus", found_.bus},
            {"address", found_.address},
            {"port_path", found_.port_path},
            {"bcd_device", "0x" + hex4(found_.bcd_device)},
            {"pulse_width_us", s_.requested_width_ns / 1e3},
            {"bitbang",
             {{"divisor", s_.plan.divisor},
              {"rate_factor", s_.rate_factor},
              {"byte_period_ns", s_.plan.byte_period_ns},
              {"high_bytes", s_.plan.high_bytes},
              {"width_us", s_.plan.width_ns / 1e3}}}};
  }

  nlohmann::json counters() const override {
    return {{"pulses", pulses_}, {"usb_timeouts", usb_timeouts_}, {"short_writes", short_writes_}};
  }

 private:
  std::string describe() const {
    std::string d = "[USB " + hex4(s_.vid) + ":" + hex4(s_.pid);
    if (!s_.serial.empty()) d += " serial " + s_.serial;
    d += ", interface ";
    d += s_.interface;
    return d + "]";
  }

  Error named(const std::string& reason, const std::string& message,
              const std::string& field) const {
    Error e =
        deviceError(id_, reason, id_ + ": " + message + " " + describe() + " [" + field + "]");
    e.field = field;
    return e;
  }

  Error usbFailure(int rc, const std::string& what, const std::string& field_key = "vid") {
    std::string reason = "usb_error";
    std::string hint;
    switch (rc) {
      case LIBUSB_ERROR_NO_DEVICE:
        reason = "disconnected";
        hint = " (unplugged)";
        lost_ = true;
        break;
      case LIBUSB_ERROR_TIMEOUT:
        reason = "usb_timeout";
        break;
      case LIBUSB_ERROR_PIPE:
        reason = "usb_stall";
        break;
      case LIBUSB_ERROR_ACCESS:
        reason = "permission_denied";
        hint =
            " (the daemon's user needs a udev rule for " + hex4(s_.vid) + ":" + hex4(s_.pid) + ")";
        break;
      case LIBUSB_ERROR_BUSY:
        reason = "interface_busy";
        hint = " (claimed by another program)";
        break;
      default:
        break;
    }
    return named(reason, what + ": " + usbErrorName(rc) + hint, where_ + ".params." + field_key);
  }

  static std::string list(const std::vector<UsbDeviceDesc>& devs) {
    std::string s;
    for (const auto& d : devs) {
      if (!s.empty()) s += "; ";
      s += hex4(d.vid) + ":" + hex4(d.pid) + " serial \"" + d.serial + "\" at " + d.port_path;
      if (!d.serial_error.empty()) s += " (" + d.serial_error + ")";
    }
    return s.empty() ? "none" : s;
  }

  Status find() {
    std::vector<UsbDeviceDesc> devs;
    int rc = bus_->list(s_.vid, s_.pid, devs);
    if (rc < 0) return usbFailure(rc, "cannot list USB devices");
    std::vector<UsbDeviceDesc> match;
    for (const auto& d : devs)
      if (s_.serial.empty() || d.serial == s_.serial) match.push_back(d);
    if (match.empty()) {
      // Say what is there: the usual mistake is a wrong pid or serial.
      std::vector<UsbDeviceDesc> others;
      (void)bus_->list(s_.vid, -1, others);
      const std::string field = !s_.serial.empty() && !devs.empty() ? "serial" : "pid";
      return named("no_device",
                   "no USB device " + hex4(s_.vid) + ":" + hex4(s_.pid) +
                       (s_.serial.empty() ? "" : " with serial \"" + s_.serial + "\"") +
                       " found (vendor " + hex4(s_.vid) + " devices present: " + list(others) + ")",
                   where_ + ".params." + field);
    }
    if (match.size() > 1)
      return named("ambiguous_device",
                   std::to_string(match.size()) +
                       " devices match; set params.serial to one of: " + list(match),
                   where_ + ".params.serial");
    found_ = match.front();
    // The clock arithmetic holds for H-class chips only (120 MHz clock / 10);
    // an FT232R, FT2232D or FT-X runs at 3 MHz and would make pulses 4x long.
    const std::uint16_t gen = found_.bcd_device;
    if (gen != 0x0700 && gen != 0x0800 && gen != 0x0900)
      return named("unsupported_chip",
                   "the device at " + found_.port_path +
                       " is not an H-class FTDI chip (bcdDevice 0x" + hex4(gen) +
                       "; FT232H is 0x0900, FT2232H 0x0700, FT4232H 0x0800)",
                   where_ + ".params.pid");
    rc = bus_->open(found_.bus, found_.address);
    if (rc < 0) return usbFailure(rc, "cannot open the device at " + found_.port_path);
    handle_ = rc;
    return {};
  }

  Status claim() {
    int rc = bus_->kernelDriverActive(handle_, usb_interface_);
    if (rc == 1) {
      // ftdi_sio binds every FTDI interface as a tty; bit-bang needs it gone.
      rc = bus_->detachKernelDriver(handle_, usb_interface_);
      if (rc < 0) return usbFailure(rc, "cannot detach the kernel driver (ftdi_sio)", "interface");
    } else if (rc < 0 && rc != LIBUSB_ERROR_NOT_SUPPORTED) {
      return usbFailure(rc, "cannot query the kernel driver", "interface");
    }
    rc = bus_->claimInterface(handle_, usb_interface_);
    if (rc < 0) return usbFailure(rc, "cannot claim the interface", "interface");
    claimed_ = true;
    return {};
  }

  Status init() {
    int rc = bus_->controlOut(handle_, kSioReset, kResetSio,
                              static_cast<std::uint16_t>(ftdi_index_), s_.timeout_ms);
    if (rc < 0) return usbFailure(rc, "reset (SIO_RESET) failed");
    rc = bus_->controlOut(handle_, kSioSetBaudrate, s_.plan.value, s_.plan.index, s_.timeout_ms);
    if (rc < 0)
      return usbFailure(rc, "setting the bit-bang clock (SIO_SET_BAUDRATE) failed",
                        "pulse_width_us");
    const auto mode = static_cast<std::uint16_t>((kBitmodeBitbang << 8) | mask_);
    rc = bus_->controlOut(handle_, kSioSetBitmode, mode, static_cast<std::uint16_t>(ftdi_index_),
                          s_.timeout_ms);
    if (rc < 0) return usbFailure(rc, "entering bit-bang mode (SIO_SET_BITMODE) failed", "line");
    // Drive the pin to its idle level now, not at the first pulse.
    int transferred = 0;
    rc = bus_->bulkOut(handle_, endpoint_, &idle_, 1, transferred, s_.timeout_ms);
    if (rc < 0) return usbFailure(rc, "setting the idle level failed", "line");
    return {};
  }

  // Leaves the chip in bit-bang mode at the idle level: leaving bit-bang
  // (or re-attaching ftdi_sio) turns D0 back into UART TXD, which idles high
  // and would look like a trigger on a pin wired to a camera.
  void closeHandle() {
    if (handle_ >= 0) {
      if (claimed_) (void)bus_->releaseInterface(handle_, usb_interface_);
      bus_->close(handle_);
    }
    handle_ = -1;
    claimed_ = false;
  }

  std::string id_;
  std::shared_ptr<UsbBus> bus_;
  Settings s_;
  std::string where_;
  unsigned ftdi_index_ = 1;
  int usb_interface_ = 0;
  std::uint8_t endpoint_ = 0x02;
  std::uint8_t mask_ = 1;
  std::uint8_t idle_ = 0;
  std::vector<std::uint8_t> pulse_;

  UsbDeviceDesc found_;
  int handle_ = -1;
  bool claimed_ = false;
  bool lost_ = false;
  std::uint64_t pulses_ = 0, usb_timeouts_ = 0, short_writes_ = 0;
};

Result<std::uint16_t> usbId(const DeviceConfig& c, const std::string& key, std::uint16_t fallback) {
  const std::string field = c.where + ".params." + key;
  if (!c.params.contains(key)) return fallback;
  const auto& v = c.params.at(key);
  long long x = -1;
  if (v.is_number_integer()) {
    x = v.get<long long>();
  } else if (v.is_string()) {
    const std::string s = v.get<std::string>();
    char* end = nullptr;
    x = std::strtoll(s.c_str(), &end, 0);  // "0x0403" or "1027"
    if (s.empty() || end == nullptr || *end != '\0') x = -1;
  }
  if (x < 0 || x > 0xFFFF)
    return paramError(field, "bad_value",
                      c.where + ": params." + key + " must be a USB id like \"0x0403\"");
  return static_cast<std::uint16_t>(x);
}

}  // namespace

Result<std::unique_ptr<TriggerBackend>> makeFtdiTrigger(const DeviceConfig& c,
                                                        std::shared_ptr<UsbBus> bus) {
  if (Status st = checkKnownParams(c, {"vid", "pid", "serial", "interface", "line", "active_low", "pulse_width_us",
                                       "usb_timeout_ms", "bitbang_rate_factor", "max_byte_rate_hz"});
      !st)
    return std::move(st).error();
  const nlohmann::json& p = c.params;
  auto field = [&](const std::string& k) { return c.where + ".params." + k; };
  Settings s;
  auto vid = usbId(c, "vid", 0x0403);
  if (!vid) return std::move(vid).error();
  auto pid = usbId(c, "pid", 0x6014);
  if (!pid) return std::move(pid).error();
  s.vid = vid.value();
  s.pid = pid.value();
  if (p.contains("serial") && !p.at("serial").is_null()) {
    if (!p.at("serial").is_string() || p.at("serial").get<std::string>().empty())
      return paramError(field("serial"), "bad_type",
                        c.where + ": params.serial must be a non-empty string");
    s.serial = p.at("serial").get<std::string>();
  }
  if (p.contains("interface")) {
    const auto& v = p.at("interface");
    if (!v.is_string() || v.get<std::string>().size() != 1 || v.get<std::string>()[0] < 'A' ||
        v.get<std::string>()[0] > 'D')
      return paramError(field("interface"), "bad_value",
                        c.where + ": params.interface must be \"A\"..\"D\"");
    s.interface = v.get<std::string>()[0];
  }
  if (p.contains("line")) {
    const auto& v = p.at("line");
    if (!v.is_number_integer() || v.get<long long>() < 0 || v.get<long long>() > 7)
      return paramError(field("line"), "bad_value",
                        c.where + ": params.line must be 0..7 (D0..D7)");
    s.line = v.get<unsigned>();
  }
  if (p.contains("active_low")) {
    if (!p.at("active_low").is_boolean())
      return paramError(field("active_low"), "bad_type",
                        c.where + ": params.active_low must be true or false");
    s.active_low = p.at("active_low").get<bool>();
  }
  auto number = [&](const std::string& k, double fallback, double lo, double hi) -> Result<double> {
    if (!p.contains(k)) return fallback;
    const auto& v = p.at(k);
    if (!v.is_number() || !(v.get<double>() >= lo && v.get<double>() <= hi))
      return paramError(field(k), "bad_value",
                        c.where + ": params." + k + " must be a number in " + std::to_string(lo) +
                            ".." + std::to_string(hi));
    return v.get<double>();
  };
  auto width = number("pulse_width_us", 100, 0.01, 1e6);
  if (!width) return std::move(width).error();
  auto timeout = number("usb_timeout_ms", 100, 1, 10'000);
  if (!timeout) return std::move(timeout).error();
  auto factor = number("bitbang_rate_factor", 16, 1, 64);
  if (!factor) return std::move(factor).error();
  auto max_rate = number("max_byte_rate_hz", 1e6, 1e3, 3e7);
  if (!max_rate) return std::move(max_rate).error();
  s.timeout_ms = static_cast<unsigned>(timeout.value());
  s.rate_factor = factor.value();
  s.requested_width_ns = width.value() * 1e3;
  auto plan = planBitbang(s.requested_width_ns, static_cast<unsigned>(s.interface - 'A') + 1,
                          s.rate_factor, max_rate.value(), field("pulse_width_us"));
  if (!plan) return std::move(plan).error().context(c.where);
  s.plan = plan.value();
  std::unique_ptr<TriggerBackend> b =
      std::make_unique<FtdiTrigger>(c.id, std::move(bus), std::move(s), c.where);
  return b;
}

}  // namespace polarig::drivers::ftdi
