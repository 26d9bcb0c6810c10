"""The depth and IMU gateways as real processes over zenoh on loopback
(explicit tcp/127.0.0.1 endpoints, multicast off): synthetic sources, replay
of a real recording, and the camera sources without camera or library."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import config, quat
from common.body import BodyModel
from common.config import DEFAULT_CLIP
from common.motion import load_motion
from common.net.transport import free_port, loopback_args, loopback_config, query_json
from common.sim.imu_model import ImuParams
from common.sim.rig import RigSettings
from common.sim.synthesis import synthesize
from common.sources import SourceExhausted
from common.sources.replay import ReplaySource
from common.sources.synthetic import LoopingRig, clip_anchor, live_rig
from common.wire import schema
from common.wire.recording import RecordingReader, read_messages

ROOT = Path(__file__).resolve().parent.parent
HANG_BOUND_S = 30.0   # a bound on a hang (start-up with JIT caches), not a performance figure
WINDOW_S = 2.0


class Listener:
    """A zenoh session on a free port that keeps every sample under a prefix."""

    def __init__(self, prefix: str):
        self.prefix = prefix
        self.port = free_port()
        self.samples: list[tuple[str, float, bytes]] = []
        self._lock = threading.Lock()

    def __enter__(self):
        self.session = zenoh.open(loopback_config(listen=self.port)).__enter__()
        self.session.declare_subscriber(f"{self.prefix}/**", self._add)
        return self

    def __exit__(self, *exc):
        self.session.__exit__(*exc)

    def _add(self, sample):
        with self._lock:
            self.samples.append((str(sample.key_expr), time.time(), sample.payload.to_bytes()))

    def of(self, kind: str, since: float = 0.0, until: float = np.inf) -> list:
        """(t_recv, message) of one kind received in [since, until)."""
        with self._lock:
            got = list(self.samples)
        return [(t, schema.decode(p)) for k, t, p in got
                if k.split("/")[-2] == kind and since <= t < until]

    def wait_for(self, *kinds: str, timeout: float = HANG_BOUND_S) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(self.of(kind) for kind in kinds):
                return True
            time.sleep(0.05)
        return False

    def info(self, name: str) -> dict:
        return query_json(self.session, f"{self.prefix}/info/{name}")[f"{self.prefix}/info/{name}"]

    def gateway(self, *argv: str, env: dict | None = None) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "services.gateway", *argv, "--prefix", self.prefix,
             *loopback_args(connect=[self.port])],
            cwd=ROOT, env=env, stderr=subprocess.DEVNULL)


def stop(*procs: subprocess.Popen) -> list[int]:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    return [p.wait(timeout=HANG_BOUND_S) for p in procs]


@pytest.fixture(scope="module")
def data():
    return config.data_dir()


# --- synthetic ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def synthetic():
    """Both synthetic gateways, started separately, watched for WINDOW_S seconds."""
    with Listener(f"fpgw{os.getpid()}s") as lis:
        procs = [lis.gateway("depth", "--source", "synthetic", "--name", "gwd"),
                 lis.gateway("imu", "--source", "synthetic", "--name", "gwi")]
        try:
            assert lis.wait_for("depth", "truth", "imu"), "no synthetic messages"
            t0 = time.time() + 0.2
            time.sleep(WINDOW_S + 0.4)
            infos = {name: lis.info(name) for name in ("gwd", "gwi")}
        finally:
            codes = stop(*procs)
        yield lis, (t0, t0 + WINDOW_S), infos, codes


def test_synthetic_depth_gateway_publishes_depth_and_truth_at_camera_rate(synthetic):
    lis, (since, until), infos, codes = synthetic
    depth, truth = lis.of("depth", since, until), lis.of("truth", since, until)
    # 30 Hz nominal; rendering shares two cores with the rest of the suite, so only a
    # floor here (the rate is measured by bench/bench_synth.py).
    assert len(depth) >= 20 and len(truth) >= 20, (len(depth), len(truth))
    assert codes == [0, 0]
    by_seq = {m.seq: m for _, m in truth}
    for t_recv, d in depth:
        assert (d.width, d.height, d.encoding, d.sensor) == (320, 240, "u16+zlib", "kinect0")
        assert 2000 < np.count_nonzero(d.image_u16()) and d.t <= t_recv < d.t + 5.0
        if d.seq in by_seq:
            assert by_seq[d.seq].t == d.t
    assert infos["gwd"]["stats"]["rate_hz"]["depth"] > 8


def test_synthetic_truth_follows_the_wall_clock_clip_rule(synthetic, data):
    """A rig built here, at another time, shows the same pose at the same instant."""
    lis, (since, until), _, _ = synthetic
    rig = live_rig(data / "mocap" / DEFAULT_CLIP, data, seed=0, settings=RigSettings())
    for _, truth in lis.of("truth", since, until)[::10]:
        root, local = rig.pose_cam(rig.bvh_time([truth.t]))
        pos, rot = rig.body.fk(root[0], local[0])
        assert np.abs(pos - truth.position).max() < 1e-4
        assert quat.angle_between(quat.canonical(rot), truth.rotation).max() < 1e-4


def test_synthetic_imu_gateway_publishes_the_rig_imu_model(synthetic, data):
    lis, (since, until), infos, _ = synthetic
    imu = lis.of("imu", since, until)
    assert len(imu) >= 120, len(imu)          # >= 60 Hz; 100 Hz nominal
    cfg = infos["gwi"]["config"]
    motion = load_motion(data / "mocap" / DEFAULT_CLIP)
    rig = LoopingRig(motion, BodyModel.load("render", data=data), seed=cfg["seed"],
                     bvh_start=cfg["bvh_start"], bvh_end=cfg["bvh_end"], t0=cfg["t0"],
                     settings=RigSettings(), imu=ImuParams(rate_hz=cfg["rate_hz"]))
    expected = {b.seq: b for b in rig.imu_until(max(m.t for _, m in imu) + 0.05)}
    for _, got in imu:
        want = expected[got.seq]
        assert got.t == want.t and got.names == want.names
        assert np.abs(got.quat - want.quat).max() < 1e-12


def test_looping_rig_phase_depends_on_the_wall_clock_only(data):
    now = 1.8e9 + 0.37
    rigs = [live_rig(data / "mocap" / DEFAULT_CLIP, data, seed=0, settings=RigSettings(),
                     now=start) for start in (now, now + 25.0)]   # different repetitions
    assert rigs[0].t0 != rigs[1].t0
    for rig, start in zip(rigs, (now, now + 25.0)):
        assert rig.t0 <= start < rig.t0 + rig.span and rig.t0 == clip_anchor(start, rig.span)
    t = now + 30.0 + np.array([0.0, 1.3, 7.9, 25.0])
    b0, b1 = (rig.bvh_time(t) for rig in rigs)
    assert np.abs(b0 - b1).max() < 1e-6
    assert (b0 >= rigs[0].bvh_start).all() and (b0 < rigs[0].bvh_end).all()
    assert np.array_equal(rigs[0].placement.camera_from_world, rigs[1].placement.camera_from_world)


# --- replay -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def recording(tmp_path_factory, data):
    out = tmp_path_factory.mktemp("replay") / "clip.rec"
    synthesize(data / "mocap" / DEFAULT_CLIP, out, data=data, seed=3, start=1.0, seconds=1.0,
               show_progress=False)
    return out


def _originals(path):
    """(kind, seq) -> original message, the first record's t_recv, the loop period,
    kind -> seq period."""
    reader = RecordingReader(path)
    records = list(reader)
    originals = {(key.split("/")[-2], msg.seq): msg for key, _, msg in read_messages(path)}
    t_recv = [r[1] for r in records]
    seq_periods = {kind: max(seq for k, seq in originals if k == kind) + 1
                   for kind in {k for k, _ in originals}}
    period = max(t_recv) - t_recv[0] + 1.0 / reader.meta["fps"]
    return originals, t_recv[0], period, seq_periods


@pytest.fixture(scope="module")
def replayed(recording):
    start_at = time.time() + 3.0
    with Listener(f"fpgw{os.getpid()}r") as lis:
        common = ["--source", "replay", "--recording", str(recording), "--start-at", str(start_at)]
        depth = lis.gateway("depth", *common, "--loop", "--name", "gwrd")
        imu = lis.gateway("imu", *common, "--name", "gwri")
        try:
            assert lis.wait_for("depth", "imu"), "no replayed messages"
            time.sleep(max(0.0, start_at + 2.6 - time.time()))
            info = lis.info("gwrd")
            imu_code = imu.wait(timeout=HANG_BOUND_S)   # no --loop: ends by itself
        finally:
            depth_code, _ = stop(depth, imu)
        yield lis, start_at, info, depth_code, imu_code


def _shifts(lis, kind, originals, seq_period, repetition):
    got = [(m.seq - repetition * seq_period, m) for _, m in lis.of(kind)
           if m.seq // seq_period == repetition]
    return np.array([m.t - originals[(kind, seq)].t for seq, m in got]), got


def test_replay_shifts_every_stamp_by_one_constant(replayed, recording):
    lis, start_at, info, depth_code, imu_code = replayed
    originals, t_first, _, seq_periods = _originals(recording)
    assert depth_code == 0 and imu_code == 0
    shift = start_at - t_first
    for kind in ("depth", "truth", "imu"):
        shifts, got = _shifts(lis, kind, originals, seq_periods[kind], 0)
        assert len(got) >= 20, kind
        assert np.abs(shifts - shift).max() < 1e-5, kind      # both gateways: one shift
        seqs = [seq for seq, _ in got]
        out_t = np.array([m.t for _, m in got])
        rec_t = np.array([originals[(kind, s)].t for s in seqs])
        assert np.abs(np.diff(out_t) - np.diff(rec_t)).max() < 1e-5, kind   # spacing kept
    seq_period = seq_periods["truth"]
    for _, m in lis.of("truth"):
        assert m.t_pub - m.t == pytest.approx(originals[("truth", m.seq % seq_period)].t_pub
                                              - originals[("truth", m.seq % seq_period)].t, abs=1e-5)
    assert info["stats"]["device"]["shift_s"] == pytest.approx(shift, abs=1e-6)


def test_replay_loop_keeps_time_and_seq_increasing(replayed, recording):
    lis, start_at, _, _, _ = replayed
    originals, t_first, period, seq_periods = _originals(recording)
    seq_period = seq_periods["depth"]
    shifts, got = _shifts(lis, "depth", originals, seq_period, 1)
    assert len(got) >= 10, "the second repetition did not play"
    assert np.abs(shifts - (start_at - t_first + period)).max() < 1e-5
    depth = [m for _, m in lis.of("depth")]
    assert all(b.t > a.t and b.seq > a.seq for a, b in zip(depth, depth[1:]))
    payload = {m.seq: m for m in depth}
    for seq, m in got[:5]:
        assert payload[seq + seq_period].data == originals[("depth", seq)].data


def test_replay_speed_rename_and_reencoding_in_process(recording):
    originals, t_first, _, seq_period = _originals(recording)
    source = ReplaySource(recording, ("depth", "truth"), speed=2.0, start_at=1000.0,
                          sensor="cam9", encoding="u16")
    source.open()
    waits, out = [], []
    with pytest.raises(SourceExhausted):
        while True:
            out += source.read(lambda s: waits.append(s) or True)
    assert [o.kind for o in out[:2]] == ["depth", "truth"] and {o.name for o in out} == {"cam9"}
    for o in out:
        m = schema.decode(o.payload)
        orig = originals[(o.kind, m.seq)]
        assert m.t == pytest.approx(1000.0 + (orig.t - t_first) / 2.0, abs=1e-9)
        assert (m.sensor if o.kind == "depth" else m.source) == "cam9"
        if o.kind == "depth":
            assert m.encoding == "u16" and m.data == orig.data
    assert len(out) == 2 * len([k for k in originals if k[0] == "depth"])


# --- cameras that are not there --------------------------------------------------------------------

FAKE_REALSENSE_EMPTY = """
class camera_info:
    serial_number = "serial_number"
class context:
    def query_devices(self):
        return []
"""

FAKE_OPENNI_EMPTY = """
def initialize(*args):
    pass
def unload():
    pass
class Device:
    @classmethod
    def enumerate_uris(cls):
        return []
"""

FAKE_OPENNI_NO_RUNTIME = """
def initialize(*args):
    raise RuntimeError("OpenNI2 could not be loaded: libOpenNI2.so: file does not exist")
"""


def _fake_modules(tmp_path, realsense=None, openni=None) -> dict:
    if realsense is not None:
        (tmp_path / "pyrealsense2.py").write_text(textwrap.dedent(realsense))
    if openni is not None:
        (tmp_path / "openni").mkdir()
        (tmp_path / "openni" / "__init__.py").write_text("")
        (tmp_path / "openni" / "openni2.py").write_text(textwrap.dedent(openni))
    return {**os.environ, "PYTHONPATH": str(tmp_path)}


def _run_gateway(argv, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.gateway", *argv,
                           *loopback_args(listen=free_port())],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=HANG_BOUND_S)


@pytest.mark.parametrize("source, fakes, message", [
    ("realsense", {}, "pyrealsense2 is not installed"),
    ("openni", {}, "openni is not installed"),
    ("realsense", {"realsense": FAKE_REALSENSE_EMPTY}, "no depth camera found"),
    ("openni", {"openni": FAKE_OPENNI_EMPTY}, "no depth camera found"),
    ("openni", {"openni": FAKE_OPENNI_NO_RUNTIME}, "OpenNI2 runtime cannot be loaded"),
])
def test_camera_sources_fail_clearly_without_camera_or_library(tmp_path, source, fakes, message):
    if not fakes:   # the libraries not there (pyrealsense2 is, for tests/test_realsense.py)
        for module in ("pyrealsense2", "openni"):
            (tmp_path / f"{module}.py").write_text(f"raise ImportError('No module named {module}')")
    env = _fake_modules(tmp_path, **fakes) if fakes else {**os.environ, "PYTHONPATH": str(tmp_path)}
    done = _run_gateway(["depth", "--source", source], env)
    assert done.returncode == 3, done.stderr
    assert message in done.stderr and "Traceback" not in done.stderr


def test_bad_arguments_exit_2_with_a_message(tmp_path):
    for argv, message in ((["depth", "--source", "replay"], "needs --recording"),
                          (["depth", "--source", "replay", "--recording", str(tmp_path / "x.rec")],
                           "not found"),
                          (["imu", "--source", "xsens"], "needs --port"),
                          (["imu", "--source", "serial", "--port", "x", "--map", "0=hand"],
                           "not an IMU name"),
                          (["imu", "--source", "synthetic", "--rate", "10"], "rate_hz")):
        done = _run_gateway(argv)
        assert done.returncode == 2 and message in done.stderr, (argv, done.stderr)
        assert "Traceback" not in done.stderr


FAKE_REALSENSE_STREAMING = """
import numpy as np

class camera_info:
    serial_number = "serial_number"
class stream:
    depth = "depth"
class format:
    z16 = "z16"

class _Device:
    def get_info(self, what):
        return "123456"
    def first_depth_sensor(self):
        return self
    def get_depth_scale(self):
        return 0.00025

class _Intrinsics:
    width, height, fx, fy, ppx, ppy = 64, 48, 60.5, 61.5, 31.25, 23.75

class _Profile:
    def get_device(self):
        return _Device()
    def get_stream(self, kind):
        return self
    def as_video_stream_profile(self):
        return self
    def get_intrinsics(self):
        return _Intrinsics()

class _Frame:
    def __init__(self, k):
        self.image = (np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) + k)
    def __bool__(self):
        return True
    def get_depth_frame(self):
        return self
    def get_data(self):
        return self.image

class context:
    def query_devices(self):
        return [_Device()]

class config:
    def enable_device(self, serial):
        self.serial = serial
    def enable_stream(self, kind, width, height, fmt, fps):
        assert (kind, width, height, fmt, fps) == ("depth", 64, 48, "z16", 30)

class pipeline:
    def __init__(self, ctx):
        self.k = 0
    def start(self, config):
        return _Profile()
    def wait_for_frames(self, timeout_ms):
        import time
        time.sleep(1 / 30)
        self.k += 1
        return _Frame(self.k)
    def stop(self):
        pass
"""


def test_realsense_frames_are_published_with_the_camera_intrinsics(tmp_path):
    """The RealSense code path against a stand-in module of the same API."""
    env = _fake_modules(tmp_path, realsense=FAKE_REALSENSE_STREAMING)
    with Listener(f"fpgw{os.getpid()}c") as lis:
        proc = lis.gateway("depth", "--source", "realsense", "--resolution", "64x48",
                           "--device", "123456", "--encoding", "u16", env=env)
        try:
            assert lis.wait_for("depth")
        finally:
            assert stop(proc) == [0]
    frames = [m for _, m in lis.of("depth")]
    f = frames[-1]
    assert (f.sensor, f.width, f.height, f.scale, f.encoding) == ("realsense0", 64, 48, 0.00025, "u16")
    assert (f.fx, f.fy, f.cx, f.cy) == (60.5, 61.5, 31.25, 23.75)
    base = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)
    assert np.array_equal(f.image_u16() - base, np.full((48, 64), f.image_u16()[0, 0], np.uint16))
    assert [m.seq for m in frames] == sorted(m.seq for m in frames)
