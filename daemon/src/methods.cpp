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
  // Methods that touch a device or the disk: parameters checked here on the
  // I/O thread, the work queued for the service's command thread, which answers.
  using CommandFn = Result<Command> (CaptureService::*)(const json&);
  auto addCommand = [&](const std::string& name, CommandFn fn, bool mutating) {
    server.addMethod(
        name,
        [&svc, fn, mutating](protocol::Call& call) {
          auto reply = call.reply;
          svc.run((svc.*fn)(mutating ? withoutLockKey(call.params) : call.params), [reply](Result<json> r) {
            if (r) reply->result(std::move(r).value());
            else reply->error(r.error());
          });
        },
        mutating);
  };

  // Methods answered later, from another thread (capture.wait, devices.probe).
  using DeferredFn = void (CaptureService::*)(const json&, Answer);
  auto addDeferred = [&](const std::string& name, DeferredFn fn, protocol::Access access) {
    server.addMethod(
        name,
        [&svc, fn](protocol::Call& call) {
          auto reply = call.reply;
          (svc.*fn)(call.params, [reply](Result<json> r) {
            if (r) reply->result(std::move(r).value());
            else reply->error(r.error());
          });
        },
        access);
  };

  // Answered on the I/O thread: in memory only, never blocking.
  // Both also say who is asking (role) and rig.info where the daemon listens.
  server.addMethod(
      "rig.info",
      [&svc, &server](protocol::Call& c) {
        auto r = svc.rigInfo();
        if (r) {
          json& info = r.value();
          info["role"] = protocol::toString(c.role);
          info["listeners"] = {{"unix", server.socketPath()},
                               {"tcp", server.tcpAddress().empty() ? json(nullptr) : json(server.tcpAddress())},
                               {"http", server.httpAddress().empty() ? json(nullptr) : json(server.httpAddress())}};
          json methods = json::object();
          for (const auto& [name, access] : server.methodTable()) methods[name] = protocol::toString(access);
          info["methods"] = std::move(methods);
        }
        answer(c, std::move(r));
      },
      protocol::Access::kRead);
  server.addMethod(
      "rig.status",
      [&svc](protocol::Call& c) {
        auto r = svc.rigStatus();
        if (r) r.value()["role"] = protocol::toString(c.role);
        answer(c, std::move(r));
      },
      protocol::Access::kRead);
  addCommand("devices.list", &CaptureService::devicesList, false);
  addCommand("devices.set", &CaptureService::devicesSet, true);

  addCommand("session.open", &CaptureService::sessionOpen, true);
  addCommand("session.close", &CaptureService::sessionClose, true);
  addCommand("session.get", &CaptureService::sessionGet, false);
  addCommand("session.list", &CaptureService::sessionList, false);

  addCommand("capture.start", &CaptureService::captureStart, true);
  addDeferred("capture.wait", &CaptureService::captureWait, protocol::Access::kRead);
  // Opens hardware to look for it: an operator's call, though it changes no state.
  addDeferred("devices.probe", &CaptureService::devicesProbe, protocol::Access::kControl);
  addCommand("capture.pause", &CaptureService::capturePause, true);
  addCommand("capture.resume", &CaptureService::captureResume, true);
  addCommand("capture.abort", &CaptureService::captureAbort, true);

  addCommand("queue.add", &CaptureService::queueAdd, true);
  addCommand("queue.list", &CaptureService::queueList, false);
  addCommand("queue.remove", &CaptureService::queueRemove, true);
  addCommand("queue.clear", &CaptureService::queueClear, true);
  addCommand("queue.start", &CaptureService::queueStart, true);
  addCommand("queue.continue", &CaptureService::queueContinue, true);
  addCommand("queue.stop", &CaptureService::queueStop, true);

  // The lock methods are not themselves subject to the lock: acquire answers
  // "locked" by itself, release needs the key anyway. Viewers may not take it.
  server.addMethod(
      "lock.acquire", [&svc](protocol::Call& c) { answer(c, svc.lockAcquire(withoutLockKey(c.params))); },
      protocol::Access::kControl);
  server.addMethod(  // its lock_key is the one to release, so it is not stripped
      "lock.release", [&svc](protocol::Call& c) { answer(c, svc.lockRelease(c.params)); },
      protocol::Access::kControl);

  addCommand("sim.fault", &CaptureService::simFault, true);

  server.setLockCheck([&svc](const json& params) { return svc.checkLock(params); });
}

}  // namespace polarig::daemon
