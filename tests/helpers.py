"""Small helpers shared by the test files (and the child processes they start)."""
from __future__ import annotations

import queue
import subprocess
import sys
import threading
import time

from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import BlockingOSCUDPServer

from common.wire import schema


def poll_until(condition, timeout: float, step: float = 0.05):
    """Poll ``condition()`` until it is truthy or ``timeout`` seconds pass; its last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(step)


def imu_message(seq: int, names: tuple[str, ...] = ("root", "head")) -> schema.ImuBundle:
    """A valid IMU bundle of identity readings, stamped now."""
    return schema.ImuBundle(sensor="body", seq=seq, t=time.time(), names=names,
                            quat=[1.0, 0.0, 0.0, 0.0] * len(names), ok=[True] * len(names))


def publish_imu(svc, period: float, names: tuple[str, ...] = ("root", "head")) -> dict:
    """A child service's loop: publish IMU bundles every ``period`` s until stopped."""
    pub = svc.publisher(svc.keys.imu(svc.name))
    seq = 0
    while svc.sleep(period):
        pub.put(schema.encode(imu_message(seq, names)))
        seq += 1
    return {"sent": seq}


def receive_imu(svc, counts: dict, on_message=None) -> dict:
    """A child service's loop: count IMU bundles (and whether in order) until stopped."""
    inbox = svc.subscribe(svc.keys.imu("*"), capacity=1000, decode=schema.decode_imu)
    last = -1
    while svc.running:
        got = inbox.get(timeout=0.5)
        if got is not None:
            counts["got"] += 1
            if on_message is not None:
                on_message(counts)
            counts["in_order"] &= got.msg.seq > last
            last = got.msg.seq
    return counts


class ScriptChild:
    """A Python script run as a child process (``launcher`` prefixes it, e.g. ``ip
    netns exec NS``); its stderr lines are read by a thread as they come, its stdout
    kept for ``stop``.  ``bound`` (s) bounds every wait: a hang, not a performance
    figure."""

    def __init__(self, script: str, *argv: str, bound: float,
                 launcher: tuple[str, ...] = ()):
        self.bound = bound
        self.proc = subprocess.Popen([*launcher, sys.executable, script, *argv],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.stderr: list[str] = []
        self._out: list[str] = []
        self._readers = [threading.Thread(target=self._read_err, daemon=True),
                         threading.Thread(target=lambda: self._out.extend(self.proc.stdout),
                                          daemon=True)]
        for reader in self._readers:
            reader.start()

    def _read_err(self) -> None:
        for line in self.proc.stderr:
            self.stderr.append(line)
            self.lines.put(line)

    def wait_line(self, text: str, timeout: float | None = None) -> bool:
        """True once a stderr line holding ``text`` came, within ``timeout`` (default: bound)."""
        deadline = time.monotonic() + (self.bound if timeout is None else timeout)
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                if text in self.lines.get(timeout=remaining):
                    return True
            except queue.Empty:
                break
        return False

    def stop(self, sig) -> tuple[int | None, str]:
        """Send ``sig``; the exit code (None: still running after the bound) and stdout."""
        self.proc.send_signal(sig)
        try:
            code = self.proc.wait(timeout=self.bound)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            code = None
        self._close()
        return code, "".join(self._out)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._close()

    def _close(self) -> None:
        for reader in self._readers:   # every line is in self.stderr / stdout
            reader.join(self.bound)
        self.proc.stdout.close()
        self.proc.stderr.close()


class OscReceiver:
    """python-osc's UDP server on 127.0.0.1 in a thread, recording every message in order."""

    def __init__(self, port: int = 0):
        self.messages: list[tuple[float, str, list]] = []
        self._lock = threading.Lock()
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(self._on_message)
        self.server = BlockingOSCUDPServer(("127.0.0.1", port), dispatcher)
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve_forever, args=(0.05,),
                                        daemon=True)
        self._thread.start()

    def _on_message(self, address, *args):
        with self._lock:
            self.messages.append((time.monotonic(), address, list(args)))

    def got(self, address: str) -> list:
        with self._lock:
            return [m for m in self.messages if m[1] == address]

    def close(self):
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(5.0)
