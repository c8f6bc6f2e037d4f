"""A small RFC 6455 WebSocket client, standard library only.

Just what polarigd's `/rpc` endpoint needs: the HTTP/1.1 upgrade, masked
client frames, text and binary messages (fragmented ones reassembled),
ping answered with pong, and the close handshake. Not thread-safe for
concurrent receivers: one thread receives, any thread may send (sends are
serialised by a lock, so a pong never interleaves with a message).
"""

from __future__ import annotations

import base64
import hashlib
import os
import socket
import struct
import threading

_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"

OP_CONTINUATION = 0x0
OP_TEXT = 0x1
OP_BINARY = 0x2
OP_CLOSE = 0x8
OP_PING = 0x9
OP_PONG = 0xA

# Bounds what one message may make us buffer; polarigd's own limit is 1 MiB
# per request, and its answers (a session manifest) stay far below this.
DEFAULT_MAX_MESSAGE = 64 * 1024 * 1024
_MAX_HANDSHAKE = 64 * 1024


class WebSocketError(Exception):
    """The peer broke the protocol, refused the upgrade, or closed."""

    def __init__(self, message: str, status: int | None = None, close_code: int | None = None):
        super().__init__(message)
        self.status = status  # HTTP status of a refused upgrade
        self.close_code = close_code  # close code the peer sent, if any


class WebSocketClosed(WebSocketError):
    """The connection is closed (close handshake done, or the socket ended)."""


def accept_key(key: str) -> str:
    """The Sec-WebSocket-Accept value the server must answer for `key`."""
    digest = hashlib.sha1((key + _GUID).encode("ascii")).digest()
    return base64.b64encode(digest).decode("ascii")


def mask_payload(mask: bytes, data: bytes) -> bytes:
    """XORs `data` with the 4-byte `mask` (RFC 6455 5.3); its own inverse."""
    if not data:
        return b""
    # int.from_bytes over the whole payload is much faster than a byte loop.
    repeated = (mask * (len(data) // 4 + 1))[: len(data)]
    n = int.from_bytes(data, "little") ^ int.from_bytes(repeated, "little")
    return n.to_bytes(len(data), "little")


def encode_frame(opcode: int, payload: bytes, fin: bool = True, mask: bytes | None = None) -> bytes:
    """One frame; client frames are masked (a random mask unless given)."""
    if mask is None:
        mask = os.urandom(4)
    head = bytearray([(0x80 if fin else 0) | opcode])
    n = len(payload)
    if n < 126:
        head.append(0x80 | n)
    elif n < 1 << 16:
        head.append(0x80 | 126)
        head += struct.pack("!H", n)
    else:
        head.append(0x80 | 127)
        head += struct.pack("!Q", n)
    return bytes(head) + mask + mask_payload(mask, payload)


class WebSocket:
    """A client connection. `recv()` returns one whole message (str for text,
    bytes for binary) and answers pings on the way."""

    def __init__(self, sock: socket.socket, leftover: bytes = b"", max_message: int = DEFAULT_MAX_MESSAGE):
        self._sock = sock
        self._buf = bytearray(leftover)
        self._send_lock = threading.Lock()
        self._max_message = max_message
        self._close_sent = False
        self.closed = False
        self.close_code: int | None = None
        self.close_reason = ""
        self.pings_answered = 0

    # --- opening -----------------------------------------------------------

    @classmethod
    def connect(cls, host: str, port: int, path: str = "/", headers: dict[str, str] | None = None,
                timeout: float = 10.0, max_message: int = DEFAULT_MAX_MESSAGE) -> "WebSocket":
        """TCP connect and upgrade; raises WebSocketError naming what failed."""
        sock = socket.create_connection((host, port), timeout=timeout)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            key = base64.b64encode(os.urandom(16)).decode("ascii")
            host_header = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
            lines = [
                f"GET {path} HTTP/1.1",
                f"Host: {host_header}",
                "Upgrade: websocket",
                "Connection: Upgrade",
                f"Sec-WebSocket-Key: {key}",
                "Sec-WebSocket-Version: 13",
            ]
            for name, value in (headers or {}).items():
                lines.append(f"{name}: {value}")
            sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
            raw = bytearray()
            while b"\r\n\r\n" not in raw:
                if len(raw) > _MAX_HANDSHAKE:
                    raise WebSocketError("the server's upgrade answer has no end of headers within 64 KiB")
                chunk = sock.recv(4096)
                if not chunk:
                    raise WebSocketError("the server closed the connection during the WebSocket upgrade")
                raw += chunk
            head, _, leftover = bytes(raw).partition(b"\r\n\r\n")
            status_line, *header_lines = head.decode("latin-1").split("\r\n")
            parts = status_line.split(" ", 2)
            status = int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else None
            if status != 101:
                raise WebSocketError(f"the server refused the WebSocket upgrade of {path}: {status_line}",
                                     status=status)
            got = {}
            for line in header_lines:
                name, _, value = line.partition(":")
                got[name.strip().lower()] = value.strip()
            if got.get("sec-websocket-accept") != accept_key(key):
                raise WebSocketError("the server's Sec-WebSocket-Accept does not match the key sent")
            if got.get("upgrade", "").lower() != "websocket":
                raise WebSocketError("the server's 101 answer lacks 'Upgrade: websocket'")
            sock.settimeout(None)
            return cls(sock, leftover, max_message)
        except BaseException:
            sock.close()
            raise

    # --- sending -----------------------------------------------------------

    def _send_frame(self, opcode: int, payload: bytes, fin: bool = True) -> None:
        frame = encode_frame(opcode, payload, fin)
        with self._send_lock:
            if self._close_sent and opcode != OP_CLOSE:
                raise WebSocketClosed("the WebSocket is closing; nothing more can be sent")
            self._sock.sendall(frame)

    def send_text(self, text: str) -> None:
        self._send_frame(OP_TEXT, text.encode("utf-8"))

    def send_binary(self, data: bytes) -> None:
        self._send_frame(OP_BINARY, data)

    def send_fragmented(self, opcode: int, data: bytes, fragment_size: int) -> None:
        """One message in several frames (for tests of a server's reassembly)."""
        chunks = [data[i:i + fragment_size] for i in range(0, len(data), fragment_size)] or [b""]
        frames = b"".join(encode_frame(opcode if i == 0 else OP_CONTINUATION, c, i == len(chunks) - 1)
                          for i, c in enumerate(chunks))
        with self._send_lock:
            self._sock.sendall(frames)

    def ping(self, payload: bytes = b"") -> None:
        self._send_frame(OP_PING, payload)

    def close(self, code: int = 1000, reason: str = "", timeout: float = 2.0) -> None:
        """Starts (or completes) the close handshake, then closes the socket.
        Waits at most `timeout` for the server's close frame."""
        if self.closed:
            return
        try:
            if not self._close_sent:
                self._send_close(code, reason)
            self._sock.settimeout(timeout)
            try:
                while not self.closed:
                    self.recv()
            except (WebSocketError, OSError):
                pass
        finally:
            self._finish()

    def start_close(self, code: int = 1000, reason: str = "") -> None:
        """Sends the close frame only, for when another thread is receiving:
        its recv() then sees the server's close frame and ends."""
        if not self.closed and not self._close_sent:
            self._send_close(code, reason)

    def abort(self) -> None:
        """Closes the socket now, handshake done or not."""
        if not self.closed:
            self._finish()

    def _send_close(self, code: int | None, reason: str = "") -> None:
        payload = b"" if code is None else struct.pack("!H", code) + reason.encode("utf-8")[:123]
        try:
            self._send_frame(OP_CLOSE, payload)
        except OSError:
            pass
        self._close_sent = True

    def _finish(self) -> None:
        self.closed = True
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()

    # --- receiving ---------------------------------------------------------

    def _read_exact(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self._sock.recv(max(65536, n - len(self._buf)))
            if not chunk:
                self._finish()
                raise WebSocketClosed("the server closed the connection without a close frame")
            self._buf += chunk
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def _read_frame(self) -> tuple[bool, int, bytes]:
        b0, b1 = self._read_exact(2)
        if b0 & 0x70:
            self._fail(1002, "a frame has reserved bits set (no extension was negotiated)")
        fin, opcode = bool(b0 & 0x80), b0 & 0x0F
        masked, n = bool(b1 & 0x80), b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack("!H", self._read_exact(2))
        elif n == 127:
            (n,) = struct.unpack("!Q", self._read_exact(8))
        if opcode >= 0x8 and (n > 125 or not fin):
            self._fail(1002, "a control frame is fragmented or longer than 125 bytes")
        if n > self._max_message:
            self._fail(1009, f"a frame of {n} bytes is over the {self._max_message}-byte limit")
        mask = self._read_exact(4) if masked else None
        payload = self._read_exact(n)
        if mask:  # servers must not mask; tolerated, since unmasking is exact
            payload = mask_payload(mask, payload)
        return fin, opcode, payload

    def _fail(self, code: int, why: str):
        self._send_close(code, why[:100])
        self._finish()
        raise WebSocketError(why, close_code=code)

    def recv(self) -> str | bytes:
        """The next whole message. Raises WebSocketClosed once the peer closed
        (after answering its close frame)."""
        if self.closed:
            raise WebSocketClosed("the WebSocket is closed")
        message_op = None
        parts: list[bytes] = []
        size = 0
        while True:
            fin, opcode, payload = self._read_frame()
            if opcode == OP_PING:
                try:
                    self._send_frame(OP_PONG, payload)
                    self.pings_answered += 1
                except (OSError, WebSocketClosed):
                    pass
                continue
            if opcode == OP_PONG:
                continue
            if opcode == OP_CLOSE:
                if len(payload) >= 2:
                    (self.close_code,) = struct.unpack("!H", payload[:2])
                    self.close_reason = payload[2:].decode("utf-8", "replace")
                if not self._close_sent:
                    self._send_close(self.close_code if self.close_code is not None else None)
                self._finish()
                raise WebSocketClosed(
                    f"the server closed the WebSocket (code {self.close_code}"
                    + (f": {self.close_reason})" if self.close_reason else ")"),
                    close_code=self.close_code)
            if opcode in (OP_TEXT, OP_BINARY):
                if message_op is not None:
                    self._fail(1002, "a new message began before the fragmented one ended")
                message_op = opcode
            elif opcode == OP_CONTINUATION:
                if message_op is None:
                    self._fail(1002, "a continuation frame came without a message to continue")
            else:
                self._fail(1002, f"unknown opcode {opcode:#x}")
            parts.append(payload)
            size += len(payload)
            if size > self._max_message:
                self._fail(1009, f"a message of more than {self._max_message} bytes")
            if fin:
                data = b"".join(parts)
                if message_op == OP_TEXT:
                    try:
                        return data.decode("utf-8")
                    except UnicodeDecodeError:
                        self._fail(1007, "a text message is not valid UTF-8")
                return data
