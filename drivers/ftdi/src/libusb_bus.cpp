// The real UsbBus: a thin layer over libusb-1.0. Nothing here decides
// anything; libusb's error codes go up for the back end to name.
#include <libusb-1.0/libusb.h>

#include <map>

#include "polarig/drivers/ftdi/usb_bus.h"

namespace polarig::drivers::ftdi {
namespace {

std::string portPath(libusb_device* d) {
  std::uint8_t ports[8];
  const int n = libusb_get_port_numbers(d, ports, sizeof ports);
  std::string p = std::to_string(libusb_get_bus_number(d));
  for (int i = 0; i < n; ++i) p += (i == 0 ? "-" : ".") + std::to_string(ports[i]);
  return p;
}

class LibusbBus final : public UsbBus {
 public:
  LibusbBus() { init_rc_ = libusb_init(&ctx_); }
  ~LibusbBus() override {
    for (auto& [h, dh] : handles_) libusb_close(dh);
    if (init_rc_ == 0) libusb_exit(ctx_);
  }

  int list(std::uint16_t vid, int pid, std::vector<UsbDeviceDesc>& out) override {
    out.clear();
    if (init_rc_ != 0) return init_rc_;
    libusb_device** devs = nullptr;
    const ssize_t n = libusb_get_device_list(ctx_, &devs);
    if (n < 0) return static_cast<int>(n);
    for (ssize_t i = 0; i < n; ++i) {
      libusb_device_descriptor dd{};
      if (libusb_get_device_descriptor(devs[i], &dd) != 0) continue;
      if (dd.idVendor != vid || (pid >= 0 && dd.idProduct != pid)) continue;
      UsbDeviceDesc d;
      d.vid = dd.idVendor;
      d.pid = dd.idProduct;
      d.bcd_device = dd.bcdDevice;
      d.bus = libusb_get_bus_number(devs[i]);
      d.address = libusb_get_device_address(devs[i]);
      d.port_path = portPath(devs[i]);
      // Strings need an open device; without permission the device is still
      // listed, with the reason.
      libusb_device_handle* dh = nullptr;
      const int rc = libusb_open(devs[i], &dh);
      if (rc == 0) {
        unsigned char buf[256];
        if (dd.iSerialNumber != 0) {
          const int len = libusb_get_string_descriptor_ascii(dh, dd.iSerialNumber, buf, sizeof buf);
          if (len > 0)
            d.serial.assign(reinterpret_cast<char*>(buf), static_cast<std::size_t>(len));
          else
            d.serial_error = usbErrorName(len);
        }
        if (dd.iProduct != 0) {
          const int len = libusb_get_string_descriptor_ascii(dh, dd.iProduct, buf, sizeof buf);
          if (len > 0)
            d.product.assign(reinterpret_cast<char*>(buf), static_cast<std::size_t>(len));
        }
        libusb_close(dh);
      } else {
        d.serial_error = "cannot open to read the serial: " + usbErrorName(rc);
      }
      out.push_back(std::move(d));
    }
    libusb_free_device_list(devs, 1);
    return 0;
  }

  int open(int bus, int address) override {
    if (init_rc_ != 0) return init_rc_;
    libusb_device** devs = nullptr;
    const ssize_t n = libusb_get_device_list(ctx_, &devs);
    if (n < 0) return static_cast<int>(n);
    int rc = LIBUSB_ERROR_NO_DEVICE;
    for (ssize_t i = 0; i < n; ++i) {
      if (libusb_get_bus_number(devs[i]) != bus || libusb_get_device_address(devs[i]) != address)
        continue;
      libusb_device_handle* dh = nullptr;
      rc = libusb_open(devs[i], &dh);
      if (rc == 0) {
        rc = next_++;
        handles_[rc] = dh;
      }
      break;
    }
    libusb_free_device_list(devs, 1);
    return rc;
  }

  void close(Handle h) override {
    auto it = handles_.find(h);
    if (it == handles_.end()) return;
    libusb_close(it->second);
    handles_.erase(it);
  }

  int kernelDriverActive(Handle h, int iface) override {
    auto* dh = handle(h);
    return dh == nullptr ? LIBUSB_ERROR_NOT_FOUND : libusb_kernel_driver_active(dh, iface);
  }
  int detachKernelDriver(Handle h, int iface) override {
    auto* dh = handle(h);
    return dh == nullptr ? LIBUSB_ERROR_NOT_FOUND : libusb_detach_kernel_driver(dh, iface);
  }
  int attachKernelDriver(Handle h, int iface) override {
    auto* dh = handle(h);
    return dh == nullptr ? LIBUSB_ERROR_NOT_FOUND : libusb_attach_kernel_driver(dh, iface);
  }
  int claimInterface(Handle h, int iface) override {
    auto* dh = handle(h);
    return dh == nullptr ? LIBUSB_ERROR_NOT_FOUND : libusb_claim_interface(dh, iface);
  }
  int releaseInterface(Handle h, int iface) override {
    auto* dh = handle(h);
    return dh == nullptr ? LIBUSB_ERROR_NOT_FOUND : libusb_release_interface(dh, iface);
  }

  int controlOut(Handle h, std::uint8_t request, std::uint16_t value, std::uint16_t index,
                 unsigned timeout_ms) override {
    auto* dh = handle(h);
    if (dh == nullptr) return LIBUSB_ERROR_NOT_FOUND;
    const auto type =
        static_cast<std::uint8_t>(static_cast<unsigned>(LIBUSB_REQUEST_TYPE_VENDOR) |
                                  static_cast<unsigned>(LIBUSB_RECIPIENT_DEVICE) |
                                  static_cast<unsigned>(LIBUSB_ENDPOINT_OUT));  // 0x40
    return libusb_control_transfer(dh, type, request, value, index, nullptr, 0, timeout_ms);
  }

  int bulkOut(Handle h, std::uint8_t endpoint, const std::uint8_t* data, int length,
              int& transferred, unsigned timeout_ms) override {
    transferred = 0;
    auto* dh = handle(h);
    if (dh == nullptr) return LIBUSB_ERROR_NOT_FOUND;
    // libusb takes a non-const buffer for both directions; OUT never writes it.
    return libusb_bulk_transfer(dh, endpoint, const_cast<std::uint8_t*>(data), length, &transferred,
                                timeout_ms);
  }

 private:
  libusb_device_handle* handle(Handle h) const {
    auto it = handles_.find(h);
    return it == handles_.end() ? nullptr : it->second;
  }

  libusb_context* ctx_ = nullptr;
  int init_rc_ = 0;
  int next_ = 1;
  std::map<Handle, libusb_device_handle*> handles_;
};

}  // namespace

std::shared_ptr<UsbBus> makeLibusbBus() { return std::make_shared<LibusbBus>(); }

std::string usbErrorName(int code) { return libusb_error_name(code); }

}  // namespace polarig::drivers::ftdi
