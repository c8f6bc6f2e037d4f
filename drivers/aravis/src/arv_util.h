// Small helpers at the Aravis (C, GLib) edge: GError to Error, owned GObjects.
// Thread-safety: reentrant.
#pragma once

#include <arv.h>

#include <string>

#include "polarig/common/result.h"

namespace polarig::drivers::aravis {

// Owns one GObject reference.
template <typename T>
class GRef {
 public:
  GRef() = default;
  explicit GRef(T* p) : p_(p) {}
  GRef(const GRef&) = delete;
  GRef& operator=(const GRef&) = delete;
  GRef(GRef&& o) noexcept : p_(o.p_) { o.p_ = nullptr; }
  GRef& operator=(GRef&& o) noexcept {
    if (this != &o) {
      reset();
      p_ = o.p_;
      o.p_ = nullptr;
    }
    return *this;
  }
  ~GRef() { reset(); }
  void reset() {
    if (p_) g_object_unref(p_);
    p_ = nullptr;
  }
  T* get() const { return p_; }
  explicit operator bool() const { return p_ != nullptr; }

 private:
  T* p_ = nullptr;
};

// A GError that a call may set; converts to an Error naming the device.
class GErr {
 public:
  GErr() = default;
  GErr(const GErr&) = delete;
  GErr& operator=(const GErr&) = delete;
  ~GErr() { g_clear_error(&e_); }
  GError** out() { return &e_; }
  bool failed() const { return e_ != nullptr; }
  std::string message() const { return e_ ? e_->message : ""; }
  // A timeout or a missing link after Aravis's own retries: the camera is gone.
  bool linkLost() const {
    return e_ && e_->domain == arv_device_error_quark() &&
           (e_->code == ARV_DEVICE_ERROR_TIMEOUT || e_->code == ARV_DEVICE_ERROR_NOT_CONNECTED ||
            e_->code == ARV_DEVICE_ERROR_TRANSFER_ERROR);
  }
  Error toError(const std::string& device, const std::string& what) const {
    return deviceError(device, linkLost() ? "disconnected" : "aravis_error",
                       device + ": " + what + ": " + (e_ ? e_->message : "unknown Aravis error"));
  }
  void clear() { g_clear_error(&e_); }

 private:
  GError* e_ = nullptr;
};

}  // namespace polarig::drivers::aravis
