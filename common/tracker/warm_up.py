"""Every numba kernel a tracker runs, compiled before live work (docs/tracker_service.md).

On a fresh machine numba's cache is empty, and the first frame through each
kernel compiles it: tens of seconds on two busy cores, during which a live
tracker drops every frame.  So the tracker service, before it announces
itself (liveliness token and info mean "ready"), tracks a short synthetic
sequence of the embedded default clip with a throwaway tracker of its own
factory: every stage runs, before and after the t0 alignment, and so do the
poses made without depth (IMU-only, held).  ``cache=True`` keeps what was
compiled for the next start, which then takes about a second here.
"""
from __future__ import annotations

import hashlib
import multiprocessing
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from common import config
from common.motion import load_motion
from common.sim.rig import RigSettings, SyntheticRig
from common.tracker.calibrating import Calibrating
from common.tracker.calibration import CalibrationParams, CalibrationWindow, calibrate
from common.tracker.factory import TrackerFactory
from common.tracker.session import TrackingSession

WARM_UP_SECONDS = 1.5     # of the default clip: the t0 alignment happens within it
MIN_TRACKED = 5           # frames after t0 (the IMU variants' other code path)
# The actor calibration at its smallest: two frames, one step, one LM iteration.
_ONE_STEP = CalibrationParams(seconds=0.2, n_frames=2, min_frames=1, steps=(0.1,),
                              max_moves=1, n_iter=1, min_visibility=0.0)


@dataclass(frozen=True)
class WarmUpReport:
    frames: int
    states: dict
    seconds: float

    def to_info(self) -> dict:
        return {"frames": self.frames, "states": self.states, "seconds": round(self.seconds, 2)}


def warm_up(make: TrackerFactory, data: Path, seconds: float = WARM_UP_SECONDS,
            calibrating: Calibrating | None = None) -> WarmUpReport:
    """Track ``seconds`` of the default clip (rendered with the tracker's own mesh, in
    a Kinect's intrinsics) through a throwaway tracker of ``make``; more frames, up to
    twice as many, while fewer than MIN_TRACKED were tracked after t0.  With
    ``calibrating`` (a tracker that will calibrate its actor) a one-step actor
    calibration on two of those frames compiles that stage's kernels too."""
    began = time.perf_counter()
    motion = load_motion(config.resolve_bvh(config.DEFAULT_CLIP, data))
    start = float(motion.times[0])
    rig = SyntheticRig(motion, make.fitted.model, seed=0, bvh_start=start,
                       bvh_end=start + 2 * seconds, t0=0.0, settings=RigSettings(encoding="u16"))
    session = TrackingSession(make(rig.intr), "warm-up", clock=lambda: 0.0)
    states: Counter = Counter()
    window = CalibrationWindow(_ONE_STEP)
    frames = int(seconds * rig.settings.fps)
    for k in range(2 * frames):
        if k >= frames and states["tracking"] >= MIN_TRACKED:
            break
        depth, _ = rig.frame(k)
        for bundle in rig.imu_until(depth.t):
            session.on_imu(bundle)
        _, result = session.on_depth(depth)
        states[result.state] += 1
        if calibrating is not None and result.trace.segmentation is not None:
            seg = session.tracker.segmenter.with_attached(result.trace.segmentation)
            window.offer(depth.t, seg, depth.image_u16(), depth.scale, result.params,
                         result.visibility)
    session.imu_only(depth.t, depth.t)
    session.held(depth.t)
    if calibrating is not None and window.frames:
        calibrate(window.frames, calibrating.body, calibrating.template, rig.intr, _ONE_STEP)
    return WarmUpReport(sum(states.values()), dict(states), time.perf_counter() - began)


# --- compiling in a child process ------------------------------------------------------

def compiled_stamp(cache: Path, tag: str) -> Path:
    """The file that says this machine's numba cache holds what a warm-up of ``tag``
    compiles: keyed by the sources of the compiled code, numba's and Python's version."""
    import numba
    digest = hashlib.sha1(f"{numba.__version__} {sys.version} {tag}".encode())
    root = Path(__file__).resolve().parent.parent
    for path in sorted((*root.glob("kernels/*.py"), *root.glob("tracker/*.py"))):
        digest.update(path.read_bytes())
    return cache / f"compiled-{digest.hexdigest()[:16]}.stamp"


def compile_first(stamp: Path, target, *args) -> bool:
    """On a cold numba cache (no ``stamp``), run ``target(*args)`` (a warm-up) in a
    child process first: it compiles every kernel into the on-disk cache, and the
    compiler's memory (LLVM keeps 100-150 MB) goes with the child, so this process
    then loads compiled code only.  Returns whether it ran; a failed child is no
    error (this process then compiles as before)."""
    if stamp.exists():
        return False
    child = multiprocessing.get_context("spawn").Process(target=target, args=args,
                                                         name="fusepose-compile")
    child.start()
    child.join()
    if child.exitcode == 0:
        stamp.touch()
    return True
