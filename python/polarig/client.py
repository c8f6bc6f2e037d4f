"""polarigd client: the Unix socket, TCP and WebSocket transports behind one
`Client` (call any method, iterate events, capture and queue helpers).

Thread-safe: any thread may call; one reader thread per connection matches
answers to calls by id and buffers events (bounded; overflow drops the
oldest and is counted in `Client.events_dropped`).
"""

from __future__ import annotations

import collections
import json
import os
import socket
import threading
import time
import urllib.parse
from typing import Any, Callable, Iterable, Iterator

from . import errors
from .errors import ConnectionClosed, PolarigError, Timeout
from .websocket import WebSocket, WebSocketClosed, WebSocketError

DEFAULT_TIMEOUT = 30.0
DEFAULT_EVENT_BUFFER = 10000
TAKE_END_EVENTS = ("take.completed", "take.failed", "take.aborted", "take.interrupted")
QUEUE_END_REASONS = ("finished", "stopped", "take_failed", "aborted", "no_session", "start_failed")

# Methods that take no lock_key (PROTOCOL.md "lock"; they are open to all).
_NO_LOCK_KEY = ("events.", "lock.", "auth.")


def default_socket_path() -> str:
    """The daemon's socket as PROTOCOL.md resolves it for a client:
    $POLARIG_SOCKET, $XDG_RUNTIME_DIR/polarig/polarigd.sock, /run/polarig/polarigd.sock."""
    if os.environ.get("POLARIG_SOCKET"):
        return os.environ["POLARIG_SOCKET"]
    if os.environ.get("XDG_RUNTIME_DIR"):
        return os.path.join(os.environ["XDG_RUNTIME_DIR"], "polarig", "polarigd.sock")
    return "/run/polarig/polarigd.sock"


def read_token_file(path: str) -> str:
    """The token in `path`: its first line that is neither empty nor a '#'
    comment, either the token alone or `<role> <token>` as in polarigd's
    tokens file (the last word is the token)."""
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if line and not line.startswith("#"):
                return line.split()[-1]
    raise PolarigError(f"token file {path} holds no token (no line that is not empty or a # comment)")


# --- transports: send(text), recv() -> text, close() -------------------------

class _LineTransport:
    """Newline-delimited JSON over a stream socket (Unix or TCP)."""

    def __init__(self, sock: socket.socket):
        self._sock = sock
        self._buf = bytearray()
        self._send_lock = threading.Lock()

    def send(self, text: str) -> None:
        data = text.encode("utf-8") + b"\n"
        with self._send_lock:
            self._sock.sendall(data)

    def recv(self) -> str:
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                line = bytes(self._buf[:i])
                del self._buf[:i + 1]
                return line.decode("utf-8", "replace")
            chunk = self._sock.recv(1 << 20)
            if not chunk:
                raise ConnectionClosed("polarigd closed the connection")
            self._buf += chunk

    def close(self) -> None:
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def abort(self) -> None:
        self._sock.close()


class _WebSocketTransport:
    """One JSON-RPC message per WebSocket text frame."""

    def __init__(self, ws: WebSocket):
        self._ws = ws

    def send(self, text: str) -> None:
        self._ws.send_text(text)

    def recv(self) -> str:
        while True:
            try:
                msg = self._ws.recv()
            except WebSocketClosed as e:
                raise ConnectionClosed(str(e)) from e
            except WebSocketError as e:
                raise ConnectionClosed(f"WebSocket protocol error: {e}") from e
            if isinstance(msg, str):
                return msg
            # A binary message is not part of the protocol; decode it anyway.
            return msg.decode("utf-8", "replace")

    def close(self) -> None:
        # The reader thread is in recv(): it receives the server's answering
        # close frame and ends; only the frame is sent from here.
        try:
            self._ws.start_close()
        except OSError:
            pass

    def abort(self) -> None:
        self._ws.abort()


# --- the client ---------------------------------------------------------------

class _Pending:
    __slots__ = ("done", "result", "error")

    def __init__(self):
        self.done = threading.Event()
        self.result = None
        self.error: PolarigError | None = None


class Client:
    """A connection to polarigd. Use `connect()` to make one."""

    def __init__(self, transport, description: str, event_buffer: int = DEFAULT_EVENT_BUFFER):
        self._transport = transport
        self.description = description
        self._lock = threading.Lock()
        self._next_id = 1
        self._pending: dict[int, _Pending] = {}
        self._events: collections.deque = collections.deque()
        self._event_buffer = max(1, event_buffer)
        self._events_cond = threading.Condition()
        self._closed: PolarigError | None = None
        self._fatal: PolarigError | None = None  # an id-null error sent before a close
        self.events_dropped = 0  # events this client's own buffer dropped
        self.server_events_dropped = 0  # sum of the daemon's events.dropped notices
        self.unparsable_messages = 0
        self.lock_key: str | None = None
        self.role: str | None = None
        self._reader = threading.Thread(target=self._read_loop, name="polarig-reader", daemon=True)
        self._reader.start()

    # --- plumbing --------------------------------------------------------

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<polarig.Client {self.description}{' closed' if self._closed else ''}>"

    @property
    def closed(self) -> bool:
        return self._closed is not None

    def close(self, timeout: float = 2.0) -> None:
        """Closes the connection (the WebSocket close handshake, waiting at
        most `timeout` seconds for it); pending calls fail with ConnectionClosed."""
        try:
            self._transport.close()
        except OSError:
            pass
        self._reader.join(timeout=timeout)
        self._transport.abort()
        self._reader.join(timeout=timeout)
        self._mark_closed(ConnectionClosed(f"connection to {self.description} closed by the client"))

    def _mark_closed(self, err: PolarigError) -> None:
        with self._lock:
            if self._closed is None:
                self._closed = self._fatal or err
            pending, self._pending = self._pending, {}
        for p in pending.values():
            p.error = self._closed
            p.done.set()
        with self._events_cond:
            self._events_cond.notify_all()

    def _read_loop(self) -> None:
        try:
            while True:
                text = self._transport.recv()
                if not text.strip():
                    continue
                try:
                    msg = json.loads(text)
                except ValueError:
                    self.unparsable_messages += 1
                    continue
                for item in msg if isinstance(msg, list) else [msg]:
                    if isinstance(item, dict):
                        self._dispatch(item)
        except ConnectionClosed as e:
            self._mark_closed(ConnectionClosed(f"{e} ({self.description})"))
        except OSError as e:
            self._mark_closed(ConnectionClosed(f"connection to {self.description} failed: {e}"))

    def _dispatch(self, msg: dict) -> None:
        if msg.get("method") == "event" and "id" not in msg:
            event = msg.get("params") or {}
            if event.get("type") == "events.dropped":
                self.server_events_dropped += int(event.get("count") or 0)
            with self._events_cond:
                if len(self._events) >= self._event_buffer:
                    self._events.popleft()
                    self.events_dropped += 1
                self._events.append(event)
                self._events_cond.notify_all()
            return
        if "id" not in msg:
            return
        rid = msg["id"]
        if rid is None:
            # Answers with id null are about the connection (message_too_large,
            # too_many_connections, a line that was not JSON): keep the first,
            # pending calls get it if the daemon then closes.
            if "error" in msg and self._fatal is None:
                self._fatal = errors.from_response(msg["error"])
            return
        with self._lock:
            p = self._pending.pop(rid, None)
        if p is None:
            return  # a call that timed out on our side
        if "error" in msg and isinstance(msg["error"], dict):
            p.error = msg["error"]
        else:
            p.result = msg.get("result")
        p.done.set()

    # --- calls ------------------------------------------------------------

    def call(self, method: str, params: dict | None = None, *, timeout: float | None = DEFAULT_TIMEOUT,
             **kwargs: Any) -> Any:
        """Calls `method` with named params (a dict and/or keyword arguments)
        and returns its result; raises the PolarigError subclass of the error
        code, or Timeout when no answer came within `timeout` seconds."""
        body = dict(params or {})
        body.update(kwargs)
        if self.lock_key and "lock_key" not in body and not method.startswith(_NO_LOCK_KEY):
            body["lock_key"] = self.lock_key
        p = _Pending()
        with self._lock:
            if self._closed is not None:
                raise self._closed
            rid = self._next_id
            self._next_id += 1
            self._pending[rid] = p
        request = {"jsonrpc": "2.0", "id": rid, "method": method, "params": body}
        try:
            self._transport.send(json.dumps(request, separators=(",", ":")))
        except (OSError, WebSocketError) as e:
            with self._lock:
                self._pending.pop(rid, None)
            raise ConnectionClosed(f"could not send {method} to {self.description}: {e}", method=method) from e
        if not p.done.wait(timeout):
            with self._lock:
                self._pending.pop(rid, None)
            raise Timeout(f"no answer to {method} within {timeout} s from {self.description}", method=method)
        if p.error is not None:
            if isinstance(p.error, PolarigError):
                raise p.error
            raise errors.from_response(p.error, method=method)
        return p.result

    def login(self, token: str, timeout: float = DEFAULT_TIMEOUT) -> dict:
        """auth.login: the first call on TCP and WebSocket connections."""
        result = self.call("auth.login", {"token": token}, timeout=timeout)
        if isinstance(result, dict):
            self.role = result.get("role")
        return result

    def info(self) -> dict:
        return self.call("rig.info")

    def status(self) -> dict:
        return self.call("rig.status")

    def acquire_lock(self, owner: str) -> str:
        """lock.acquire; afterwards every call carries the key."""
        self.lock_key = self.call("lock.acquire", owner=owner)["lock_key"]
        return self.lock_key

    def release_lock(self) -> None:
        if self.lock_key:
            key, self.lock_key = self.lock_key, None
            self.call("lock.release", lock_key=key)

    # --- events -----------------------------------------------------------

    def subscribe(self, topics: Iterable[str] | None = None) -> list[str]:
        """events.subscribe; `topics` are type prefixes (None: every event)."""
        params = {} if topics is None else {"topics": list(topics)}
        return self.call("events.subscribe", params)["subscribed"]

    def history(self, after_seq: int | None = None, limit: int | None = None,
                topics: Iterable[str] | None = None) -> dict:
        """events.history: the daemon's recent events (its last 1000), oldest
        first, those after `after_seq` matching `topics`; the answer also
        has last_seq, oldest_seq, truncated and run_id (docs/protocol.md)."""
        params: dict = {}
        if after_seq is not None:
            params["after_seq"] = after_seq
        if limit is not None:
            params["limit"] = limit
        if topics is not None:
            params["topics"] = list(topics)
        return self.call("events.history", params)

    def next_event(self, timeout: float | None = DEFAULT_TIMEOUT) -> dict:
        """The oldest buffered event (consumed), waiting up to `timeout`
        seconds (None: as long as the connection lives)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._events_cond:
            while not self._events:
                if self._closed is not None:
                    raise self._closed
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise Timeout(f"no event within {timeout} s from {self.description}")
                self._events_cond.wait(left)
            return self._events.popleft()

    def events(self, timeout: float | None = 300.0) -> Iterator[dict]:
        """Iterates events as they come; each one waits up to `timeout`
        seconds (Timeout then; None waits as long as the connection lives).
        Ends when the connection closes."""
        while True:
            try:
                yield self.next_event(timeout)
            except ConnectionClosed:
                return

    def wait_for(self, event_type: str | Iterable[str], predicate: Callable[[dict], bool] | None = None,
                 timeout: float = DEFAULT_TIMEOUT) -> dict:
        """Consumes events until one of `event_type` (a type or several) for
        which `predicate` holds, and returns it; events before it are
        consumed too. Buffered events count, so subscribe, then act, then
        wait: nothing that came in between is missed."""
        types = (event_type,) if isinstance(event_type, str) else tuple(event_type)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise Timeout(f"no {' or '.join(types)} event within {timeout} s from {self.description}")
            try:
                event = self.next_event(left)
            except Timeout:
                raise Timeout(f"no {' or '.join(types)} event within {timeout} s from {self.description}")
            if event.get("type") in types and (predicate is None or predicate(event)):
                return event

    # --- helpers ----------------------------------------------------------

    def capture(self, expression: str, protocol: str | None = None, wait: bool = True,
                timeout: float = 600.0, qc: bool = False) -> dict:
        """capture.start; with `wait`, returns capture.wait's answer once the
        take has ended (`timeout` seconds at most). With `qc`, also waits
        (within the same deadline) until the take's QC verdict is final."""
        params = {"expression": expression}
        if protocol is not None:
            params["protocol"] = protocol
        started = self.call("capture.start", params)
        if not wait:
            return started
        deadline = time.monotonic() + timeout
        take_id = started["take_id"]
        while True:
            left = max(0.0, deadline - time.monotonic())
            try:
                result = self.call("capture.wait", {"take_id": take_id, "timeout_s": left}, timeout=left + 10)
            except errors.StateError as e:
                if e.reason == "timeout":
                    raise Timeout(f"take {take_id} did not end within {timeout} s", method="capture.wait") from e
                raise
            verdict = result.get("qc")
            if not qc or not isinstance(verdict, dict) or verdict.get("state") != "pending":
                return result
            if time.monotonic() >= deadline:
                raise Timeout(f"take {take_id} ended but its QC verdict was still pending after {timeout} s",
                              method="capture.wait")
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))

    def queue(self, items: Iterable[str | dict], start: bool = True, wait: bool = False,
              position: str | int | None = None, on_hold: Callable[[dict], bool] | None = None,
              timeout: float = 3600.0) -> dict:
        """queue.add of `items` (expression names or item dicts with
        expression, protocol, hold, prompt), then queue.start if `start`.

        With `wait`, follows the queue until it finishes or stops (`timeout`
        seconds at most) and returns {items, takes: [take.* events],
        end: the final queue.changed event}. At each hold, `on_hold(event)` is
        called with the queue.holding event; if it returns true the client
        sends queue.continue (no `on_hold`: it waits for another client to)."""
        body: dict[str, Any] = {"items": [{"expression": i} if isinstance(i, str) else dict(i) for i in items]}
        if position is not None:
            body["position"] = position
        if wait:
            if not start:
                raise ValueError("queue(wait=True) needs start=True: a queue nobody starts never ends")
            self.subscribe(["queue.", "take."])
        added = self.call("queue.add", body)
        if not start:
            return added
        started = self.call("queue.start")
        if not wait:
            return {"items": added["items"], "start": started}
        ours = {item["item_id"] for item in added["items"]}
        takes: list[dict] = []
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            event = self.wait_for(("queue.changed", "queue.holding") + TAKE_END_EVENTS, timeout=max(0.0, left))
            kind = event["type"]
            if kind in TAKE_END_EVENTS:
                takes.append(event)
            elif kind == "queue.holding":
                if on_hold is not None and event.get("item_id") in ours and on_hold(event):
                    self.call("queue.continue")
            elif event.get("reason") in QUEUE_END_REASONS:
                return {"items": added["items"], "takes": takes, "end": event}


# --- connecting ----------------------------------------------------------------

def connect(url: str | None = None, token: str | None = None, token_file: str | None = None,
            timeout: float = 10.0, event_buffer: int = DEFAULT_EVENT_BUFFER) -> Client:
    """Opens a connection.

    `url`: None (the default Unix socket), a path, `unix:///path`,
    `tcp://host:port`, or `ws://host:port[/rpc]`. On TCP and WebSocket the
    token (given, or read from `token_file`) is sent with auth.login before
    anything else; a wrong one raises Unauthorized (reason bad_token)."""
    if token is None and token_file is not None:
        token = read_token_file(token_file)
    if url is None:
        url = default_socket_path()
    if url.startswith("/") or url.startswith("./") or "://" not in url:
        url = "unix://" + os.path.abspath(url)
    parsed = urllib.parse.urlsplit(url)
    scheme = parsed.scheme
    if scheme == "unix":
        path = urllib.parse.unquote(parsed.netloc + parsed.path)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(timeout)
        try:
            sock.connect(path)
        except OSError as e:
            sock.close()
            raise ConnectionClosed(f"cannot connect to polarigd's socket {path}: {e.strerror or e}") from e
        sock.settimeout(None)
        client = Client(_LineTransport(sock), f"unix:{path}", event_buffer)
    elif scheme in ("tcp", "ws"):
        host = parsed.hostname
        port = parsed.port
        if not host or not port:
            raise PolarigError(f"{url}: a {scheme} address needs a host and a port ({scheme}://HOST:PORT)")
        try:
            if scheme == "tcp":
                sock = socket.create_connection((host, port), timeout=timeout)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.settimeout(None)
                transport = _LineTransport(sock)
            else:
                transport = _WebSocketTransport(WebSocket.connect(host, port, parsed.path or "/rpc",
                                                                  timeout=timeout))
        except WebSocketError as e:
            raise ConnectionClosed(f"cannot open a WebSocket to {url}: {e}") from e
        except OSError as e:
            raise ConnectionClosed(f"cannot connect to {url}: {e.strerror or e}") from e
        client = Client(transport, url, event_buffer)
    elif scheme == "wss":
        raise PolarigError("wss:// is not supported: polarigd's HTTP listener has no TLS; "
                           "use ws:// on a trusted network or an SSH tunnel")
    else:
        raise PolarigError(f"{url}: unknown scheme {scheme!r} (use unix://, tcp:// or ws://)")
    if token is not None and scheme != "unix":
        try:
            client.login(token, timeout=timeout)
        except BaseException:
            client.close()
            raise
    return client
