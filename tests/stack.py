"""Real fusepose processes on loopback for the end-to-end tests.

``Processes`` starts ``python -m services.cli ...`` children with their output
in log files and stops them with SIGTERM.  ``ReplayStack`` is the stack the
client tests run against: ``fusepose router``, both gateways replaying a
synthetic recording in a loop, and the tracker, every one a zenoh client of
the router (explicit tcp/127.0.0.1 endpoint, multicast off, shared memory
off so frames cross real TCP links as between hosts).
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from clients.api import PoseClient
from common import config
from common.net.transport import free_port, loopback_args
from common.tracker.database import PoseDatabase

ROOT = Path(__file__).resolve().parent.parent
HANG_BOUND_S = 45.0   # a bound on a hang (start-up, cold caches), not a performance figure
# A tracker given no actor tracks only once its calibration has 5 s of data and has
# solved them on a worker thread beside the tracking: 17-23 s after its first frame on
# this 2-core machine with a stack beside it, 42 s once in CI.  Also a bound on a hang.
CALIBRATED_BOUND_S = 2 * HANG_BOUND_S
STACK_CLIP = "cmu_mb/05/05_02.bvh.gz"   # the demo's dance: arms away from the body
# The dancer's other takes (CMU subject 5) and a playground clip; the clip tracked,
# 05_02, is held out (docs/database.md), as from the demo's full database.
STACK_DB_CLIPS = ["05_01", "05_03", "05_04", "05_05", "05_06", "05_07", "05_08", "05_09", "05_10",
                  "05_12", "05_13", "05_14", "05_15", "05_16", "05_17", "05_18", "05_19", "05_20",
                  "01_01"]
STACK_SECONDS = 4.0
REPLAY_LEAD_S = 3.0   # the replay gateways start playing this long after they are started
TRACKER = "trk"


class Processes:
    """Children (``python -m services.cli ...``) with their output in log files."""

    def __init__(self, logs: Path, net: list[str]):
        self.logs, self.net = logs, net
        self.procs: dict[str, subprocess.Popen] = {}
        self.codes: dict[str, list[int]] = {}

    def start(self, name: str, *argv: str, net: list[str] | None = None) -> subprocess.Popen:
        with open(self.logs / f"{name}.log", "a") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "services.cli", *argv, *(self.net if net is None else net)],
                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def stop(self, name: str) -> int:
        proc = self.procs.pop(name)
        proc.terminate()
        try:
            code = proc.wait(timeout=HANG_BOUND_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        self.codes.setdefault(name, []).append(code)
        return code

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)

    def logs_text(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in self.logs.glob("*.log"))


def synth_recording(path: Path, clip: str = STACK_CLIP, seconds: float = STACK_SECONDS) -> Path:
    """A synthetic recording of ``clip`` (``fusepose synth`` as a child process)."""
    subprocess.run([sys.executable, "-m", "services.cli", "synth", clip, "-o", str(path),
                    "--seconds", str(seconds)], cwd=ROOT, check=True, capture_output=True,
                   timeout=300)
    return path


class ReplayStack:
    """Router, replay gateways (``--loop``) and tracker on loopback; see the module docstring.

    ``net`` are the zenoh options of a client of the router (for child
    processes); ``client()`` opens a ``PoseClient`` on it."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.port, self.prefix = free_port(), f"fpst{os.getpid()}"
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.net = ["--prefix", self.prefix,
                    *loopback_args(connect=[self.port], mode="client", shared_memory=False)]
        self.procs = Processes(tmp, self.net)
        self.recording = tmp / "stack.rec"
        self.db = tmp / "stack-db.npz"

    def start(self) -> "ReplayStack":
        synth_recording(self.recording)
        db = PoseDatabase.build(config.data_dir(), clips=STACK_DB_CLIPS, progress=False)
        db.save(self.db)
        self.procs.start("router", "router", net=["--prefix", self.prefix, *loopback_args(
            listen=self.port, shared_memory=False)])
        self.procs.start("tracker", "tracker", "--id", TRACKER, "--db", str(self.db),
                         "--actor-from", str(self.recording))
        # One --start-at for both gateways: each would otherwise shift the recording to
        # its own start-up time, and the IMU stream would lag the depth frames by the
        # difference (tenths of a second: wrong IMU readings for every frame).
        start_at = repr(time.time() + REPLAY_LEAD_S)
        for kind in ("depth", "imu"):
            self.procs.start(f"replay-{kind}", "gateway", kind, "--source", "replay",
                             "--recording", str(self.recording), "--loop",
                             "--start-at", start_at, "--name", f"replay-{kind}")
        with self.client() as client:
            first = client.latest(timeout=HANG_BOUND_S)
        if first is None:
            self.stop()
            raise RuntimeError(f"the replay stack published no pose\n{self.procs.logs_text()}")
        return self

    def client(self, **kwargs) -> PoseClient:
        return PoseClient(connect=[self.endpoint], mode="client", multicast=False,
                          prefix=self.prefix, **kwargs)

    def stop(self) -> None:
        self.procs.stop_all()


def wait_until(condition, timeout: float = HANG_BOUND_S, step: float = 0.1):
    """``condition()``'s first truthy value within ``timeout`` s, else None."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(step)
    return None
