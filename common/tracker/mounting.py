"""Each IMU's mounting rotation, from depth fits of the calibration frames.

A reading is q_S,b(t) = C ∘ G_b(t) ∘ M_b ∘ E_b (common.sim.imu_model without
its noise and drift): G_b(t) the bone's camera-space rotation, M_b the
nominal mount (common.sensors.MOUNTS), E_b how the sensor is really strapped
on, relative to M_b, and C the rotation from camera space into the IMUs'
shared frame.  Gravity fixes all of C but its heading ψ: C = R_z(ψ) ∘ C0,
C0 the shortest arc taking the floor's normal (camera space) onto the IMUs'
+z.  For a given ψ each frame gives E_b directly,

    Y_b(t) = M_b⁻¹ ∘ G_b(t)⁻¹ ∘ C⁻¹ ∘ q_S,b(t),

and E_b is their mean (the principal eigenvector of Σ_t Y Yᵀ, which
maximises Σ_t ⟨E_b, Y_b(t)⟩²).  ψ is what makes the six sensors' Y_b(t)
agree best over the frames: a wrong ψ turns every bone about the vertical
by the same angle, which a fixed E_b absorbs only while the bone keeps its
orientation to the vertical, so the frames' variety of bone tilts tells ψ.
A 1° grid over ψ, then a 0.05° one around its best.

With Ê_b known the tracker reads q_S,b ∘ Ê_b⁻¹, which is what a sensor on
its nominal mount would read, and maps it to camera space with A = C⁻¹.
See docs/tracker_stages.md, "Sensors strapped on at any angle".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import quat
from common.sensors import IMU_NAMES, MOUNTS

_IMU_UP = np.array([0.0, 0.0, 1.0])
COARSE_DEG = 1.0
FINE_DEG = 0.05
# A bone's fitted rotation is good to a few degrees or wrong by tens (another
# minimum of the depth fit): a frame this far from the mean weighs a quarter.
ROBUST_DEG = 20.0
ROBUST_ROUNDS = 4


class MountingError(ValueError):
    """Input the mounting estimate cannot use."""


@dataclass(frozen=True)
class MountEstimate:
    mounts: np.ndarray      # (6, 4) Ê_b, IMU_NAMES order (identity where none was measured)
    alignment: np.ndarray   # (4,) A = C⁻¹: IMU frame -> camera space, for corrected readings
    residual_deg: np.ndarray  # (6,) robust rms rotation angle of the frames' Y_b(t) from Ê_b
                              #   (NaN: unmeasured)
    frames: np.ndarray      # (6,) frames each sensor's estimate used

    def correct(self, readings: np.ndarray) -> np.ndarray:
        """Readings (…, 6, 4) as sensors on their nominal mounts would give them."""
        return quat.mul(readings, quat.conj(self.mounts))

    def to_info(self) -> dict:
        angles = angle_deg(self.mounts, quat.IDENTITY)
        return {"mount_deg": {n: round(float(a), 2) for n, a in zip(IMU_NAMES, angles)},
                "mount_residual_deg": {n: None if not np.isfinite(r) else round(float(r), 2)
                                       for n, r in zip(IMU_NAMES, self.residual_deg)},
                "mounts": self.mounts.round(6).tolist()}


def estimate_mounts(bone_rot: np.ndarray, readings: np.ndarray, ok: np.ndarray,
                    up: np.ndarray) -> MountEstimate:
    """Ê_b and A from F frames: the fitted bones' camera-space rotations ``bone_rot``
    (F, 6, 4) (IMU_NAMES order), the raw readings (F, 6, 4), which were there ``ok``
    (F, 6), and the floor's normal ``up`` (3,) in camera space.

    A depth fit either finds a bone (a few degrees off) or settles in another
    minimum (tens of degrees off), so the means are robust: each frame's Y_b(t)
    weighs by Geman–McClure of its angle to the mean in units of ROBUST_DEG,
    ψ and the means taken again with those weights, ROBUST_ROUNDS times."""
    g, q, ok = _check(bone_rot, readings, ok, up)
    c0 = quat.arc(up / np.linalg.norm(up), _IMU_UP)
    # Y = L ∘ R_z(ψ)⁻¹ ∘ q with L = M⁻¹ ∘ G⁻¹ ∘ C0⁻¹
    left = quat.mul(quat.mul(quat.conj(MOUNTS), quat.conj(g)), quat.conj(c0))
    weight = ok.astype(np.float64)
    for _ in range(ROBUST_ROUNDS + 1):
        psi, mounts = _search(left, q, weight)
        y = _per_frame(left, q, psi)
        off = 2.0 * quat.angle_between(y, mounts[None])   # rotation angles (rad)
        s2 = (off / np.radians(ROBUST_DEG)) ** 2
        weight = np.where(ok, 1.0 / (1.0 + s2) ** 2, 0.0)
    counted = ok.sum(axis=0)
    mounts[counted == 0] = quat.IDENTITY
    residual = np.sqrt((weight * off ** 2).sum(axis=0) / np.maximum(weight.sum(axis=0), 1e-12))
    residual = np.degrees(np.where(counted > 0, residual, np.nan))
    c = quat.mul(quat.from_axis_angle(_IMU_UP, psi), c0)
    return MountEstimate(mounts, quat.normalize(quat.conj(c)), residual, counted)


def _per_frame(left: np.ndarray, q: np.ndarray, psi) -> np.ndarray:
    """Y_b(t) for heading(s) ψ: (F, 6, 4), or (K, F, 6, 4) for K headings."""
    turn = quat.conj(quat.from_axis_angle(_IMU_UP, np.asarray(psi, dtype=np.float64)))
    if turn.ndim == 2:
        turn = turn[:, None, None, :]
    return quat.mul(left, quat.mul(turn, q))


def _search(left: np.ndarray, q: np.ndarray, weight: np.ndarray) -> tuple[float, np.ndarray]:
    """The heading ψ whose weighted means explain the frames best, and those means."""
    def cost(psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y = _per_frame(left, q, psi)                                   # (K, F, 6, 4)
        scatter = np.einsum("fb,kfbi,kfbj->kbij", weight, y, y)
        vals, vecs = np.linalg.eigh(scatter)                           # ascending
        return (weight.sum(axis=0) - vals[..., -1]).sum(axis=1), vecs[..., -1]

    coarse = np.radians(np.arange(-180.0, 180.0, COARSE_DEG))
    best = coarse[int(np.argmin(cost(coarse)[0]))]
    fine = best + np.radians(np.arange(-COARSE_DEG, COARSE_DEG + 1e-9, FINE_DEG))
    costs, means = cost(fine)
    k = int(np.argmin(costs))
    return float(fine[k]), quat.canonical(means[k])


def _check(bone_rot, readings, ok, up):
    g = np.asarray(bone_rot, dtype=np.float64)
    q = np.asarray(readings, dtype=np.float64)
    good = np.asarray(ok, dtype=bool)
    n = len(IMU_NAMES)
    if g.ndim != 3 or g.shape[1:] != (n, 4) or q.shape != g.shape or good.shape != g.shape[:2]:
        raise MountingError(f"need bone rotations and readings (F, {n}, 4) and ok (F, {n}), "
                            f"got {g.shape}, {q.shape}, {good.shape}")
    if len(g) == 0:
        raise MountingError("no frames to estimate the mounts from")
    u = np.asarray(up, dtype=np.float64)
    if u.shape != (3,) or not np.isfinite(u).all() or not np.linalg.norm(u) > 0:
        raise MountingError(f"up must be a nonzero 3-vector, got {up!r}")
    good = (good & np.isfinite(q).all(axis=-1) & np.isfinite(g).all(axis=-1)
            & (np.abs(q).sum(axis=-1) > 1e-6))   # an all-zero reading says nothing
    q = np.where(good[..., None], q, quat.IDENTITY)
    g = np.where(good[..., None], g, quat.IDENTITY)
    return quat.normalize(g), quat.normalize(q), good


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angles (deg) between two sets of mounts (…, 4)."""
    return np.degrees(2.0 * quat.angle_between(a, b))


def bone_axis_deg(estimate: np.ndarray, truth: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Angle (deg) between where two mounts put a sensor-frame axis (…, 3): what the
    forearms' direction term reads of a mount, its twist about the bone left out."""
    a = quat.rotate(quat.conj(estimate), axis)
    b = quat.rotate(quat.conj(truth), axis)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))
