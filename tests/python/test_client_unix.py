"""The Python client against a real polarigd on the simulated rig (daemon.py), over the
Unix socket: calls, errors as exceptions, events, the capture and queue
helpers, the lock, and every wait's deadline."""

import os
import sys
import threading
import time
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import polarig  # noqa: E402
from daemon import Daemon  # noqa: E402


class UnixSocketClient(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.daemon = Daemon()

    @classmethod
    def tearDownClass(cls):
        status = cls.daemon.stop()
        cls.daemon.cleanup()
        if status != 0:
            raise AssertionError(f"polarigd exited {status} on SIGTERM")

    def setUp(self):
        self.rig = polarig.connect(self.daemon.socket)
        self.addCleanup(self.rig.close)

    def close_session(self):
        try:
            self.rig.call("session.close")
        except polarig.StateError as e:
            self.assertEqual(e.reason, "no_session")

    def test_info_and_status(self):
        info = self.rig.info()
        self.assertEqual(info["api"], 1)
        self.assertTrue(info["sim"])
        self.assertIn("polarized-gradient-15", info["protocols"])
        status = self.rig.call("rig.status")
        self.assertIn(status["state"], ("idle", "fault"))
        self.assertIn("frames_written", status["counters"])

    def test_socket_path_from_environment(self):
        old = os.environ.get("POLARIG_SOCKET")
        os.environ["POLARIG_SOCKET"] = self.daemon.socket
        try:
            with polarig.connect() as c:
                self.assertEqual(c.info()["api"], 1)
        finally:
            if old is None:
                del os.environ["POLARIG_SOCKET"]
            else:
                os.environ["POLARIG_SOCKET"] = old

    def test_errors_carry_code_reason_and_field(self):
        with self.assertRaises(polarig.MethodNotFound) as cm:
            self.rig.call("no.such_method")
        self.assertEqual((cm.exception.code, cm.exception.reason), (-32601, "unknown_method"))
        with self.assertRaises(polarig.InvalidParams) as cm:
            self.rig.call("session.open", subject="../escape")
        e = cm.exception
        self.assertEqual((e.code, e.reason, e.field), (-32602, "invalid_name", "subject"))
        self.assertIn("session.open", str(e))
        self.assertTrue(e.message)
        self.close_session()
        with self.assertRaises(polarig.StateError) as cm:
            self.rig.capture("smile")
        self.assertEqual(cm.exception.reason, "no_session")
        with self.assertRaises(polarig.NotFound) as cm:
            self.rig.call("capture.wait", take_id="999-nothing", timeout_s=0)
        self.assertEqual(cm.exception.reason, "no_such_take")
        self.assertIsInstance(cm.exception, polarig.PolarigError)

    def test_capture_waits_and_events_arrive(self):
        self.close_session()
        self.rig.subscribe(["take.", "shot.", "reconstruction."])
        self.rig.call("session.open", subject="pyclient", operator="unittest")
        try:
            take = self.rig.capture("smile", timeout=120, qc=True)
            self.assertEqual(take["status"], "complete")
            self.assertEqual(take["shots"], 15)
            self.assertTrue(os.path.isabs(take["path"]))
            self.assertTrue(os.path.exists(os.path.join(take["path"], "take.json")))
            self.assertEqual(take["qc"]["state"], "done", take["qc"])
            self.assertIn("retake_advised", take["qc"])
            # The events came in meanwhile and are still buffered: wait_for finds them.
            tid = take["take_id"]
            started = self.rig.wait_for("take.started", lambda e: e["take_id"] == tid, timeout=10)
            self.assertEqual(started["expression"], "smile")
            shots = set()
            while len(shots) < 15:
                ev = self.rig.wait_for("shot.completed", lambda e: e["take_id"] == tid, timeout=10)
                shots.add(ev["shot"])
                self.assertEqual(len(ev["frames"]), 2)
            done = self.rig.wait_for("take.completed", lambda e: e["take_id"] == tid, timeout=10)
            self.assertEqual(done["status"], "complete")
            recon = self.rig.wait_for(("reconstruction.completed", "reconstruction.failed"),
                                      lambda e: e["take_id"] == tid, timeout=10)
            self.assertEqual(recon["type"], "reconstruction.completed")
        finally:
            self.close_session()

    def test_capture_without_wait_then_abort(self):
        self.close_session()
        self.rig.call("session.open", subject="pyclient")
        try:
            started = self.rig.capture("blink", protocol="polarized-gradient-15", wait=False)
            self.assertIn("take_id", started)
            try:
                self.rig.call("capture.abort")
            except polarig.StateError as e:  # the take may already have ended
                self.assertEqual(e.reason, "not_running")
            ended = self.rig.call("capture.wait", take_id=started["take_id"], timeout_s=60, timeout=70)
            self.assertIn(ended["status"], ("aborted", "complete"))
        finally:
            self.close_session()

    def test_queue_with_hold_continued_by_the_script(self):
        self.close_session()
        self.rig.call("session.open", subject="pyclient")
        prompts = []

        def on_hold(event):
            prompts.append(event["prompt"])
            return True

        try:
            run = self.rig.queue(["neutral", {"expression": "smile", "hold": True, "prompt": "Big smile"}],
                                 wait=True, on_hold=on_hold, timeout=180)
            self.assertEqual(run["end"]["reason"], "finished", run["end"])
            self.assertEqual([t["status"] for t in run["takes"]], ["complete", "complete"])
            self.assertEqual(prompts, ["Big smile"])
            self.assertEqual(len(run["items"]), 2)
        finally:
            self.close_session()

    def test_bad_queue_item_adds_none(self):
        with self.assertRaises(polarig.InvalidParams) as cm:
            self.rig.queue(["fine", {"expression": "not ok"}], start=False)
        self.assertEqual(cm.exception.field, "items[1].expression")
        self.assertEqual(self.rig.call("queue.list")["items"], [])

    def test_every_wait_has_a_deadline(self):
        self.rig.subscribe(["nothing.will.match."])
        t0 = time.monotonic()
        with self.assertRaises(polarig.Timeout):
            self.rig.wait_for("take.completed", timeout=0.3)
        with self.assertRaises(TimeoutError):  # Timeout is a TimeoutError too
            self.rig.next_event(timeout=0.2)
        self.assertLess(time.monotonic() - t0, 5)

    def test_lock_key_is_sent_by_its_holder(self):
        other = polarig.connect(self.daemon.socket)
        self.addCleanup(other.close)
        self.close_session()
        self.rig.acquire_lock("unittest")
        try:
            with self.assertRaises(polarig.Locked) as cm:
                other.call("session.open", subject="intruder")
            self.assertEqual(cm.exception.reason, "locked")
            self.rig.call("session.open", subject="pyclient")
            self.rig.call("session.close")
            self.assertEqual(other.status()["lock"]["owner"], "unittest")
        finally:
            self.rig.release_lock()
        self.assertNotIn("lock", other.status())

    def test_calls_from_many_threads(self):
        results, failures = [], []

        def worker():
            try:
                for _ in range(20):
                    results.append(self.rig.call("rig.status")["state"])
            except Exception as e:  # collected, asserted below
                failures.append(e)

        threads = [threading.Thread(target=worker) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30)
        self.assertEqual(failures, [])
        self.assertEqual(len(results), 80)

    def test_closed_connection_fails_pending_and_new_calls(self):
        c = polarig.connect(self.daemon.socket)
        c.close()
        self.assertTrue(c.closed)
        with self.assertRaises(polarig.ConnectionClosed):
            c.call("rig.info")
        with self.assertRaises(polarig.ConnectionClosed):
            polarig.connect(os.path.join(self.daemon.dir, "no-such.sock"))

    def test_history_shows_events_from_before_connecting(self):
        self.close_session()
        opened = self.rig.call("session.open", subject="pyhistory")["session_id"]
        self.rig.call("session.close")
        late = polarig.connect(self.daemon.socket)
        self.addCleanup(late.close)
        h = late.history(topics=["session."])
        mine = [e for e in h["events"] if e.get("session_id") == opened]
        self.assertEqual([e["type"] for e in mine], ["session.opened", "session.closed"])
        seqs = [e["seq"] for e in h["events"]]
        self.assertEqual(seqs, sorted(seqs))
        self.assertGreaterEqual(h["last_seq"], mine[-1]["seq"])
        self.assertEqual(late.history(after_seq=h["last_seq"])["events"], [])
        self.assertEqual(len(late.history(limit=1)["events"]), 1)
        self.assertEqual(h["run_id"], late.history()["run_id"])
        with self.assertRaises(polarig.PolarigError) as cm:
            late.history(limit=0)
        self.assertEqual((cm.exception.code, cm.exception.reason), (-32602, "wrong_type"))

    def test_bounded_event_buffer_counts_drops(self):
        c = polarig.connect(self.daemon.socket, event_buffer=2)
        self.addCleanup(c.close)
        c.subscribe()
        self.close_session()
        self.rig.call("session.open", subject="pyclient")
        self.rig.call("session.close")
        self.rig.call("session.open", subject="pyclient")
        self.rig.call("session.close")
        deadline = time.monotonic() + 10
        while c.events_dropped < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        self.assertGreaterEqual(c.events_dropped, 2)
        kept = [c.next_event(timeout=1), c.next_event(timeout=1)]
        self.assertEqual(kept[-1]["type"], "session.closed")


if __name__ == "__main__":
    unittest.main(verbosity=2)
