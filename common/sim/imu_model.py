"""IMU model: six orientation sensors with their own clock, like Xsens MTx.

Reading of sensor b at time t (all rotations unit quaternions, ``∘`` = Hamilton
product, right-most applied first):

    q_S,b(t) = H_b(t) ∘ W ∘ G_b(t) ∘ M_b ∘ E_b ∘ J_b(t)

- G_b(t): camera-space global rotation of the sensor's bone (the caller's
  motion), M_b the nominal mount (common.sensors.MOUNTS);
- W: +90° about camera x, camera space (+y up) -> a z-up frame;
- E_b: fixed mounting error, uniform random axis, angle uniform in
  [0, mount_error_deg];
- J_b(t): white orientation noise, rotation vector ~ N(0, (jitter/√3)² I),
  so its rms angle is jitter_deg;
- H_b(t): rotation about +z by ψ0 + ρ_b·(t - t_start) + w_b(t): a heading
  offset ψ0 shared by all sensors (uniform random unless given), a linear
  drift ρ_b ~ N(0, drift_deg_per_min) per sensor and a per-sensor random walk
  w_b with rms walk_deg_per_sqrt_s·√(t - t_start).

Clock: the sensor samples at rate_hz·(1 + ε), ε uniform in ±clock_ppm, the
first sample a random phase in [0, 1/rate_hz) after t_start.  Readings are
stamped as a gateway does that counts samples at the nominal rate from the
first one's arrival: stamp_k = t_0 + k / rate_hz, so stamps slowly walk away
from the true sampling times t_k = t_0 + k / (rate_hz·(1 + ε)).  A reading is
lost with probability ``dropout`` per sensor: its ok flag is false and its
quaternion repeats that sensor's last delivered one (identity before any).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtri

from common import quat
from common.sensors import (IMU_BONE_INDEX, IMU_NAMES, MOUNTS, MetaParams, SensorModelError,
                            is_number, require)
from common.skeleton import JOINTS

W_CAMERA_TO_IMU: np.ndarray = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), math.pi / 2)
_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class ImuParams(MetaParams):
    rate_hz: float = 100.0              # Xsens MTx default output rate
    clock_ppm: float = 50.0             # largest sensor clock rate error
    heading_offset: float | None = None  # rad, ψ0; None: uniform random in [-π, π)
    mount_error_deg: float = 5.0        # largest mounting error angle (a sensor strapped on
                                        #   at any angle: up to 180)
    drift_deg_per_min: float = 2.0      # std of the per-sensor linear heading drift
    walk_deg_per_sqrt_s: float = 0.05   # heading random walk
    jitter_deg: float = 0.7             # rms angle of white orientation noise
    dropout: float = 0.0                # probability a single reading is lost

    def __post_init__(self):
        name = type(self).__name__
        require(is_number(self.rate_hz) and 60.0 <= self.rate_hz <= 2000.0,
                f"{name}.rate_hz must be in [60, 2000] Hz, got {self.rate_hz!r}")
        require(is_number(self.clock_ppm) and 0.0 <= self.clock_ppm <= 10000.0,
                f"{name}.clock_ppm must be in [0, 10000], got {self.clock_ppm!r}")
        require(self.heading_offset is None or is_number(self.heading_offset),
                f"{name}.heading_offset must be a number (rad) or None, got {self.heading_offset!r}")
        require(is_number(self.mount_error_deg) and 0.0 <= self.mount_error_deg <= 180.0,
                f"{name}.mount_error_deg must be in [0, 180], got {self.mount_error_deg!r}")
        for key in ("drift_deg_per_min", "walk_deg_per_sqrt_s"):
            value = getattr(self, key)
            require(is_number(value) and value >= 0.0, f"{name}.{key} must be >= 0, got {value!r}")
        require(is_number(self.jitter_deg) and 0.0 <= self.jitter_deg <= 30.0,
                f"{name}.jitter_deg must be in [0, 30], got {self.jitter_deg!r}")
        require(is_number(self.dropout) and 0.0 <= self.dropout < 1.0,
                f"{name}.dropout must be a probability in [0, 1), got {self.dropout!r}")


@dataclass(frozen=True)
class ImuReadings:
    """K bundles of readings of the six sensors (IMU_NAMES order)."""

    t: np.ndarray       # (K,) stamps on the host clock, s
    t_true: np.ndarray  # (K,) when the sensor really sampled, s
    quat: np.ndarray    # (K, 6, 4) q_S, unit
    ok: np.ndarray      # (K, 6) bool

    @property
    def names(self) -> tuple[str, ...]:
        return IMU_NAMES


class ImuSensorModel:
    """One body's six IMUs from t_start on; call ``read_until`` repeatedly for a live stream.

    Every random quantity comes from ``rng``: the fixed ones here, the
    per-reading ones in order of the readings, so reading in chunks gives the
    same stream as reading at once.
    """

    def __init__(self, params: ImuParams | None, rng: np.random.Generator, t_start: float):
        self.params = params if params is not None else ImuParams()
        if not isinstance(self.params, ImuParams):
            raise SensorModelError("ImuSensorModel needs an ImuParams")
        if not isinstance(rng, np.random.Generator):
            raise SensorModelError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        require(is_number(t_start), f"t_start must be a number (s), got {t_start!r}")
        p = self.params
        self._rng = rng
        self.t_start = float(t_start)
        drawn_heading = rng.uniform(-math.pi, math.pi)  # drawn even when given: same stream after it
        self.heading_offset = float(drawn_heading if p.heading_offset is None else p.heading_offset)
        self.rate_error = float(rng.uniform(-1.0, 1.0) * p.clock_ppm * 1e-6)
        self.t0 = self.t_start + float(rng.uniform(0.0, 1.0)) / p.rate_hz
        axes = rng.standard_normal((len(IMU_NAMES), 3))
        angles = np.radians(p.mount_error_deg) * rng.uniform(0.0, 1.0, len(IMU_NAMES))
        self.mount_errors = quat.from_axis_angle(axes, angles)
        self.drift_rates = np.radians(p.drift_deg_per_min) / 60.0 * rng.standard_normal(len(IMU_NAMES))
        self._next = 0
        self._t_last = self.t_start
        self._walk = np.zeros(len(IMU_NAMES))
        self._held = np.tile(quat.IDENTITY, (len(IMU_NAMES), 1))

    def realised_meta(self) -> dict:
        """The random draws fixed for this stream, for a recording's header."""
        return {"heading_offset": self.heading_offset,
                "clock_rate_error_ppm": self.rate_error * 1e6,
                "first_sample": self.t0 - self.t_start,
                "mount_errors": self.mount_errors.round(9).tolist(),
                "drift_deg_per_min": np.degrees(self.drift_rates * 60.0).round(9).tolist()}

    def read_until(self, t_end: float,
                   global_rot_at: Callable[[np.ndarray], np.ndarray]) -> ImuReadings:
        """All readings not yet returned whose true sampling time is before t_end."""
        require(is_number(t_end), f"t_end must be a number (s), got {t_end!r}")
        p = self.params
        period = 1.0 / (p.rate_hz * (1.0 + self.rate_error))
        count = max(0, math.ceil((t_end - self.t0) / period)) if t_end > self.t0 else 0
        k = np.arange(self._next, max(count, self._next), dtype=np.float64)
        t_true = self.t0 + k * period
        keep = t_true < t_end  # ceil may round up by one at the boundary
        k, t_true = k[keep], t_true[keep]
        n = len(IMU_NAMES)
        if k.size == 0:
            return ImuReadings(np.zeros(0), np.zeros(0), np.zeros((0, n, 4)), np.zeros((0, n), bool))
        g = np.asarray(global_rot_at(t_true), dtype=np.float64)
        if g.shape != (k.size, len(JOINTS), 4):
            raise SensorModelError(f"global_rot_at returned shape {g.shape}, "
                                   f"expected ({k.size}, {len(JOINTS)}, 4) for {k.size} times")
        draws = self._rng.standard_normal((k.size, n, 5))  # 3 jitter, 1 walk, 1 dropout
        q = self._readings(g, t_true, draws)
        ok = draws[..., 4] >= ndtri(p.dropout)
        q = self._hold_lost(q, ok)
        self._next = int(k[-1]) + 1
        return ImuReadings(self.t0 + k / p.rate_hz, t_true, q, ok)

    def _readings(self, g: np.ndarray, t_true: np.ndarray, draws: np.ndarray) -> np.ndarray:
        p = self.params
        dt = np.diff(np.concatenate([[self._t_last], t_true]))
        steps = np.radians(p.walk_deg_per_sqrt_s) * np.sqrt(dt)[:, None] * draws[..., 3]
        walk = self._walk + np.cumsum(steps, axis=0)
        self._walk, self._t_last = walk[-1], float(t_true[-1])
        heading = self.heading_offset + self.drift_rates * (t_true - self.t_start)[:, None] + walk
        jitter = quat.from_rotvec(np.radians(p.jitter_deg) / math.sqrt(3.0) * draws[..., :3])
        body = quat.mul(g[:, IMU_BONE_INDEX], quat.mul(MOUNTS, self.mount_errors))
        q = quat.mul(quat.from_axis_angle(_Z, heading), quat.mul(W_CAMERA_TO_IMU, body))
        return quat.normalize(quat.mul(q, jitter))

    def _hold_lost(self, q: np.ndarray, ok: np.ndarray) -> np.ndarray:
        if ok.all():
            self._held = q[-1].copy()
            return q
        out = np.concatenate([self._held[None], q])
        okp = np.concatenate([np.ones((1, ok.shape[1]), bool), ok])
        # index of the latest delivered reading at or before each row
        idx = np.maximum.accumulate(np.where(okp, np.arange(len(okp))[:, None], 0), axis=0)
        out = np.take_along_axis(out, idx[..., None], axis=0)[1:]
        self._held = out[-1].copy()
        return out


def simulate(params: ImuParams | None, global_rot_at: Callable[[np.ndarray], np.ndarray],
             t_start: float, t_end: float, rng: np.random.Generator) -> tuple[ImuReadings, ImuSensorModel]:
    """Readings with true times in [t_start, t_end), and the model (for its realised draws)."""
    model = ImuSensorModel(params, rng, t_start)
    return model.read_until(t_end, global_rot_at), model
