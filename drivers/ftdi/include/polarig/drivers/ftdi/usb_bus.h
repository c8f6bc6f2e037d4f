// The seam between the FTDI back end and libusb-1.0: the calls it makes, with
// libusb's own error codes (LIBUSB_ERROR_*, negative), so unit tests can
// replace the bus with a scripted mock. makeLibusbBus() is the real one.
// Thread-safety: thread-bound (the back end owns one and is called under its
// device's mutex).
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

namespace polarig::drivers::ftdi {

struct UsbDeviceDesc {
  std::uint16_t vid = 0;
  std::uint16_t pid = 0;
  std::uint16_t bcd_device = 0;  // chip generation: 0x0700 FT2232H, 0x0800 FT4232H, 0x0900 FT232H
  std::string serial;            // "" when the device has none or it could not be read
  std::string serial_error;      // why it could not be read (e.g. no permission to open)
  std::string product;
  int bus = 0;
  int address = 0;
  std::string port_path;  // "1-2.3": bus, then port numbers
};

class UsbBus {
 public:
  using Handle = int;
  virtual ~UsbBus() = default;

  // Devices with this vendor id (and product id, unless pid < 0), with their
  // serial strings. 0 or a LIBUSB_ERROR_*.
  virtual int list(std::uint16_t vid, int pid, std::vector<UsbDeviceDesc>& out) = 0;
  // Opens the device at (bus, address). A handle >= 0 or a LIBUSB_ERROR_*.
  virtual int open(int bus, int address) = 0;
  virtual void close(Handle h) = 0;

  // 0/1 or a LIBUSB_ERROR_* (libusb_kernel_driver_active and friends).
  virtual int kernelDriverActive(Handle h, int interface_number) = 0;
  virtual int detachKernelDriver(Handle h, int interface_number) = 0;
  virtual int attachKernelDriver(Handle h, int interface_number) = 0;
  virtual int claimInterface(Handle h, int interface_number) = 0;
  virtual int releaseInterface(Handle h, int interface_number) = 0;

  // A vendor request to the device with no data stage (bmRequestType 0x40).
  // >= 0 or a LIBUSB_ERROR_*.
  virtual int controlOut(Handle h, std::uint8_t request, std::uint16_t value, std::uint16_t index,
                         unsigned timeout_ms) = 0;
  // A synchronous bulk OUT transfer. 0 or a LIBUSB_ERROR_*; `transferred`
  // is set either way (a timeout may have sent part of it).
  virtual int bulkOut(Handle h, std::uint8_t endpoint, const std::uint8_t* data, int length,
                      int& transferred, unsigned timeout_ms) = 0;
};

std::shared_ptr<UsbBus> makeLibusbBus();

// "LIBUSB_ERROR_TIMEOUT"-style name of a libusb error code.
std::string usbErrorName(int code);

}  // namespace polarig::drivers::ftdi
