// A scripted UsbBus standing in for libusb and an FT232H-class chip: devices
// to find, errors to return, every call recorded with its time, and a model
// of the pins: it decodes SIO_SET_BAUDRATE / SIO_SET_BITMODE the way the chip
// does (independently of the back end's arithmetic) so a test can compute the
// pulse a bulk write would put on a pin.
#pragma once

#include <libusb-1.0/libusb.h>

#include <map>
#include <string>
#include <vector>

#include "polarig/common/clock.h"
#include "polarig/drivers/ftdi/usb_bus.h"

namespace polarig::drivers::ftdi::testing {

struct UsbCall {
  std::string op;  // "list", "open", "detach", "claim", "release", "control", "bulk", "close"
  int handle = -1;
  int request = 0;
  int value = 0;
  int index = 0;
  int endpoint = 0;
  std::vector<std::uint8_t> data;
  TimeNs t_begin = 0;
};

class MockUsbBus final : public UsbBus {
 public:
  // --- scripting ---
  void addDevice(std::uint16_t vid, std::uint16_t pid, std::string serial, int bus = 1,
                 int address = 4, std::uint16_t bcd_device = 0x0900) {
    UsbDeviceDesc d;
    d.vid = vid;
    d.pid = pid;
    d.bcd_device = bcd_device;
    d.serial = std::move(serial);
    d.bus = bus;
    d.address = address;
    d.port_path = std::to_string(bus) + "-" + std::to_string(address);
    devices_.push_back(d);
  }
  void unplugAll() {
    devices_.clear();
    for (auto& [h, alive] : handles_) alive = false;
  }
  int open_error = 0;
  int claim_error = 0;
  int kernel_driver_active = 1;      // ftdi_sio bound, as on a stock system
  std::map<int, int> control_error;  // request -> LIBUSB_ERROR_*
  // The next bulk write: returns this error (0: none) and sends this many
  // bytes (-1: all).
  int next_bulk_error = 0;
  int next_bulk_sends = -1;

  // --- inspection ---
  const std::vector<UsbCall>& calls() const { return calls_; }
  std::vector<UsbCall> callsOf(const std::string& op) const {
    std::vector<UsbCall> out;
    for (const auto& c : calls_)
      if (c.op == op) out.push_back(c);
    return out;
  }
  void clearCalls() { calls_.clear(); }
  int openHandles() const { return static_cast<int>(handles_.size()); }
  bool claimed(int iface) const { return claimed_.count(iface) != 0; }

  // The chip's model, decoded from the last requests it got:
  //   baud = 12 MHz / divisor with wIndex bit 9 (the 120 MHz / 10 clock) set,
  //   3 MHz / divisor without; byte rate = rate_factor * baud.
  double bytePeriodNs(double rate_factor) const {
    const double base = (baud_index_ & 0x0200) != 0 ? 12e6 : 3e6;
    const int divisor = baud_value_ & 0x3FFF;  // fraction bits must be zero here
    return 1e9 / (rate_factor * base / divisor);
  }
  int bitmode() const { return bitmode_value_ >> 8; }
  int outputMask() const { return bitmode_value_ & 0xFF; }
  // Width in ns of the active run on `line` in one bulk write's bytes.
  double pulseWidthNs(const std::vector<std::uint8_t>& bytes, unsigned line, bool active_low,
                      double rate_factor) const {
    const auto bit = static_cast<std::uint8_t>(1u << line);
    int run = 0;
    for (std::uint8_t b : bytes) {
      const bool active = ((b & bit) != 0) != active_low;
      if (active) run++;
    }
    return run * bytePeriodNs(rate_factor);
  }

  // --- UsbBus ---
  int list(std::uint16_t vid, int pid, std::vector<UsbDeviceDesc>& out) override {
    record("list", -1);
    out.clear();
    for (const auto& d : devices_)
      if (d.vid == vid && (pid < 0 || d.pid == pid)) out.push_back(d);
    return 0;
  }
  int open(int bus, int address) override {
    record("open", -1);
    if (open_error != 0) return open_error;
    for (const auto& d : devices_)
      if (d.bus == bus && d.address == address) {
        const int h = next_++;
        handles_[h] = true;
        return h;
      }
    return LIBUSB_ERROR_NO_DEVICE;
  }
  void close(Handle h) override {
    record("close", h);
    handles_.erase(h);
    claimed_.clear();
  }
  int kernelDriverActive(Handle h, int) override {
    if (int rc = alive(h); rc != 0) return rc;
    return kernel_driver_active;
  }
  int detachKernelDriver(Handle h, int) override {
    record("detach", h);
    if (int rc = alive(h); rc != 0) return rc;
    kernel_driver_active = 0;
    return 0;
  }
  int attachKernelDriver(Handle h, int) override {
    record("attach", h);
    return alive(h);
  }
  int claimInterface(Handle h, int iface) override {
    UsbCall& c = record("claim", h);
    c.index = iface;
    if (int rc = alive(h); rc != 0) return rc;
    if (claim_error != 0) return claim_error;
    claimed_.insert({iface, true});
    return 0;
  }
  int releaseInterface(Handle h, int iface) override {
    record("release", h);
    claimed_.erase(iface);
    return alive(h);
  }
  int controlOut(Handle h, std::uint8_t request, std::uint16_t value, std::uint16_t index,
                 unsigned) override {
    UsbCall& c = record("control", h);
    c.request = request;
    c.value = value;
    c.index = index;
    if (int rc = alive(h); rc != 0) return rc;
    auto e = control_error.find(request);
    if (e != control_error.end()) return e->second;
    if (request == 0x03) {
      baud_value_ = value;
      baud_index_ = index;
    }
    if (request == 0x0B) bitmode_value_ = value;
    return 0;
  }
  int bulkOut(Handle h, std::uint8_t endpoint, const std::uint8_t* data, int length,
              int& transferred, unsigned) override {
    UsbCall& c = record("bulk", h);
    c.endpoint = endpoint;
    c.data.assign(data, data + length);
    transferred = 0;
    if (int rc = alive(h); rc != 0) return rc;
    const int err = next_bulk_error;
    const int sends = next_bulk_sends;
    next_bulk_error = 0;
    next_bulk_sends = -1;
    transferred = sends < 0 ? length : sends;
    return err;
  }

 private:
  UsbCall& record(const std::string& op, int h) {
    calls_.push_back(UsbCall{op, h, 0, 0, 0, 0, {}, SteadyClock::instance().now()});
    return calls_.back();
  }
  int alive(Handle h) const {
    auto it = handles_.find(h);
    if (it == handles_.end()) return LIBUSB_ERROR_NOT_FOUND;
    return it->second ? 0 : LIBUSB_ERROR_NO_DEVICE;
  }

  std::vector<UsbDeviceDesc> devices_;
  std::map<int, bool> handles_;  // handle -> device still plugged in
  std::map<int, bool> claimed_;
  std::vector<UsbCall> calls_;
  int next_ = 1;
  int baud_value_ = 0, baud_index_ = 0, bitmode_value_ = 0;
};

}  // namespace polarig::drivers::ftdi::testing
