#include "methods.h"

namespace polarig::daemon {

namespace {

// lock_key rides along in the params of mutating calls; handlers ignore it.
json withoutLockKey(const json& params) {
  json p = params;
  if (p.is_object()) p.erase("lock_key");
  return p;
}

void answer(protocol::Call& call, Result<json> r) {
  if (r) call.reply->result(std::move(r).value());
  else call.reply->error(r.error());
}

}  // namespace

void registerMethods(protocol::Server& server, CaptureService& svc) {
  using Fn = Result<json> (CaptureService::*)(const json&);
  auto add = [&](const std::string& name, Fn fn, bool mutating) {
    server.addMethod(
        name, [&svc, fn](protocol::Call& call) { answer(call, (svc.*fn)(withoutLockKey(call.params))); },
        mutating);
  };
  using ConstFn = Result<json> (CaptureService::*)(const json&) const;
  auto addRead = [&](const std::string& name, ConstFn fn) {
    server.addMethod(
        name, [&svc, fn](protocol::Call& call) { answer(call, (svc.*fn)(call.params)); }, false);
  };

  // Methods answered later, from another thread (capture.wait, devices.probe).
  using DeferredFn = void (CaptureService::*)(const json&, Answer);
  auto addDeferred = [&](const std::string& name, DeferredFn fn) {
    server.addMethod(
        name,
        [&svc, fn](protocol::Call& call) {
          auto reply = call.reply;
          (svc.*fn)(call.params, [reply](Result<json> r) {
            if (r) reply->result(std::move(r).value());
            else reply->error(r.error());
          });
        },
        false);
  };

  server.addMethod("rig.info", [&svc](protocol::Call& c) { answer(c, svc.rigInfo()); }, false);
  server.addMethod("rig.status", [&svc](protocol::Call& c) { answer(c, svc.rigStatus()); }, false);
  server.addMethod("devices.list", [&svc](protocol::Call& c) { answer(c, svc.devicesList()); }, false);
  add("devices.set", &CaptureService::devicesSet, true);

  add("session.open", &CaptureService::sessionOpen, true);
  add("session.close", &CaptureService::sessionClose, true);
  addRead("session.get", &CaptureService::sessionGet);
  addRead("session.list", &CaptureService::sessionList);

  add("capture.start", &CaptureService::captureStart, true);
  addDeferred("capture.wait", &CaptureService::captureWait);
  addDeferred("devices.probe", &CaptureService::devicesProbe);
  add("capture.pause", &CaptureService::capturePause, true);
  add("capture.resume", &CaptureService::captureResume, true);
  add("capture.abort", &CaptureService::captureAbort, true);

  add("queue.add", &CaptureService::queueAdd, true);
  addRead("queue.list", &CaptureService::queueList);
  add("queue.remove", &CaptureService::queueRemove, true);
  add("queue.clear", &CaptureService::queueClear, true);
  add("queue.start", &CaptureService::queueStart, true);
  add("queue.continue", &CaptureService::queueContinue, true);
  add("queue.stop", &CaptureService::queueStop, true);

  // The lock methods are not themselves subject to the lock: acquire answers
  // "locked" by itself, release needs the key anyway.
  add("lock.acquire", &CaptureService::lockAcquire, false);
  server.addMethod(  // its lock_key is the one to release, so it is not stripped
      "lock.release", [&svc](protocol::Call& c) { answer(c, svc.lockRelease(c.params)); }, false);

  add("sim.fault", &CaptureService::simFault, true);

  server.setLockCheck([&svc](const json& params) { return svc.checkLock(params); });
}

}  // namespace polarig::daemon
