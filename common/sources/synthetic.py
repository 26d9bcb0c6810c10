"""The live synthetic rig: a mocap clip looping on the wall clock.

Two gateways started separately (depth and IMU, maybe on different hosts
with synchronised clocks) must render the same motion at the same instant.
So the clip's phase is a function of the UNIX time alone: the clip (its
valid frames, from the first after the T-pose to the last) repeats with
period ``span = bvh_end - bvh_start`` since the epoch, and host time t shows
BVH time ``bvh_start + (t mod span)``.  The rig's t0 is the start of the
current repetition, ``floor(now / span) * span``; the sensor models (noise,
IMU heading offset, mounting errors) come from ``seed``, the placement from
the clip alone, so the same ``--bvh`` and ``--seed`` give the same scene.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from common.body import BodyError, BodyModel
from common.bvh import BvhError
from common.motion import MotionError, load_motion
from common.sensors import SensorModelError
from common.sim.imu_model import ImuParams
from common.sim.rig import RigSettings, SyntheticRig
from common.sources import SourceError


class LoopingRig(SyntheticRig):
    """A SyntheticRig whose clip repeats: BVH time = bvh_start + ((t - t0) mod span)."""

    @property
    def span(self) -> float:
        return self.bvh_end - self.bvh_start

    def bvh_time(self, t_host) -> np.ndarray:
        return self.bvh_start + np.mod(np.asarray(t_host, dtype=np.float64) - self.t0, self.span)

    def summary(self) -> dict:
        """What a gateway's info reply shows: enough to rebuild this rig elsewhere."""
        return {"bvh": self.motion.name, "seed": self.seed, "t0": self.t0,
                "bvh_start": self.bvh_start, "bvh_end": self.bvh_end, "span_s": self.span}


def clip_anchor(now: float, span: float) -> float:
    """Start of the clip repetition running at UNIX time ``now``."""
    return math.floor(now / span) * span


def live_rig(bvh: Path, data: Path, *, seed: int, settings: RigSettings,
             imu: ImuParams | None = None, now: float | None = None) -> LoopingRig:
    """The looping rig of ``bvh`` anchored on the wall clock (see the module docstring)."""
    try:
        motion = load_motion(bvh)
        span = float(motion.times[-1] - motion.times[0])
        if span < 1.0 / settings.fps:
            raise SourceError(f"{bvh}: the clip is too short to loop ({span:.3f} s)")
        return LoopingRig(motion, BodyModel.load("render", data=data), seed=seed,
                          bvh_start=float(motion.times[0]), bvh_end=float(motion.times[-1]),
                          t0=clip_anchor(time.time() if now is None else now, span),
                          settings=settings, imu=imu)
    except (BvhError, MotionError, BodyError, SensorModelError) as exc:
        raise SourceError(str(exc)) from None

