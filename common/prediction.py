"""Constant-velocity prediction of a pose: what a VR-style client needs to show a
pose at its display time rather than the depth frame's capture time.

The tracker sends each joint's velocity and angular velocity, from the
difference of its last two poses (:func:`joint_velocities`) smoothed over the
frames before (:func:`smoothed`); a client moves the joints on by them
(:func:`extrapolate`).  The angular velocity ω is a
global rotation vector per second: q(t + Δ) = exp(ω Δ) ⊗ q(t).
"""
from __future__ import annotations

import numpy as np

from common import quat

MAX_GAP_S = 0.25   # an older previous pose says nothing of the velocity now
# Each new frame-to-frame velocity weighs this much against the estimate before: the
# tracking's per-frame jitter (a few mm) makes a raw difference at 30 Hz noisy, and 0.5
# cuts its variance to a third for about one frame of lag.
SMOOTHING = 0.5


def joint_velocities(p0: np.ndarray, q0: np.ndarray, t0: float, p1: np.ndarray,
                     q1: np.ndarray, t1: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(velocity (J, 3) m/s, angular velocity (J, 3) rad/s) from the pose at t0 to the
    one at t1 (positions (J, 3), global rotations (J, 4)); None when t1 - t0 is not in
    (0, MAX_GAP_S]."""
    dt = t1 - t0
    if not 0.0 < dt <= MAX_GAP_S:
        return None
    turn = quat.to_rotvec(quat.mul(q1, quat.conj(q0)))
    return (np.asarray(p1) - np.asarray(p0)) / dt, turn / dt


def smoothed(before: tuple | None, now: tuple | None, alpha: float = SMOOTHING
             ) -> tuple | None:
    """(velocity, angular velocity) ``now`` blended with the estimate ``before``
    (exponential smoothing; either None: ``now`` as it is)."""
    if before is None or now is None:
        return now
    return tuple(alpha * n + (1 - alpha) * b for n, b in zip(now, before))


def extrapolate(positions: np.ndarray, rotations: np.ndarray, velocity: np.ndarray,
                angular_velocity: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The pose ``dt`` seconds later at constant (angular) velocity."""
    p = np.asarray(positions) + np.asarray(velocity) * dt
    q = quat.mul(quat.from_rotvec(np.asarray(angular_velocity) * dt), rotations)
    return p, quat.normalize(q)
