"""A BVH clip placed in front of the simulated Kinect -> a recording of depth, IMU and
truth messages (``fusepose synth``, ``fusepose demo --offline``, the tests)."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.body import BodyModel
from common.body_shape import AVERAGE, BodyShape
from common.bvh import BvhError
from common.motion import MotionError, load_motion
from common.preview import save_depth_preview
from common.progress import Progress
from common.sim.depth_model import KinectParams
from common.sim.imu_model import ImuParams
from common.sim.rig import DEPTH_TRANSPORT_S, IMU_TRANSPORT_S, RigSettings, SyntheticRig
from common.wire import schema
from common.wire.recording import RecordingWriter

PREVIEW_FRAMES = 6


class SynthError(RuntimeError):
    """A synth request that cannot be carried out (bad window, bad clip)."""


@dataclass
class SynthReport:
    path: Path
    frames: int
    imu_bundles: int
    seconds: float
    wall_s: float
    bytes: int
    mean_in_view: float
    frames_in_view: int  # frames with in_view >= 0.9

    @property
    def fps(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def mb_per_minute(self) -> float:
        return self.bytes / 1e6 / self.seconds * 60.0 if self.seconds > 0 else 0.0

    def format(self) -> str:
        return (f"{self.path}: {self.frames} depth frames ({self.seconds:.2f} s), "
                f"{self.imu_bundles} IMU bundles, {self.frames_in_view}/{self.frames} frames "
                f"in view (mean in_view {self.mean_in_view:.2f}); {self.fps:.1f} frames/s, "
                f"{self.mb_per_minute:.0f} MB per minute")


def _bvh_label(path: Path, data: Path) -> str:
    try:
        return path.resolve().relative_to((data / "mocap").resolve()).as_posix()
    except ValueError:
        return path.name


def synthesize(bvh: Path, output: Path, *, data: Path, seed: int = 0,
               start: float | None = None, seconds: float | None = None,
               fps: float = 30.0, preview: Path | None = None, shape: BodyShape = AVERAGE,
               depth_noise: float = 1.0, imu: ImuParams | None = None,
               show_progress: bool | None = None) -> SynthReport:
    try:
        motion = load_motion(bvh)
    except (BvhError, MotionError) as exc:
        raise SynthError(str(exc)) from None
    first, last = float(motion.times[0]), float(motion.times[-1])
    start = first if start is None else float(start)
    if not (first <= start <= last):
        raise SynthError(f"--start {start:.3f} s is outside the clip's motion "
                         f"[{first:.3f}, {last:.3f}] s")
    end = last if seconds is None else min(last, start + float(seconds))
    frames = int(math.floor((end - start) * fps + 1e-9)) + 1
    if not (math.isfinite(depth_noise) and depth_noise >= 0):
        raise SynthError(f"--depth-noise must be a factor >= 0, got {depth_noise!r}")
    kinect = KinectParams(disparity_sigma=KinectParams().disparity_sigma * depth_noise)
    rig = SyntheticRig(motion, BodyModel.load("render", data=data, shape=shape), seed=seed,
                       bvh_start=start, bvh_end=end, t0=math.floor(time.time()),
                       settings=RigSettings(fps=fps), kinect=kinect, imu=imu)
    meta = {"bvh": _bvh_label(bvh, data), **rig.meta(), "frames": frames,
            "source": "fusepose synth"}
    depth_key = f"fusepose/depth/{rig.settings.depth_sensor}"
    truth_key = f"fusepose/truth/{rig.settings.depth_sensor}"
    imu_key = f"fusepose/imu/{rig.settings.imu_sensor}"
    shown = set(np.linspace(0, frames - 1, min(PREVIEW_FRAMES, frames)).round().astype(int))
    if preview is not None:
        preview.mkdir(parents=True, exist_ok=True)
    in_view, n_imu = [], 0
    began = time.perf_counter()
    with RecordingWriter(output, meta, flush_every=16) as rec, \
            Progress(frames, "synth", enabled=show_progress) as bar:
        for k in range(frames):
            t = rig.frame_time(k)
            for bundle in rig.imu_until(t):
                rec.write(imu_key, bundle.t + IMU_TRANSPORT_S, schema.encode(bundle))
                n_imu += 1
            depth, truth = rig.frame(k)
            rec.write(depth_key, t + DEPTH_TRANSPORT_S, schema.encode(depth))
            rec.write(truth_key, t + DEPTH_TRANSPORT_S, schema.encode(truth))
            in_view.append(truth.in_view)
            if preview is not None and k in shown:
                save_depth_preview(preview / f"frame_{k:05d}.png", depth.metres(), rig.intr,
                                   truth.position, truth.parents,
                                   f"{meta['bvh']}  body {shape.label()}  frame {k}  "
                                   f"t={start + k / fps:.2f} s  "
                                   f"in_view {truth.in_view:.2f}")
            bar.update()
    wall = time.perf_counter() - began
    iv = np.asarray(in_view)
    return SynthReport(path=output, frames=frames, imu_bundles=n_imu,
                       seconds=frames / fps, wall_s=wall, bytes=output.stat().st_size,
                       mean_in_view=float(iv.mean()), frames_in_view=int((iv >= 0.9).sum()))
