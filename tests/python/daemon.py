"""Starts the real polarigd on the embedded simulated rig in a temporary
directory for the Python client's tests (POLARIGD names the binary)."""

import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time

POLARIGD = os.environ.get("POLARIGD", "")
SOURCE_DIR = os.environ.get("POLARIG_SOURCE_DIR",
                            os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))


def sim_rig_config(path: str, tcp: str | None = None) -> str:
    """Writes the simulated rig's config (config/rig.sim.json, the embedded
    rig's source) to `path` with deadlines for a loaded machine: these tests
    are about the client, and a sim camera that renders late on a busy 2-core
    box would otherwise fail a take now and then. `tcp` adds server.tcp."""
    with open(os.path.join(SOURCE_DIR, "config", "rig.sim.json")) as f:
        rig = json.load(f)
    seq = rig.setdefault("sequencer", {})
    seq["frame_timeout_ms"] = 2000
    seq["max_retries"] = 10
    seq["max_shot_slip_ms"] = 0
    if tcp:
        rig.setdefault("server", {})["tcp"] = tcp
    with open(path, "w") as f:
        json.dump(rig, f)
    return path


def free_port() -> int:
    """A loopback TCP port nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Daemon:
    def __init__(self, extra_args=(), tokens=None, tcp=None):
        if not POLARIGD or not os.access(POLARIGD, os.X_OK):
            raise RuntimeError(f"POLARIGD={POLARIGD!r} is not an executable polarigd")
        self.dir = tempfile.mkdtemp(prefix="polarig-pytest.")
        self.socket = os.path.join(self.dir, "polarigd.sock")
        self.storage = os.path.join(self.dir, "data")
        self.log_path = os.path.join(self.dir, "polarigd.log")
        self.tokens_file = None
        config = sim_rig_config(os.path.join(self.dir, "rig.json"), tcp)
        args = [POLARIGD, "--config", config, "--socket", self.socket, "--storage", self.storage,
                "--log-level", "debug"]
        if tokens:
            self.tokens_file = os.path.join(self.dir, "tokens")
            fd = os.open(self.tokens_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                for role, token in tokens:
                    f.write(f"{role} {token}\n")
            args += ["--tokens", self.tokens_file]
        args += list(extra_args)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"polarigd exited ({self.proc.returncode}) during start-up:\n{self.log()}")
            if os.path.exists(self.socket):
                with socket.socket(socket.AF_UNIX) as s:
                    try:
                        s.connect(self.socket)
                        return
                    except OSError:
                        pass
            time.sleep(0.025)
        self.stop()
        raise RuntimeError(f"polarigd did not open {self.socket} within 30 s:\n{self.log()}")

    def wait_tcp(self, port: int, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                return
            except OSError:
                time.sleep(0.025)
        raise RuntimeError(f"nothing listens on 127.0.0.1:{port} after {timeout} s:\n{self.log()}")

    def log(self) -> str:
        try:
            with open(self.log_path, errors="replace") as f:
                return f.read()[-4000:]
        except OSError:
            return ""

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._log.close()
        return self.proc.returncode

    def cleanup(self) -> None:
        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)
