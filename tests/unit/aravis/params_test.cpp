// Aravis back-end params and the GigE Vision action command, without any
// camera: bad params give errors naming the field; the action datagram has
// the GVCP layout; the sender waits for acknowledgements with a deadline.
#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <thread>

#include <gtest/gtest.h>

#include "polarig/drivers/aravis/action.h"
#include "polarig/drivers/aravis/backends.h"
#include "polarig/drivers/aravis/params.h"

namespace polarig::drivers::aravis {
namespace {

DeviceConfig camera(nlohmann::json params) {
  DeviceConfig c;
  c.id = "cam0";
  c.backend = "aravis";
  c.params = std::move(params);
  c.calibration.width = 640;
  c.calibration.height = 480;
  c.calibration.fx = c.calibration.fy = 800;
  c.where = "rig.json: devices[0]";
  return c;
}

nlohmann::json good() { return {{"device", "127.0.0.1"}, {"trigger", "line"}}; }

TEST(AravisParams, DefaultsAreDeliberate) {
  auto p = parseCameraParams(camera(good()));
  ASSERT_TRUE(p.ok()) << p.error().message;
  EXPECT_EQ(p->pixel_format, "Mono16");
  EXPECT_EQ(p->bit_depth, 16);
  EXPECT_EQ(p->packet_size, 9000);
  EXPECT_EQ(p->socket_buffer_bytes, 4 * 1024 * 1024);
  EXPECT_EQ(p->trigger, TriggerMode::Line);
  EXPECT_EQ(p->trigger_line, "Line0");
  EXPECT_EQ(p->timestamp, TimestampSource::Auto);
  EXPECT_EQ(p->wake_after_ns, 5 * kMillisecond);
  auto m8 = good();
  m8["pixel_format"] = "Mono8";
  EXPECT_EQ(parseCameraParams(camera(m8))->bit_depth, 8);
}

TEST(AravisParams, BadParamsNameTheField) {
  struct Case {
    nlohmann::json patch;
    const char* field;
    const char* says;
  };
  const Case cases[] = {
      {{{"device", nullptr}}, "device", "exactly one of"},
      {{{"serial", "X1"}}, "device", "exactly one of"},
      {{{"trigger", nullptr}}, "trigger", "required"},
      {{{"trigger", "hardware"}}, "trigger", "expected one of"},
      {{{"pixel_format", "BayerRG8"}}, "pixel_format", "Mono8"},
      {{{"width", 1024}}, "width", "calibration"},
      {{{"exposure_ms", -1}}, "exposure_ms", "outside"},
      {{{"exposure_ms", "5"}}, "exposure_ms", "number"},
      {{{"packet_size", 100000}}, "packet_size", "outside"},
      {{{"packet_size", 1500.5}}, "packet_size", "integer"},
      {{{"bit_depth", 14}, {"pixel_format", "Mono12"}}, "bit_depth", "outside"},
      {{{"exposur_ms", 5}}, "exposur_ms", "not a parameter"},
      {{{"timestamp", "ptp"}}, "timestamp", "expected one of"},
      {{{"device_key", 1}}, "device_key", "only to trigger"},
      {{{"trigger", "action"}}, "device_key", "required"},
      {{{"trigger", "action"}, {"device_key", 1}, {"group_key", 2}, {"group_mask", 0}}, "group_mask", "not be 0"},
      {{{"packet_resend", 1}}, "packet_resend", "true or false"},
  };
  for (const Case& c : cases) {
    nlohmann::json p = good();
    for (const auto& [k, v] : c.patch.items()) {
      if (v.is_null()) p.erase(k);
      else p[k] = v;
    }
    auto r = parseCameraParams(camera(p));
    ASSERT_FALSE(r.ok()) << c.patch.dump();
    EXPECT_EQ(r.error().code, ErrorCode::InvalidParams);
    EXPECT_EQ(r.error().field, std::string("rig.json: devices[0].params.") + c.field) << r.error().message;
    EXPECT_NE(r.error().message.find(c.says), std::string::npos) << r.error().message;
    EXPECT_NE(r.error().message.find("rig.json: devices[0]"), std::string::npos) << r.error().message;
  }
  auto nocal = camera(good());
  nocal.calibration.width = 0;
  EXPECT_EQ(parseCameraParams(nocal).error().field, "rig.json: devices[0].calibration");
}

TEST(AravisParams, RegistryRejectsBadTriggerParams) {
  BackendRegistry reg;
  registerAravisBackends(reg);
  DeviceConfig t;
  t.id = "trig";
  t.kind = DeviceKind::Trigger;
  t.backend = "aravis-software";
  t.where = "rig.json: devices[3]";
  t.params = {{"cameras", nlohmann::json::array()}};
  auto r = reg.makeTrigger(t);
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().field, "rig.json: devices[3].params.cameras");
  t.backend = "aravis-action";
  t.params = {{"device_key", 1}, {"group_key", 1}};
  r = reg.makeTrigger(t);
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().field, "rig.json: devices[3].params.group_mask");
  t.params = {{"device_key", 1}, {"group_key", 1}, {"group_mask", 1}, {"destinations", {"not-an-ip"}}};
  r = reg.makeTrigger(t);
  ASSERT_TRUE(r.ok());
  EXPECT_FALSE(r.value()->open().ok());
}

TEST(AravisAction, DatagramLayout) {
  const auto b = encodeActionCommand({0x11223344, 0x55667788, 0x000000ff}, 0x0102, true);
  const std::vector<std::uint8_t> want = {0x42, 0x01, 0x01, 0x00, 0x00, 0x0c, 0x01, 0x02, 0x11, 0x22,
                                          0x33, 0x44, 0x55, 0x66, 0x77, 0x88, 0x00, 0x00, 0x00, 0xff};
  EXPECT_EQ(b, want);
  const auto s = encodeActionCommand({1, 2, 3}, 7, false, 0x0102030405060708ull);
  ASSERT_EQ(s.size(), 28u);
  EXPECT_EQ(s[1], 0x80);  // scheduled, no ack
  EXPECT_EQ(s[5], 20);
  EXPECT_EQ(s[20], 0x01);
  EXPECT_EQ(s[27], 0x08);
}

// A stand-in camera on 127.0.0.31:<port> that checks the keys and acks.
TEST(AravisAction, SenderDeliversAndWaitsForAcks) {
  const int fd = ::socket(AF_INET, SOCK_DGRAM, 0);
  ASSERT_GE(fd, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  inet_pton(AF_INET, "127.0.0.31", &a.sin_addr);
  ASSERT_EQ(::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a), 0);
  socklen_t len = sizeof a;
  ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len);
  const int port = ntohs(a.sin_port);

  ActionTriggerParams p;
  p.keys = {7, 9, 1};
  p.destinations = {"127.0.0.31"};
  p.port = port;
  p.ack = true;
  p.ack_timeout_ms = 50;
  ActionSender sender(p);
  ASSERT_TRUE(sender.open("trig").ok());

  std::vector<std::uint8_t> seen;
  std::thread peer([&] {
    pollfd pf{fd, POLLIN, 0};
    if (::poll(&pf, 1, 1000) <= 0) return;
    std::uint8_t buf[64];
    sockaddr_in from{};
    socklen_t fl = sizeof from;
    const ssize_t n = ::recvfrom(fd, buf, sizeof buf, 0, reinterpret_cast<sockaddr*>(&from), &fl);
    seen.assign(buf, buf + std::max<ssize_t>(0, n));
    const std::uint8_t ack[8] = {0, 0, 0x01, 0x01, 0, 0, buf[6], buf[7]};
    ::sendto(fd, ack, sizeof ack, 0, reinterpret_cast<sockaddr*>(&from), fl);
  });
  auto r = sender.fire("trig");
  peer.join();
  ASSERT_TRUE(r.ok()) << r.error().message;
  ASSERT_EQ(seen.size(), 20u);
  EXPECT_EQ(seen[0], 0x42);
  EXPECT_EQ(seen[11], 7);   // device key
  EXPECT_EQ(seen[15], 9);   // group key
  EXPECT_EQ(seen[19], 1);   // group mask

  // Nobody answers this time: a timeout error within the ack deadline.
  const TimeNs t0 = SteadyClock::instance().now();
  auto r2 = sender.fire("trig");
  ASSERT_FALSE(r2.ok());
  EXPECT_EQ(r2.error().reason, "timeout");
  EXPECT_LT(SteadyClock::instance().now() - t0, 200 * kMillisecond);
  EXPECT_EQ(sender.acksMissing(), 1u);
  ::close(fd);
}

}  // namespace
}  // namespace polarig::drivers::aravis
