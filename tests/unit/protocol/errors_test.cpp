// The one table from ErrorCode to JSON-RPC codes, and the error object shape.
#include <gtest/gtest.h>

#include "polarig/protocol/server.h"

namespace polarig::protocol {
namespace {

TEST(RpcCode, MatchesProtocolTable) {
  EXPECT_EQ(rpcCode(ErrorCode::InvalidParams), -32602);
  EXPECT_EQ(rpcCode(ErrorCode::NotAllowed), -32001);
  EXPECT_EQ(rpcCode(ErrorCode::DeviceFault), -32002);
  EXPECT_EQ(rpcCode(ErrorCode::NotFound), -32003);
  EXPECT_EQ(rpcCode(ErrorCode::Locked), -32004);
  EXPECT_EQ(rpcCode(ErrorCode::Unauthorized), -32005);
  EXPECT_EQ(rpcCode(ErrorCode::Storage), -32006);
  EXPECT_EQ(rpcCode(ErrorCode::Internal), -32603);
}

TEST(ToRpcError, CarriesReasonFieldAndDevice) {
  auto p = toRpcError(paramError("subject", "invalid_name", "Subject must be 1 to 64 characters."));
  EXPECT_EQ(p["code"], -32602);
  EXPECT_EQ(p["message"], "Subject must be 1 to 64 characters.");
  EXPECT_EQ(p["data"]["reason"], "invalid_name");
  EXPECT_EQ(p["data"]["field"], "subject");
  EXPECT_FALSE(p["data"].contains("device"));

  auto d = toRpcError(deviceError("cam0", "timeout", "Camera cam0 did not answer."));
  EXPECT_EQ(d["code"], -32002);
  EXPECT_EQ(d["data"]["device"], "cam0");
  EXPECT_EQ(d["data"]["reason"], "timeout");
  EXPECT_FALSE(d["data"].contains("field"));
}

TEST(ToRpcError, FillsEmptyReasonAndMessage) {
  Error e;
  e.code = ErrorCode::Locked;
  auto j = toRpcError(e);
  EXPECT_EQ(j["code"], -32004);
  EXPECT_EQ(j["data"]["reason"], "locked");
  EXPECT_FALSE(j["message"].get<std::string>().empty());
}

}  // namespace
}  // namespace polarig::protocol
