"""The Python client against a real polarigd over TCP (server.tcp) and the
WebSocket at /rpc (server.http), with the tokens file's two roles:
auth.login first, bad_token, login_required, read_only, events and a whole
capture over the network, and the server reassembling a fragmented frame."""

import json
import os
import sys
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import polarig  # noqa: E402
from daemon import Daemon, free_port  # noqa: E402
from polarig import websocket as ws  # noqa: E402

OPERATOR = "op-5c1f0e9d8b7a6c5d4e3f2a1b0c9d8e7f"
VIEWER = "view-0a1b2c3d4e5f60718293a4b5c6d7e8f9"


class NetworkClient(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tcp_port = free_port()
        cls.http_port = free_port()
        cls.daemon = Daemon(["--http", f"127.0.0.1:{cls.http_port}"], tcp=f"127.0.0.1:{cls.tcp_port}",
                            tokens=[("operator", OPERATOR), ("viewer", VIEWER)])
        cls.daemon.wait_tcp(cls.tcp_port)
        cls.daemon.wait_tcp(cls.http_port)
        cls.ws_url = f"ws://127.0.0.1:{cls.http_port}/rpc"
        cls.tcp_url = f"tcp://127.0.0.1:{cls.tcp_port}"

    @classmethod
    def tearDownClass(cls):
        status = cls.daemon.stop()
        cls.daemon.cleanup()
        if status != 0:
            raise AssertionError(f"polarigd exited {status} on SIGTERM")

    def connect(self, url, token):
        c = polarig.connect(url, token=token)
        self.addCleanup(c.close)
        return c

    def test_roles_on_both_transports(self):
        for url in (self.ws_url, self.tcp_url):
            with self.subTest(url=url):
                op = self.connect(url, OPERATOR)
                self.assertEqual(op.role, "operator")
                self.assertEqual(op.info()["api"], 1)
                viewer = self.connect(url, VIEWER)
                self.assertEqual(viewer.role, "viewer")
                self.assertIn("state", viewer.status())
                with self.assertRaises(polarig.Unauthorized) as cm:
                    viewer.call("session.open", subject="viewer-was-here")
                self.assertEqual((cm.exception.code, cm.exception.reason), (-32005, "read_only"))
                with self.assertRaises(polarig.Unauthorized) as cm:
                    viewer.capture("smile")
                self.assertEqual(cm.exception.reason, "read_only")

    def test_bad_token_and_no_login(self):
        for url in (self.ws_url, self.tcp_url):
            with self.subTest(url=url):
                with self.assertRaises(polarig.Unauthorized) as cm:
                    polarig.connect(url, token="wrong-token")
                self.assertEqual(cm.exception.reason, "bad_token")
                anonymous = self.connect(url, None)
                with self.assertRaises(polarig.Unauthorized) as cm:
                    anonymous.call("rig.info")
                self.assertEqual(cm.exception.reason, "login_required")

    def test_token_file(self):
        path = os.path.join(self.daemon.dir, "my-token")
        with open(path, "w") as f:
            f.write("# the operator's token\nviewer " + VIEWER + "\n")
        c = polarig.connect(self.ws_url, token_file=path)
        self.addCleanup(c.close)
        self.assertEqual(c.role, "viewer")

    def test_a_whole_capture_over_the_websocket_with_a_viewer_watching(self):
        op = self.connect(self.ws_url, OPERATOR)
        viewer = self.connect(self.ws_url, VIEWER)
        viewer.subscribe(["take.", "shot."])
        try:
            op.call("session.close")
        except polarig.StateError:
            pass
        op.call("session.open", subject="pynet", operator="unittest")
        try:
            take = op.capture("smile", timeout=120)
            self.assertEqual(take["status"], "complete")
            tid = take["take_id"]
            shots = set()
            while len(shots) < 15:
                shots.add(viewer.wait_for("shot.completed", lambda e: e["take_id"] == tid, timeout=15)["shot"])
            done = viewer.wait_for("take.completed", lambda e: e["take_id"] == tid, timeout=15)
            self.assertEqual(done["path"], take["path"])
        finally:
            op.call("session.close")

    def test_large_and_fragmented_messages_reach_polarigd(self):
        sock = ws.WebSocket.connect("127.0.0.1", self.http_port, "/rpc")
        self.addCleanup(sock.close)
        login = json.dumps({"jsonrpc": "2.0", "id": 1, "method": "auth.login", "params": {"token": VIEWER}})
        sock.send_fragmented(ws.OP_TEXT, login.encode(), 7)
        self.assertEqual(json.loads(sock.recv())["result"]["role"], "viewer")
        # 200 KB in one frame (64-bit length); unknown params are ignored.
        big = json.dumps({"jsonrpc": "2.0", "id": 2, "method": "rig.status", "params": {"pad": "x" * 200000}})
        sock.send_text(big)
        self.assertIn("state", json.loads(sock.recv())["result"])
        sock.ping(b"still there?")
        sock.send_text(json.dumps({"jsonrpc": "2.0", "id": 3, "method": "rig.info"}))
        self.assertEqual(json.loads(sock.recv())["id"], 3)


if __name__ == "__main__":
    unittest.main(verbosity=2)
