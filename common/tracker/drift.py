"""IMU heading drift corrected from the depth fit (beyond the paper).

An IMU's orientation filter knows down from gravity but its heading only by
integrating the gyroscope (and a magnetometer indoors is no help): the
heading drifts, ~1-2°/min for a calibrated Xsens, tens of degrees per minute
for a hobby tracker, differently for every sensor.  t0 aligned the IMU frame
with the camera once; after it a drifting sensor turns its limb about the
vertical.

Each corrected sensor b (DriftParams.sensors: the forearms and lower legs)
keeps a heading offset δ_b about the IMU frame's vertical z and the tracker
reads q'_b = Rz(δ_b) ∘ q_S,b everywhere (lookup, the IMU term).  After a frame whose depth fit sees the
sensor's body part, the reading the fitted bone implies is
v_b = A⁻¹ ∘ R_b ∘ M_b (A the t0 alignment, R_b the bone's camera-space
rotation, M_b its mount), and

    e_b = twist_z(v_b ∘ q'_b⁻¹)   (the heading the fit and the sensor disagree by)
    δ_b ← δ_b + (Δt / τ) · clip(e_b, ±e_max)

for the sensors the fit holds by their whole orientation (the lower legs;
the root and head, were they corrected); a forearm, which the IMU term holds by its direction only (its twist
follows the elbow), gives the angle between the horizontal parts of the two
bone axes instead, and nothing while it points within 30° of vertical.

Where the depth says nothing about a bone's heading (a straight leg's
twist), the fit follows the sensor and e_b is ~0, so nothing moves; where it
does, δ_b follows the disagreement over τ.  The fit itself is pulled
towards the sensor by the IMU term, so one frame's e_b is only part of the
drift; the integral still settles where fit and sensor agree.  e_max keeps a
frame with a wrong fit (an arm on the wrong side) from yanking a sensor.

Off by default (TrackerSettings.drift = None; ``--drift-correction`` turns it
on): with a sensor drifting tens of degrees a minute it takes a third to a
half of the heading error out, but at an Xsens-like 2°/min it leaves the
readings as they were and the benchmark's mean error a few mm worse
(docs/benchmark.md, "IMU heading drift").
See docs/tracker_stages.md, "IMU heading drift".
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common import quat
from common.sensors import BONE_AXIS, IMU_NAMES, MOUNTS

_Z = np.array([0.0, 0.0, 1.0])
MIN_LEVEL = 0.5   # the horizontal part of a unit bone axis that shows its heading (30°)
# The body part (common.body_mesh.PARTS) whose visibility says the fit sees a sensor's bone.
SENSOR_PARTS: dict[str, str] = {"root": "body", "larm": "larm", "rarm": "rarm",
                                "lleg": "lleg", "rleg": "rleg", "head": "body"}


@dataclass(frozen=True)
class DriftParams:
    time_constant_s: float = 0.5   # τ: a steady disagreement is taken up over this time
                                   #   (the fit follows the sensor part of the way, so the
                                   #   loop's own time constant is several τ)
    max_residual_deg: float = 10.0  # e_max: one frame's disagreement counts at most this much
    min_visibility: float = 0.3    # V_b of the sensor's part for the fit to count
    # The sensors corrected.  Not the root: the fit's trunk heading is the depth's
    # weakest estimate (with it corrected, the root reading drifted 11-16° from the
    # truth in 7-20 s at 2°/min), and not the head, a near-sphere to the camera.
    sensors: tuple[str, ...] = ("larm", "rarm", "lleg", "rleg")

    def __post_init__(self):
        for name in ("time_constant_s", "max_residual_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"DriftParams.{name} must be positive, got {v!r}")
        if not set(self.sensors) <= set(IMU_NAMES):
            raise ValueError(f"DriftParams.sensors must be among {IMU_NAMES}, got {self.sensors!r}")
        if not 0.0 <= self.min_visibility <= 1.0:
            raise ValueError(f"DriftParams.min_visibility must be in [0, 1], "
                             f"got {self.min_visibility!r}")


def twist_angle(q: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The angle (rad, in (-π, π]) of the twist of rotations q (…, 4) about unit ``axis``
    (swing-twist decomposition)."""
    q = quat.canonical(np.asarray(q, dtype=np.float64))
    return 2.0 * np.arctan2(q[..., 1:] @ axis, q[..., 0])


class HeadingCorrection:
    """Per-sensor heading offsets δ (IMU_NAMES order) kept from the depth fit."""

    def __init__(self, params: DriftParams = DriftParams()):
        if not isinstance(params, DriftParams):
            raise TypeError(f"need a DriftParams, got {type(params).__name__}")
        self.params = params
        self.offset = np.zeros(len(IMU_NAMES))   # δ_b, rad
        self._corrected = np.array([n in params.sensors for n in IMU_NAMES])
        self._rot = np.tile(quat.IDENTITY, (len(IMU_NAMES), 1))

    def reset(self) -> None:
        self.offset[:] = 0.0
        self._rot[:] = quat.IDENTITY

    def apply(self, readings: np.ndarray) -> np.ndarray:
        """q' = Rz(δ_b) ∘ q_S,b for readings (6, 4) in the IMU frame."""
        return quat.mul(self._rot, readings)

    def update(self, corrected: np.ndarray, bone_rot: np.ndarray, alignment: np.ndarray,
               seen: np.ndarray, whole: np.ndarray, dt: float) -> np.ndarray:
        """One frame's fit: ``corrected`` the readings as :meth:`apply` gave them (6, 4),
        ``bone_rot`` the fitted pose's camera-space rotations of the sensors' bones
        (6, 4), ``alignment`` the t0 alignment A, ``seen`` (6,) which sensors' parts
        the fit sees, ``whole`` (6,) which sensors the fit holds by their whole
        orientation (the others by their bone's direction, as the IMU term does),
        ``dt`` s since the last update.  Returns the residuals e_b (rad; 0 where not
        counted)."""
        virtual = quat.mul(quat.mul(quat.conj(alignment), bone_rot), MOUNTS)
        e, usable = residuals(corrected, virtual, whole)
        e = np.where(seen & usable & self._corrected, e, 0.0)
        limit = math.radians(self.params.max_residual_deg)
        gain = min(1.0, max(dt, 0.0) / self.params.time_constant_s)
        self.offset = np.mod(self.offset + gain * np.clip(e, -limit, limit) + math.pi,
                             2 * math.pi) - math.pi
        self._rot = quat.from_axis_angle(_Z, self.offset)
        return e


def residuals(measured: np.ndarray, fitted: np.ndarray, whole: np.ndarray):
    """Heading (about the IMU frame's z) from measured to fitted readings (6, 4), and
    whether each is usable.  A ``whole`` sensor: the twist of the rotation between
    them.  Otherwise the angle between the bone axes' horizontal parts: the fit holds
    such a bone by its direction only, so its twist about the bone says nothing,
    and a bone within 30° of vertical shows no heading."""
    twist = twist_angle(quat.mul(fitted, quat.conj(measured)), _Z)
    m = quat.rotate(measured, BONE_AXIS)
    f = quat.rotate(fitted, BONE_AXIS)
    axis = np.arctan2(m[:, 0] * f[:, 1] - m[:, 1] * f[:, 0], m[:, 0] * f[:, 0] + m[:, 1] * f[:, 1])
    level = np.minimum(np.hypot(m[:, 0], m[:, 1]), np.hypot(f[:, 0], f[:, 1])) >= MIN_LEVEL
    whole = np.asarray(whole, dtype=bool)
    return np.where(whole, twist, axis), whole | level
