"""The fault matrix: real fusepose processes on loopback, one fault after another.

    python bench/fault_matrix.py [--source synthetic|replay] [--only NAME ...] [--list]

Starts ``fusepose router``, a depth and an IMU gateway (synthetic, 30 and
100 Hz, by default; ``--source replay``: looping replays of a 4 s synthetic
recording, restarted ones on the loop grid of the first so that depth and
IMU stay in step, and a small pose database), the tracker and ``fusepose
record`` (the default keys: depth, imu, truth, pose), every one a zenoh
client of the router on 127.0.0.1 with shared memory off, and a pose
receiver (``clients.api.PoseClient``) in this process.  Then every scenario
runs in turn on that stack, each leaving it whole again, and prints

    PASS kill_tracker  recovery_s=6.10  poses_lost=183  gap_s=6.4  recording=readable/gaps=pose:1 restart  ...

then a summary; exit status 1 if any scenario FAILs.  A killed process is
killed with SIGKILL; a silent gateway is frozen with SIGSTOP (it neither
dies nor sends) and thawed with SIGCONT; a dead IMU is ``gateway imu
--drop-sensor larm`` (that sensor reports ``ok`` false in every bundle).

* ``recovery_s``: from the restart (or the end of the silence) to the first
  pose in state ``tracking`` of a frame captured after it, at the receiver.
  Tracking goes on without IMUs (on depth alone), so for an IMU fault: to
  the first tracking pose of a frame captured once the tracker takes IMU
  bundles again (its info's ``imu_bundles``, polled every 20 ms).  For the
  recorder: to the first record of the restarted recorder.
* ``poses_lost``: poses the tracker published that never reached the
  receiver (gaps in their ``seq``); for ``kill_tracker`` also the poses it
  would have published, at the rate before the fault, while none ran.
* ``gap_s``: the longest time without any pose at the receiver.
* ``recording``: the recorder's file read as it grows (every complete record
  checked; ``readable`` when every record parsed and the file holds at least
  the records the recorder's info reported), and the sequence gaps found in
  the records of the scenario (lost, restarts, duplicates per stream type).

A scenario FAILs on a crash (a process that exited without being told to),
a hang (nothing recovers within ``stack.HANG_BOUND_S``), a recording that is
unreadable or holds fewer records than reported, or its own check (e.g. no
``imu_only`` pose while the depth gateway is silent).

``test_faults.py`` runs the fast subset of these scenarios (``FAST``).
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from stack import (HANG_BOUND_S, STACK_DB_CLIPS, TRACKER, Processes,  # noqa: E402
                   synth_recording, wait_until)

from clients.api import PoseClient  # noqa: E402
from common import config  # noqa: E402
from common.net.transport import free_port, loopback_args  # noqa: E402
from common.sensors import IMU_NAMES  # noqa: E402
from common.sources.replay import plan_replay  # noqa: E402
from common.tracker.database import PoseDatabase  # noqa: E402
from common.wire.rec_info import SeqGaps  # noqa: E402
from common.wire.recording import MAX_OBJECT_BYTES, RecordingError, RecordingReader  # noqa: E402

GATEWAYS = {"depth": "gwd", "imu": "gwi"}   # process name -> service name
RECORDER = "rec"
SILENCE_S = 3.0          # a silent sensor stays silent this long (below the 10 s zenoh lease)
DOWN_S = 1.0             # a killed process stays down this long before its restart
RATE_WINDOW_S = 3.0      # the pose rate before a fault is measured over this window
LOOP_RESTARTS = 5
REPLAY_LEAD_S = 1.0      # a replay gateway's start-up before it plays
SETTLE_S = 3.0           # after each scenario, before its recording check and the next one
DEAD_SENSOR = "larm"


# --- the pose receiver ---------------------------------------------------------------

@dataclass(frozen=True)
class Seen:
    t_recv: float
    t: float          # capture time of the frame (or IMU bundle) the pose belongs to
    seq: int
    state: str
    lookup: str
    imu_missing: tuple[str, ...] = ()


def tracking(s: Seen) -> bool:
    return s.state == "tracking"


class Receiver:
    """Every pose of the tracker as received by a PoseClient (a thread consumes it)."""

    def __init__(self, client: PoseClient):
        self.client = client
        self._seen: list[Seen] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._consume, name="receiver", daemon=True)
        self._thread.start()

    def _consume(self) -> None:
        while not self.client.closed:
            for pose in self.client.poses(timeout=0.5):
                with self._lock:
                    self._seen.append(Seen(pose.t_recv, pose.t, pose.seq, pose.state,
                                           pose.lookup, pose.message.imu_missing))

    def between(self, since: float, until: float = float("inf")) -> list[Seen]:
        with self._lock:
            return [s for s in self._seen if since <= s.t_recv < until]

    def first(self, wanted, since: float, timeout: float = HANG_BOUND_S) -> float | None:
        """Receive time of the first pose with ``wanted(pose)`` of data captured after
        ``since`` (not a frame still in flight from before)."""
        def hit():
            return next((s.t_recv for s in self.between(since) if s.t >= since and wanted(s)),
                        None)
        return wait_until(hit, timeout, step=0.02)

    def rate(self, until: float, window: float = RATE_WINDOW_S) -> float:
        return len(self.between(until - window, until)) / window

    def close(self) -> None:
        self.client.close()
        self._thread.join(2.0)


def seq_gaps(seen: list[Seen]) -> int:
    """Poses published but not received: holes in increasing seqs (a tracker that
    started again counts from 0, which is no hole)."""
    return sum(b.seq - a.seq - 1 for a, b in zip(seen, seen[1:]) if b.seq > a.seq + 1)


def longest_gap(seen: list[Seen], since: float, until: float) -> float:
    times = [since, *(s.t_recv for s in seen), until]
    return max(b - a for a, b in zip(times, times[1:]))


# --- the recording, read as it grows ------------------------------------------------------

class RecordingTail:
    """Reads a recording while the recorder writes it: each complete record is
    checked and the ``seq`` of its payload feeds a SeqGaps per key; an
    incomplete last record waits for the next read (or stays, after a kill)."""

    def __init__(self, path: Path):
        self.path = path
        self._offset = 0
        self._unpacker = msgpack.Unpacker(raw=False, strict_map_key=False,
                                          max_buffer_size=MAX_OBJECT_BYTES)
        self.header = None
        self.records = 0
        self.errors: list[str] = []
        self.gaps: dict[str, SeqGaps] = {}

    def read(self) -> int:
        """Reads what was appended since the last call; the records found."""
        if not self.path.exists():
            return 0
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            data = f.read()
        self._offset += len(data)
        self._unpacker.feed(data)
        before = self.records
        try:
            for obj in self._unpacker:
                self._take(obj)
        except (ValueError, msgpack.UnpackException) as exc:
            self.errors.append(f"not msgpack after record {self.records}: {exc}")
        return self.records - before

    @property
    def pending(self) -> int:
        """Bytes of an incomplete last record."""
        return self._offset - self._unpacker.tell()

    def _take(self, obj) -> None:
        if self.header is None:
            if not (isinstance(obj, dict) and obj.get("format") == "fusepose-recording"):
                self.errors.append("no recording header")
            self.header = obj
            return
        if not (isinstance(obj, list) and len(obj) == 3 and isinstance(obj[0], str)
                and isinstance(obj[2], bytes)):
            self.errors.append(f"record {self.records} is not [key, t_recv, payload]")
            return
        self.records += 1
        try:
            m = msgpack.unpackb(obj[2], raw=False, strict_map_key=False)
        except (ValueError, TypeError, msgpack.UnpackException):
            return                     # recorded as published; not ours to judge here
        if isinstance(m, dict) and type(m.get("seq")) is int and m["seq"] >= 0:
            self.gaps.setdefault(obj[0], SeqGaps()).add(m["seq"])

    def snapshot(self) -> dict[str, tuple[int, int, int]]:
        return {k: (g.lost, g.restarts, g.duplicates) for k, g in self.gaps.items()}


def gaps_text(before: dict, after: dict) -> str:
    """Sequence gaps between two snapshots, per stream type: 'pose:12 lost,depth:1 restart'."""
    totals: dict[str, Counter] = {}
    for key, (lost, restarts, dups) in after.items():
        b = before.get(key, (0, 0, 0))
        kind = key.split("/")[-2] if key.count("/") >= 2 else key
        c = totals.setdefault(kind, Counter())
        c["lost"] += lost - b[0]
        c["restart"] += restarts - b[1]
        c["dup"] += dups - b[2]
    parts = [f"{kind}:" + " ".join(f"{n} {what}" for what, n in c.items() if n)
             for kind, c in sorted(totals.items()) if any(c.values())]
    return ",".join(parts) or "none"


# --- the stack -----------------------------------------------------------------------------

class Stack:
    """Router, gateways, tracker and recorder as child processes (``Processes``),
    every one a zenoh client of the router; a Receiver of the poses."""

    def __init__(self, tmp: Path, recording: Path | None = None, db: Path | None = None,
                 depth_fps: int = 30, imu_rate: float = 100.0):
        self.tmp, self.recording, self.db = tmp, recording, db
        self.depth_fps, self.imu_rate = depth_fps, imu_rate
        self.settle_s = SETTLE_S
        self.port, self.prefix = free_port(), f"fpfm{os.getpid()}"
        self.net = ["--prefix", self.prefix,
                    *loopback_args(connect=[self.port], mode="client", shared_memory=False)]
        self.procs = Processes(tmp, self.net)
        self.receiver: Receiver | None = None
        self.recordings: list[Path] = []
        self.tail: RecordingTail | None = None
        self._loop = plan_replay(recording).period if recording else None
        self._anchor: float | None = None

    # processes
    def start(self, name: str, *extra: str):
        if name == "router":
            listen = loopback_args(listen=self.port, shared_memory=False)
            return self.procs.start("router", "router", net=["--prefix", self.prefix, *listen])
        if name == "tracker":
            argv = ["tracker", "--id", TRACKER, *(["--db", str(self.db)] if self.db else []),
                    *(["--actor-from", str(self.recording)] if self.recording else [])]
            return self.procs.start("tracker", *argv)
        if name == "recorder":
            path = self.tmp / f"rec-{len(self.recordings)}.rec"
            self.recordings.append(path)
            self.tail = RecordingTail(path)
            return self.procs.start("recorder", "record", "-o", str(path), "--name", RECORDER)
        if self.recording:
            source = ["--source", "replay", "--recording", str(self.recording), "--loop",
                      "--start-at", repr(self._replay_start())]
        else:
            rate = ["--fps", str(self.depth_fps)] if name == "depth" \
                else ["--rate", str(self.imu_rate)]
            source = ["--source", "synthetic", *rate]
        return self.procs.start(name, "gateway", name, *source, "--name", GATEWAYS[name], *extra)

    def _replay_start(self) -> float:
        """When a replay gateway starts playing: on the loop grid of the first ones, so a
        restarted gateway plays the same records at the same time as the other (it waits
        for the next repetition, a second ahead at least for its own start-up)."""
        now = time.time()
        if self._anchor is None:
            self._anchor = now + 2 * REPLAY_LEAD_S
            return self._anchor
        loops = math.ceil((now + REPLAY_LEAD_S - self._anchor) / self._loop)
        return self._anchor + loops * self._loop

    def kill(self, name: str) -> None:
        """SIGKILL, as a crash or a power cut of that process."""
        proc = self.procs.procs.pop(name)
        proc.kill()
        proc.wait()

    def signal(self, name: str, signum: int) -> None:
        self.procs.procs[name].send_signal(signum)

    def stop(self, name: str) -> int:
        return self.procs.stop(name)

    def dead(self) -> dict[str, int]:
        """Children that exited without being told to: name -> exit status."""
        return {n: p.returncode for n, p in self.procs.procs.items() if p.poll() is not None}

    # services
    def info(self, name: str) -> dict:
        return (self.receiver.client.info(name, timeout=2.0) or {}).get("stats", {})

    def published(self, name: str) -> int:
        return sum(self.info(GATEWAYS[name]).get("published", {}).values())

    def wait_publishing(self, name: str) -> bool:
        return bool(wait_until(lambda: self.published(name) > 0))

    def imu_bundles(self) -> int:
        """IMU bundles the tracker took so far."""
        return self.info(TRACKER).get("imu_bundles", 0)

    def recorder_records(self) -> int | None:
        return self.info(RECORDER).get("records")

    # lifecycle
    def open(self) -> "Stack":
        self.start("router")
        self.receiver = Receiver(PoseClient(connect=[f"tcp/127.0.0.1:{self.port}"],
                                            mode="client", multicast=False, prefix=self.prefix))
        self.start("recorder")
        return self

    def close(self) -> dict[str, list[int]]:
        if self.receiver is not None:
            self.receiver.close()
        self.procs.stop_all()
        return self.procs.codes


# --- scenarios -------------------------------------------------------------------------------

@dataclass
class Result:
    name: str
    passed: bool = True
    recovery_s: float | None = None
    poses_lost: int = 0
    gap_s: float = 0.0
    recording: str = "readable"
    gaps: str = "none"
    detail: list[str] = field(default_factory=list)
    figures: dict = field(default_factory=dict)    # for tests: what the detail says

    def fail(self, why: str) -> None:
        self.passed = False
        self.detail.append(f"FAILED: {why}")

    def line(self) -> str:
        rec = "none" if self.recovery_s is None else f"{self.recovery_s:.2f}"
        return (f"{'PASS' if self.passed else 'FAIL'} {self.name:<24} recovery_s={rec}  "
                f"poses_lost={self.poses_lost}  gap_s={self.gap_s:.2f}  "
                f"recording={self.recording}/gaps={self.gaps}  {'; '.join(self.detail)}")


def states_of(seen: list[Seen]) -> str:
    counts = Counter(f"{s.state}/{s.lookup}" for s in seen)
    return " ".join(f"{k}:{v}" for k, v in counts.most_common()) or "no poses"


def recovered(stack: Stack, r: Result, since: float, imu_base: int | None = None) -> float | None:
    """The first tracking pose of data captured after ``since``; sets recovery_s, or
    fails the scenario.  With ``imu_base`` (the tracker's ``imu_bundles`` before the
    IMUs came back; tracking goes on without them) the first tracking pose of a frame
    captured once the tracker takes IMU bundles again (seen by polling its info)."""
    start = since
    if imu_base is not None:
        start = wait_until(lambda: stack.imu_bundles() > imu_base and time.time(), step=0.02)
        if not start:
            r.fail(f"the tracker took no IMU bundle within {HANG_BOUND_S:.0f} s")
            return None
    t = stack.receiver.first(tracking, start)
    if t is None:
        r.fail(f"no tracking pose within {HANG_BOUND_S:.0f} s")
        return None
    r.recovery_s = t - since
    return t


def run(stack: Stack, scenario) -> Result:
    """One scenario with the checks every scenario shares: crashes, the recording."""
    r = Result(scenario.__name__)
    tail = stack.tail
    before = tail.snapshot() if tail else {}
    t0 = time.time()
    try:
        scenario(stack, r, t0)
    except Exception as exc:  # a scenario's own error is a FAIL line, not the end of the matrix
        r.fail(f"{type(exc).__name__}: {exc}")
    time.sleep(stack.settle_s)   # the recorder writes what it got; rates settle for the next
    for name, code in stack.dead().items():
        r.fail(f"{name} exited with status {code}")
        stack.procs.procs.pop(name)
    _check_recording(stack, r, before if stack.tail is tail else {})
    return r


def _check_recording(stack: Stack, r: Result, before: dict) -> None:
    if "recorder" not in stack.procs.procs:
        return
    reported = stack.recorder_records()
    stack.tail.read()
    if stack.tail.errors:
        r.recording = "UNREADABLE"
        r.fail("; ".join(stack.tail.errors[:3]))
    elif reported is None:
        r.recording = "NO-INFO"
        r.fail("the recorder did not answer its info")
    elif stack.tail.records < reported:
        r.recording = f"SHORT({stack.tail.records}<{reported})"
        r.fail("the file holds fewer records than the recorder reported")
    r.gaps = gaps_text(before, stack.tail.snapshot())


def _stop(stack: Stack, r: Result, name: str) -> None:
    code = stack.stop(name)
    if code != 0:
        r.fail(f"{name} exited with status {code} on SIGTERM")


def _lost_while(stack: Stack, r: Result, t_fault: float, t_back: float | None) -> None:
    until = t_back if t_back is not None else time.time()
    seen = stack.receiver.between(t_fault - 1.0, until + 0.5)
    r.poses_lost = seq_gaps(seen)
    r.gap_s = longest_gap(seen, t_fault, until)


def tracker_before_gateways(stack: Stack, r: Result, t0: float) -> None:
    """Tracker up (and answering) before any gateway; then the gateways."""
    stack.start("tracker")
    if not wait_until(lambda: stack.info(TRACKER)):
        r.fail("the tracker never answered its info")
        return
    t_gw = time.time()
    for name in GATEWAYS:
        stack.start(name)
    t_back = recovered(stack, r, t_gw)
    r.detail.append(f"gateways started {t_gw - t0:.1f} s after the tracker")
    _lost_while(stack, r, t_gw, t_back)
    r.gap_s = 0.0      # no poses before: nothing was interrupted


# What a silent or dead gateway should leave at the receiver: without depth, imu_only
# poses; without IMUs, depth-only tracking (optical lookups, still "tracking" after t0).
def _imu_only(stack: Stack, r: Result, during: list[Seen], t_fault: float) -> None:
    first = next((s.t_recv - t_fault for s in during if s.state == "imu_only"), None)
    if first is None:
        r.fail("no imu_only pose without depth")
    else:
        r.detail.append(f"first imu_only {first:.2f} s after the fault")


def _late(stack: Stack, r: Result, during: list[Seen], t_fault: float) -> list[Seen] | None:
    """The poses from 0.5 s after the fault (IMU readings 0.1 s old still count), or
    None (and a failure) when they stopped."""
    late = [s for s in during if s.t_recv > t_fault + 0.5]
    span = (late[-1].t_recv - late[0].t_recv) if len(late) > 1 else 0.0
    if span < 1.0 or len(late) / span < 0.3 * stack.depth_fps:
        r.fail("poses stopped")
        return None
    return late


def _depth_only(stack: Stack, r: Result, during: list[Seen], t_fault: float) -> None:
    late = _late(stack, r, during, t_fault)
    if late is not None and any(s.lookup == "inertial" for s in late):
        r.fail("inertial lookups without IMU readings")


def _five_imus(stack: Stack, r: Result, during: list[Seen], t_fault: float) -> None:
    """One IMU dead: tracking goes on with the other five, and every pose names it."""
    late = _late(stack, r, during, t_fault)
    if late is None:
        return
    states = Counter(s.state for s in late)
    # A frame with no reading near it at all (the gateway stalled on a busy machine)
    # names all six; any other set means the dead sensor was not seen as dead.
    missing = Counter(s.imu_missing for s in late)
    if set(states) != {"tracking"}:
        r.fail(f"not tracking with five IMUs: {dict(states)}")
    elif missing[(DEAD_SENSOR,)] < 0.9 * len(late) \
            or set(missing) - {(DEAD_SENSOR,), IMU_NAMES}:
        r.fail(f"poses do not name the dead {DEAD_SENSOR}: {dict(missing)}")


CHECKS = {"depth": _imu_only, "imu": _depth_only}


def _kill_gateway(stack: Stack, r: Result, name: str) -> None:
    t_fault = time.time()
    stack.kill(name)
    time.sleep(2 * DOWN_S)
    t_restart = time.time()
    during = stack.receiver.between(t_fault, t_restart)
    base = stack.imu_bundles() if name == "imu" else None
    stack.start(name)
    t_back = recovered(stack, r, t_restart, base)
    _lost_while(stack, r, t_fault, t_back)
    r.detail.append(f"down {t_restart - t_fault:.1f} s: {states_of(during)}")
    CHECKS[name](stack, r, during, t_fault)


def kill_depth_gateway(stack: Stack, r: Result, t0: float) -> None:
    _kill_gateway(stack, r, "depth")


def kill_imu_gateway(stack: Stack, r: Result, t0: float) -> None:
    _kill_gateway(stack, r, "imu")


def _silence(stack: Stack, r: Result, name: str) -> None:
    """The gateway frozen (SIGSTOP: it neither dies nor sends), then thawed."""
    t_fault = time.time()
    stack.signal(name, signal.SIGSTOP)
    try:
        time.sleep(SILENCE_S)
        base = stack.imu_bundles() if name == "imu" else None
    finally:
        t_thaw = time.time()
        stack.signal(name, signal.SIGCONT)
    during = stack.receiver.between(t_fault, t_thaw)
    t_back = recovered(stack, r, t_thaw, base)
    _lost_while(stack, r, t_fault, t_back)
    r.detail.append(f"silent {SILENCE_S:.0f} s: {states_of(during)}")
    CHECKS[name](stack, r, during, t_fault)


def depth_silent(stack: Stack, r: Result, t0: float) -> None:
    _silence(stack, r, "depth")


def all_imus_silent(stack: Stack, r: Result, t0: float) -> None:
    _silence(stack, r, "imu")


def one_imu_silent(stack: Stack, r: Result, t0: float) -> None:
    """The IMU gateway restarted with one sensor reporting failed, then without."""
    _stop(stack, r, "imu")
    stack.start("imu", "--drop-sensor", DEAD_SENSOR)
    if not stack.wait_publishing("imu"):
        r.fail("the IMU gateway with a dead sensor never published")
        return
    t_dead = time.time()
    time.sleep(SILENCE_S)
    during = stack.receiver.between(t_dead - 0.5, time.time())
    _stop(stack, r, "imu")
    t_restart = time.time()
    base = stack.imu_bundles()
    stack.start("imu")
    t_back = recovered(stack, r, t_restart, base)
    _lost_while(stack, r, t_dead, t_back)
    r.detail.append(f"{DEAD_SENSOR} dead {SILENCE_S:.0f} s: {states_of(during)}")
    r.figures["dead_sensor"] = Counter((s.state, s.lookup) for s in during)
    _five_imus(stack, r, during, t_dead - 0.5)


def kill_tracker(stack: Stack, r: Result, t0: float) -> None:
    rate = stack.receiver.rate(time.time())
    t_fault = time.time()
    stack.kill("tracker")
    time.sleep(DOWN_S)
    t_restart = time.time()
    stack.start("tracker")
    t_back = recovered(stack, r, t_restart)
    _lost_while(stack, r, t_fault, t_back)
    old = stack.receiver.between(t_fault - 1.0, t_fault + 0.2)
    new = stack.receiver.between(t_restart)
    if old and new:   # the poses no tracker was there to publish
        silent = new[0].t_recv - old[-1].t_recv
        r.poses_lost += max(0, round(silent * rate) - 1)
        r.detail.append(f"no tracker for {silent:.1f} s at {rate:.1f} poses/s; first pose "
                        f"{new[0].t_recv - t_restart:.1f} s after the restart ({new[0].state})")


def kill_router(stack: Stack, r: Result, t0: float) -> None:
    t_fault = time.time()
    stack.kill("router")
    time.sleep(DOWN_S)
    t_restart = time.time()
    stack.start("router")
    t_back = recovered(stack, r, t_restart)
    _lost_while(stack, r, t_fault, t_back)
    written = stack.tail.records
    if not wait_until(lambda: stack.tail.read() or stack.tail.records > written):
        r.fail("the recorder wrote nothing after the router came back")
    r.detail.append("every client reconnected by itself")


def kill_recorder(stack: Stack, r: Result, t0: float) -> None:
    reported = stack.recorder_records()
    killed, tail = stack.recordings[-1], stack.tail
    stack.kill("recorder")
    t_restart = time.time()
    stack.start("recorder")
    fresh = stack.tail
    t_back = wait_until(lambda: fresh.read() and time.time(), step=0.02)
    r.recovery_s = None if not t_back else t_back - t_restart
    if not t_back:
        r.fail("the restarted recorder wrote nothing")
    tail.read()
    r.detail.append(_killed_file(killed, tail, reported, r))


def _killed_file(path: Path, tail: RecordingTail, reported: int | None, r: Result) -> str:
    """The killed recorder's file as the official reader sees it."""
    try:
        reader = RecordingReader(path)
        records = sum(1 for _ in reader)
    except RecordingError as exc:
        r.fail(f"killed recorder's file: {exc}")
        return "killed file unreadable"
    r.figures.update(killed_records=records, reported=reported, read_while_written=tail.records)
    if reported is None or records < reported or records != tail.records:
        r.fail(f"killed recorder's file holds {records} records, its info reported {reported}")
    return (f"killed file: {records} records >= {reported} reported, last record "
            f"{'cut' if reader.truncated else 'whole'} ({tail.pending} bytes)")


def gateway_restart_loop(stack: Stack, r: Result, t0: float) -> None:
    """The depth gateway killed 1 s after each start (once it published), five times."""
    for i in range(LOOP_RESTARTS):
        stack.kill("depth")
        t_start = time.time()
        stack.start("depth")
        if not stack.wait_publishing("depth"):
            r.fail("a restarted depth gateway never published")
            return
        if i < LOOP_RESTARTS - 1:
            time.sleep(DOWN_S)
    t_last = time.time()
    t_back = recovered(stack, r, t_start)
    _lost_while(stack, r, t0, t_back)
    clocks = stack.info(TRACKER).get("clock_offsets", {})
    resets = sum(c.get("resets", 0) for k, c in clocks.items() if "/depth/" in k)
    r.detail.append(f"{LOOP_RESTARTS} restarts in {t_last - t0:.1f} s; depth clock resets so far "
                    f"{resets}; {states_of(stack.receiver.between(t0, t_last))}")
    r.gap_s = longest_gap(stack.receiver.between(t0, t_last), t0, t_last)


def tracker_after_gateways(stack: Stack, r: Result, t0: float) -> None:
    """Tracker and gateways stopped (SIGTERM); the gateways first, then the tracker."""
    for name in ("tracker", *GATEWAYS):
        _stop(stack, r, name)
    for name in GATEWAYS:
        stack.start(name)
    if not all(stack.wait_publishing(n) for n in GATEWAYS):
        r.fail("the gateways never published")
        return
    t_trk = time.time()
    stack.start("tracker")
    t_back = recovered(stack, r, t_trk)
    _lost_while(stack, r, t_trk, t_back)
    r.gap_s = 0.0


MATRIX = (tracker_before_gateways, kill_depth_gateway, kill_imu_gateway, depth_silent,
          all_imus_silent, one_imu_silent, kill_tracker, kill_router, kill_recorder,
          gateway_restart_loop, tracker_after_gateways)
FAST = (tracker_before_gateways, one_imu_silent, kill_tracker, kill_router, kill_recorder)


def final_check(stack: Stack) -> list[Result]:
    """Every recording, read whole by the official reader after the stack stopped."""
    results = []
    for path in stack.recordings:
        r = Result(f"recording {path.name}")
        try:
            reader = RecordingReader(path)
            records = sum(1 for _ in reader)
            r.detail.append(f"{records} records, {path.stat().st_size / 1e6:.0f} MB, last record "
                            f"{'cut' if reader.truncated else 'whole'}")
        except RecordingError as exc:
            r.fail(str(exc))
            r.recording = "UNREADABLE"
        results.append(r)
    return results


def run_matrix(stack: Stack, scenarios, out=print) -> list[Result]:
    results = []
    for scenario in scenarios:
        results.append(run(stack, scenario))
        out(results[-1].line())
        if not results[-1].passed and not stack.receiver.first(tracking, time.time() - 1.0):
            out("stack not tracking after a failure: the later scenarios are skipped")
            break
    return results


def shutdown(stack: Stack) -> Result:
    r = Result("clean_shutdown")
    codes = stack.close()
    bad = {n: c for n, c in codes.items() if c[-1] != 0}
    if bad:
        r.fail(f"exit status on SIGTERM: {bad}")
    r.detail.append("every process exited 0 on SIGTERM" if not bad else "")
    return r


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--source", choices=("synthetic", "replay"), default="synthetic")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these scenarios "
                   "(tracker_before_gateways always runs first: it brings the stack up)")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    args = p.parse_args()
    names = {s.__name__: s for s in MATRIX}
    if args.list:
        print("\n".join(names))
        return 0
    unknown = set(args.only or ()) - set(names)
    if unknown:
        p.error(f"unknown scenarios: {', '.join(sorted(unknown))}")
    chosen = MATRIX if not args.only else (MATRIX[0], *(names[n] for n in args.only
                                                      if n != MATRIX[0].__name__))
    with tempfile.TemporaryDirectory(prefix="fault-matrix-") as tmp:
        tmp = Path(tmp)
        recording = db = None
        if args.source == "replay":
            recording = synth_recording(tmp / "replay.rec")
            db = PoseDatabase.build(config.data_dir(), clips=STACK_DB_CLIPS,
                                    progress=False).save(tmp / "db.npz")
        stack = Stack(tmp, recording, db).open()
        t0 = time.time()
        try:
            results = run_matrix(stack, chosen)
        finally:
            results_end = [shutdown(stack)]
        results_end += final_check(stack)
        for r in results_end:
            print(r.line())
        results += results_end
        failed = [r.name for r in results if not r.passed]
        print(f"{len(results) - len(failed)}/{len(results)} passed in {time.time() - t0:.0f} s "
              f"({args.source} sources)" + (f"; FAILED: {', '.join(failed)}" if failed else ""))
        if failed:
            print(stack.procs.logs_text())
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
