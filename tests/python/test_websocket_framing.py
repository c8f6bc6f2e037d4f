"""The client's RFC 6455 framing against a scripted server on loopback: the
upgrade and its accept key, masked client frames, 7/16/64-bit lengths,
fragmented messages with a ping in between, pong, the close handshake, and
a refused upgrade. (polarigd's own /rpc is covered by test_client_net.py.)"""

import base64
import hashlib
import json
import os
import socket
import struct
import sys
import threading
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import polarig  # noqa: E402
from polarig import websocket as ws  # noqa: E402

GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


def server_frame(opcode, payload, fin=True):
    """An unmasked server frame, written independently of the client code."""
    head = bytes([(0x80 if fin else 0) | opcode])
    n = len(payload)
    if n < 126:
        head += bytes([n])
    elif n < 65536:
        head += bytes([126]) + struct.pack("!H", n)
    else:
        head += bytes([127]) + struct.pack("!Q", n)
    return head + payload


class ScriptedServer:
    """Accepts one connection, does the upgrade, then runs `script(conn)`."""

    def __init__(self, script, status_line="HTTP/1.1 101 Switching Protocols", bad_accept=False):
        self.listener = socket.socket()
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(1)
        self.port = self.listener.getsockname()[1]
        self.script, self.status_line, self.bad_accept = script, status_line, bad_accept
        self.received = []  # (fin, opcode, masked, payload) of every client frame
        self.request = b""
        self.error = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        try:
            conn, _ = self.listener.accept()
            conn.settimeout(10)
            self.conn = conn
            self.buf = b""
            while b"\r\n\r\n" not in self.buf:
                self.buf += conn.recv(4096)
            self.request, _, self.buf = self.buf.partition(b"\r\n\r\n")
            key = [ln.split(b":", 1)[1].strip() for ln in self.request.split(b"\r\n")
                   if ln.lower().startswith(b"sec-websocket-key:")][0].decode()
            accept = base64.b64encode(hashlib.sha1((key + GUID).encode()).digest()).decode()
            if self.bad_accept:
                accept = "x" + accept[1:]
            conn.sendall((f"{self.status_line}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                          f"Sec-WebSocket-Accept: {accept}\r\n\r\n").encode())
            if self.status_line.split()[1] == "101":
                self.script(self)
            conn.close()
        except Exception as e:  # reported by the test
            self.error = e

    def read(self, n):
        while len(self.buf) < n:
            chunk = self.conn.recv(65536)
            if not chunk:
                raise EOFError("client closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def read_frame(self):
        b0, b1 = self.read(2)
        n = b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack("!H", self.read(2))
        elif n == 127:
            (n,) = struct.unpack("!Q", self.read(8))
        masked = bool(b1 & 0x80)
        mask = self.read(4) if masked else b"\0\0\0\0"
        data = bytes(b ^ mask[i % 4] for i, b in enumerate(self.read(n)))
        frame = (bool(b0 & 0x80), b0 & 0x0F, masked, data)
        self.received.append(frame)
        return frame

    def send(self, data):
        self.conn.sendall(data)

    def join(self):
        self.thread.join(timeout=10)
        self.listener.close()


class Framing(unittest.TestCase):
    def test_accept_key_matches_rfc_example(self):
        # RFC 6455 section 1.3's worked example.
        self.assertEqual(ws.accept_key("dGhlIHNhbXBsZSBub25jZQ=="), "s3pPLMBiTxaQ9kYGzzhZRbK+xOo=")

    def test_client_frames_are_masked_at_every_length(self):
        for n in (0, 5, 125, 126, 65535, 65536, 70000):
            payload = os.urandom(n)
            frame = ws.encode_frame(ws.OP_BINARY, payload)
            self.assertTrue(frame[1] & 0x80, "mask bit")
            ln = frame[1] & 0x7F
            offset = 2 + {126: 2, 127: 8}.get(ln, 0)
            got_n = ln if ln < 126 else struct.unpack("!H" if ln == 126 else "!Q", frame[2:offset])[0]
            self.assertEqual(got_n, n)
            mask = frame[offset:offset + 4]
            body = frame[offset + 4:]
            self.assertEqual(bytes(b ^ mask[i % 4] for i, b in enumerate(body)), payload)
            if n >= 16:
                self.assertNotEqual(body, payload, "payload must not travel unmasked")

    def test_fragments_ping_pong_and_close(self):
        big = ("x" * 70000).encode()

        def script(srv):
            fin, op, masked, data = srv.read_frame()
            assert (fin, op, masked, data) == (True, ws.OP_TEXT, True, b"hello"), (fin, op, masked, data)
            # A text message in three fragments with a ping between them.
            srv.send(server_frame(ws.OP_TEXT, b"frag", fin=False))
            srv.send(server_frame(ws.OP_PING, b"are you there"))
            srv.send(server_frame(ws.OP_CONTINUATION, "mented \u00e9".encode(), fin=False))
            srv.send(server_frame(ws.OP_CONTINUATION, b" message", fin=True))
            fin, op, masked, data = srv.read_frame()
            assert (op, masked, data) == (ws.OP_PONG, True, b"are you there"), (op, data)
            srv.send(server_frame(ws.OP_BINARY, big))  # 64-bit length
            srv.send(server_frame(ws.OP_CLOSE, struct.pack("!H", 1001) + b"going away"))
            fin, op, masked, data = srv.read_frame()
            assert op == ws.OP_CLOSE and data[:2] == struct.pack("!H", 1001), (op, data)

        srv = ScriptedServer(script)
        c = ws.WebSocket.connect("127.0.0.1", srv.port, "/rpc", headers={"X-Test": "1"})
        c.send_text("hello")
        self.assertEqual(c.recv(), "fragmented \u00e9 message")
        self.assertEqual(c.pings_answered, 1)
        self.assertEqual(c.recv(), big)
        with self.assertRaises(ws.WebSocketClosed) as cm:
            c.recv()
        self.assertEqual(cm.exception.close_code, 1001)
        self.assertEqual(c.close_reason, "going away")
        srv.join()
        self.assertIsNone(srv.error)
        self.assertIn(b"GET /rpc HTTP/1.1", srv.request)
        self.assertIn(b"Sec-WebSocket-Version: 13", srv.request)
        self.assertIn(b"X-Test: 1", srv.request)

    def test_client_initiated_close(self):
        def script(srv):
            fin, op, masked, data = srv.read_frame()
            assert op == ws.OP_CLOSE and data[:2] == struct.pack("!H", 1000), (op, data)
            srv.send(server_frame(ws.OP_CLOSE, data[:2]))

        srv = ScriptedServer(script)
        c = ws.WebSocket.connect("127.0.0.1", srv.port, "/rpc")
        c.close()
        self.assertTrue(c.closed)
        srv.join()
        self.assertIsNone(srv.error)

    def test_sending_fragmented(self):
        def script(srv):
            frames = [srv.read_frame() for _ in range(3)]
            assert [(f[0], f[1]) for f in frames] == [(False, ws.OP_TEXT), (False, 0), (True, 0)], frames
            assert b"".join(f[3] for f in frames) == b"abcdefgh"

        srv = ScriptedServer(script)
        c = ws.WebSocket.connect("127.0.0.1", srv.port)
        c.send_fragmented(ws.OP_TEXT, b"abcdefgh", 3)
        srv.join()
        self.assertIsNone(srv.error)
        c.close(timeout=0.5)

    def test_protocol_violations_are_errors(self):
        def script(srv):
            srv.send(server_frame(ws.OP_CONTINUATION, b"orphan"))
            try:
                srv.read_frame()  # the client's close 1002
            except EOFError:
                pass

        srv = ScriptedServer(script)
        c = ws.WebSocket.connect("127.0.0.1", srv.port)
        with self.assertRaises(ws.WebSocketError) as cm:
            c.recv()
        self.assertEqual(cm.exception.close_code, 1002)
        srv.join()
        self.assertEqual(srv.received[-1][1], ws.OP_CLOSE)

    def test_refused_upgrade_names_the_status(self):
        srv = ScriptedServer(lambda s: None, status_line="HTTP/1.1 401 Unauthorized")
        with self.assertRaises(ws.WebSocketError) as cm:
            ws.WebSocket.connect("127.0.0.1", srv.port, "/rpc")
        self.assertEqual(cm.exception.status, 401)
        self.assertIn("401", str(cm.exception))
        srv.join()

    def test_wrong_accept_key_is_refused(self):
        srv = ScriptedServer(lambda s: None, bad_accept=True)
        with self.assertRaises(ws.WebSocketError) as cm:
            ws.WebSocket.connect("127.0.0.1", srv.port)
        self.assertIn("Sec-WebSocket-Accept", str(cm.exception))
        srv.join()

    def test_client_over_websocket_logs_in_first(self):
        def script(srv):
            _, op, _, data = srv.read_frame()
            req = json.loads(data)
            assert req["method"] == "auth.login" and req["params"] == {"token": "s3cret"}, req
            srv.send(server_frame(ws.OP_TEXT, json.dumps(
                {"jsonrpc": "2.0", "id": req["id"], "result": {"role": "viewer"}}).encode()))
            _, op, _, data = srv.read_frame()
            req = json.loads(data)
            event = {"jsonrpc": "2.0", "method": "event", "params": {"seq": 1, "type": "state.changed"}}
            # An event and a read_only error, the error in two fragments.
            srv.send(server_frame(ws.OP_TEXT, json.dumps(event).encode()))
            err = json.dumps({"jsonrpc": "2.0", "id": req["id"], "error": {
                "code": -32005, "message": "Viewers cannot change anything.", "data": {"reason": "read_only"}}})
            srv.send(server_frame(ws.OP_TEXT, err[:10].encode(), fin=False))
            srv.send(server_frame(ws.OP_CONTINUATION, err[10:].encode()))
            srv.read_frame()  # close from the client

        srv = ScriptedServer(script)
        c = polarig.connect(f"ws://127.0.0.1:{srv.port}/rpc", token="s3cret")
        self.assertEqual(c.role, "viewer")
        with self.assertRaises(polarig.Unauthorized) as cm:
            c.call("session.open", subject="x", timeout=5)
        self.assertEqual(cm.exception.reason, "read_only")
        self.assertEqual(c.next_event(timeout=5)["type"], "state.changed")
        c.close()
        srv.join()
        self.assertIsNone(srv.error)


if __name__ == "__main__":
    unittest.main(verbosity=2)
