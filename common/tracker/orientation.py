"""Tracker stage 3: global body orientation from the root IMU (paper Sect. 4, Eq. 1).

The IMUs report orientations in their own gravity-aligned frame with an
unknown heading.  At an initial time t0 the tracker knows the pose X(t0)
(from depth: the person faces the camera there), so the virtual root sensor
q_X,root(t0) is known.  With Δq(t) = q_S,root(t0)⁻¹ ∘ q_S,root(t):

    q_X,root(t) = q_X,root(t0) ∘ Δq(t)
    f(t)        = q_X,root(t) ∘ q_X,root(t0)⁻¹ [f(t0)]          (Eq. 1)

Every sensor shares the IMU frame, so one alignment A maps any reading into
camera space: q_X,b(t) = A ∘ q_S,b(t), and the paper's choice is
A = q_X,root(t0) ∘ q_S,root(t0)⁻¹.

One tracked pose is a noisy X(t0): its Hips rotation is off by several
degrees in every direction, and that error stays in every later frame.  Three
things make A sturdier here (docs/tracker_stages.md, section 3):
- gravity: when the floor plane is known, A must map the IMU's +z onto the
  floor normal, which leaves only the heading about it unknown;
- averaging: t0 is not one frame but ``frames`` frames that face the camera;
  the heading is their circular mean (without a floor, A is the quaternion
  mean of the per-frame alignments, the paper's A averaged);
- agreement: each of those frames' alignments must lie within ``agree_deg``
  of their mean.  A fit flipped front to back (a torso plane looks the same
  from behind) gives an alignment 180° off, and averaged in, it turns every
  sensor tens of degrees for the whole session; so the frames are a sliding
  window, and t0 waits until the last ``frames`` of them agree (the pipeline
  also offers only frames whose fit faces the camera, :func:`faces_camera`).
Until then the tracker runs on depth alone (state "init").
"""
from __future__ import annotations

import math

import numpy as np

from common import quat
from common.sensors import IMU_NAMES, MOUNTS

_ROOT = 0  # index of the root sensor in IMU_NAMES
_FORWARD = np.array([0.0, 0.0, 1.0])  # body front in the T-pose rest
_IMU_UP = np.array([0.0, 0.0, 1.0])
CALIBRATION_FRAMES = 10
# The t0 windows measured split in two: 0.7-9.5° (offline: the benchmark's and 20 starts
# into the demo's dance, on the true and the template skeleton) or up to 19° (a live
# template tracker's first frames) where every fit was right, 74-180° where some fits
# had flipped front to back.
AGREE_DEG = 30.0
# A t0 frame's fitted Hips face the camera within this: the frame's torso plane does
# (within TrackerSettings.frontal_deg), and a fit that agrees with it, up to its heading
# noise, cannot face away.
FACING_DEG = 45.0


def _horizontal(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    h = v - np.dot(v, up) * up
    return h / max(np.linalg.norm(h), 1e-12)


class RootOrientation:
    """The camera↔IMU alignment fixed at t0, and f(t) after it."""

    def __init__(self, frames: int = CALIBRATION_FRAMES, agree_deg: float = AGREE_DEG):
        self.frames = frames
        self.agree_deg = agree_deg
        self.alignment: np.ndarray | None = None  # A: IMU frame -> camera space
        self._samples: list[tuple[np.ndarray, np.ndarray, str]] = []
        self.disagreed = 0   # windows of t0 frames passed over because they disagreed

    @property
    def calibrated(self) -> bool:
        return self.alignment is not None

    def offer(self, bone_rot: np.ndarray, q_s: np.ndarray, up: np.ndarray | None,
              sensor: str | tuple[str, ...] = "root") -> bool:
        """One frontal frame of t0: a sensor's tracked bone rotation (camera space) and its
        reading, the root's (the Hips) unless that one is silent; or several sensors'
        (``sensor`` a tuple of n names, ``bone_rot`` and ``q_s`` (n, 4)).  ``up`` = the
        floor normal in camera space, if known.  Every frame of one t0 uses the same
        sensors.  True once calibrated."""
        names = (sensor,) if isinstance(sensor, str) else tuple(sensor)
        bones = np.asarray(bone_rot, float).reshape(-1, 4)
        readings = np.asarray(q_s, float).reshape(-1, 4)
        if not (len(bones) == len(readings) == len(names)):
            raise ValueError(f"{len(names)} sensors, {len(bones)} bone rotations and "
                             f"{len(readings)} readings")
        if self._samples and self._samples[0][2] != names:
            self._samples.clear()                   # the sensors changed: start again
        self._samples.append((bones, readings, names))
        if len(self._samples) < self.frames:
            return False
        bones = np.concatenate([b for b, _, _ in self._samples])
        q_s = np.concatenate([q for _, q, _ in self._samples])
        mounts = MOUNTS[[IMU_NAMES.index(n) for _, _, ns in self._samples for n in ns]]
        per_sample = _gravity_alignments(bones, q_s, up, mounts) if up is not None \
            else _paper_alignments(bones, q_s, mounts)
        mean = _mean_quat(per_sample)
        # Frames are compared, not sensors: the stand-in's legs and head each face a
        # little aside of the Hips, every frame alike.
        per_frame = np.array([_mean_quat(f) for f in np.split(per_sample, self.frames)])
        if spread_deg(per_frame, mean) > self.agree_deg:
            self._samples.pop(0)        # slide on: the next frame may complete a window
            self.disagreed += 1
            return False
        self.alignment = mean
        self._samples.clear()
        return True

    def align(self, alignment: np.ndarray) -> None:
        """Take ``alignment`` as A (the mounting estimate's, for corrected readings)."""
        self.alignment = quat.normalize(np.asarray(alignment, float))
        self._samples.clear()

    def reset(self) -> None:
        self.alignment = None
        self._samples.clear()

    def sensors_in_camera(self, q_s: np.ndarray) -> np.ndarray:
        """Readings (…, 4) in the IMU frame -> virtual-sensor orientations in camera space."""
        return quat.mul(self.alignment, q_s)

    def hips_rotation(self, q_s_root: np.ndarray) -> np.ndarray:
        """Camera-space Hips rotation q_X,root(t) ∘ M_root⁻¹."""
        return quat.mul(self.sensors_in_camera(q_s_root), quat.conj(MOUNTS[_ROOT]))

    def root_reading(self, hips_rot: np.ndarray) -> np.ndarray:
        """The root reading (IMU frame) a camera-space Hips rotation implies: the
        inverse of :meth:`hips_rotation`, for a frame whose root sensor is silent."""
        return quat.normalize(quat.mul(quat.mul(quat.conj(self.alignment), hips_rot),
                                       MOUNTS[_ROOT]))

    def front(self, q_s_root: np.ndarray) -> np.ndarray:
        """f(t) of Eq. 1 (camera space, unit).  With f(t0) = q_X,root(t0) ∘ M⁻¹ [F] (F the
        rest pose's front) the t0 terms cancel: f(t) = q_X,root(t) ∘ M⁻¹ [F], the Hips'
        front."""
        return quat.rotate(self.hips_rotation(q_s_root), _FORWARD)


def faces_camera(hips_rot: np.ndarray, max_deg: float = FACING_DEG) -> bool:
    """Whether a camera-space Hips rotation's front (the rest pose's +z) points, in the
    horizontal, within ``max_deg`` of the camera (-z).  The torso plane of a t0 frame
    looks the same from behind, and a fit flipped front to back would align every
    sensor 180° off."""
    f = quat.rotate(np.asarray(hips_rot, float), _FORWARD)
    return math.degrees(math.atan2(abs(f[0]), -f[2])) <= max_deg


def _paper_alignments(bones: np.ndarray, q_s: np.ndarray, mounts: np.ndarray) -> np.ndarray:
    """The paper's A per sample, A = q_X,b ∘ M_b ∘ q_S,b⁻¹ (n, 4)."""
    return quat.mul(quat.mul(bones, mounts), quat.conj(q_s))


def _gravity_alignments(bones: np.ndarray, q_s: np.ndarray, up: np.ndarray,
                        mounts: np.ndarray) -> np.ndarray:
    """A per sample with A[+z_IMU] = up (n, 4); its heading about ``up`` the angle
    between the bone's front (+z of its frame, horizontal enough in the frontal
    standing frames of t0) as tracked and as the sensor measures it."""
    up = up / np.linalg.norm(up)
    g = quat.arc(_IMU_UP, up)
    imu_bones = quat.mul(quat.mul(g, q_s), quat.conj(mounts))
    out = []
    for tracked, measured in zip(bones, imu_bones):
        a = _horizontal(quat.rotate(measured, _FORWARD), up)
        b = _horizontal(quat.rotate(tracked, _FORWARD), up)
        psi = math.atan2(float(np.dot(np.cross(a, b), up)), float(np.dot(a, b)))
        out.append(quat.mul(quat.from_axis_angle(up, psi), g))
    return quat.normalize(np.array(out))


def _mean_quat(q: np.ndarray) -> np.ndarray:
    """Rotation mean (principal eigenvector of Σ q qᵀ, which maximises Σ cos²(θ_i / 2)
    over the angles θ_i to each q): for rotations R(ψ_i) ∘ g about one axis, exactly
    R(circular mean of the ψ_i) ∘ g."""
    _, vecs = np.linalg.eigh(q.T @ q)
    return quat.canonical(vecs[:, -1])


def spread_deg(q: np.ndarray, mean: np.ndarray) -> float:
    """The largest angle (degrees) between any of the rotations ``q`` (n, 4) and ``mean``."""
    dots = np.clip(np.abs(q @ mean), 0.0, 1.0)
    return float(np.degrees(2.0 * np.arccos(dots.min())))


def torso_front(points: np.ndarray, centroid: np.ndarray) -> tuple[np.ndarray, float]:
    """Depth-only front direction (Baak et al.): the normal of a plane fitted to the torso.

    Takes the points within a band around the centroid's height and lateral
    position (arms and legs mostly excluded), fits a plane by PCA and orients
    its normal towards the camera (the person is assumed to face it).  Returns
    the horizontal front direction and the flatness (smallest / middle
    singular value; small = a clear torso plane).
    """
    d = points - centroid
    band = (np.abs(d[:, 1]) < 0.25) & (np.abs(d[:, 0]) < 0.25)
    torso = d[band]
    if len(torso) < 50:
        return np.array([0.0, 0.0, -1.0]), 1.0
    torso = torso - torso.mean(axis=0)
    _, s, vt = np.linalg.svd(torso, full_matrices=False)
    normal = vt[2]
    normal[1] = 0.0  # heading only: the body's tilt is the pose's business
    n = np.linalg.norm(normal)
    if n < 1e-6:
        return np.array([0.0, 0.0, -1.0]), 1.0
    normal /= n
    if normal[2] > 0:
        normal = -normal
    return normal, float(s[2] / max(s[1], 1e-9))


class HeadingStandIn:
    """The Hips' heading while the root sensor is silent, from the sensors that are
    there: each lower leg's and the head's heading plus its offset to the Hips.

    The offsets are running circular means (``rate`` per frame), learnt from the
    root sensor's Hips while it reports, and while it is silent on frames whose
    torso plane faces the camera (or away), where the depth fit's Hips heading is
    sound; the estimate is the circular mean of the sensors' headings plus
    their offsets, leaving out the one farthest from the others' mean when it
    lies more than ``outlier_deg`` off (a head turned to look aside, a leg
    kicking out).  The hip and the neck keep these bones within tens of degrees
    of the trunk's heading, so the estimate, unlike the last pose's Hips carried
    on, does not drift with the depth fit.
    """

    SENSORS = ("lleg", "rleg", "head")

    def __init__(self, rate: float = 0.1, outlier_deg: float = 45.0):
        self.rate = rate
        self.outlier = math.radians(outlier_deg)
        self.offsets: dict[str, complex] = {}   # sensor -> unit phasor of its offset

    def reset(self) -> None:
        self.offsets.clear()

    def learn(self, hips_heading: float, headings: dict[str, float]) -> None:
        """A frontal frame: the fitted Hips' heading and the sensors' bone headings."""
        for name, psi in headings.items():
            z = np.exp(1j * (hips_heading - psi))
            old = self.offsets.get(name)
            z = z if old is None else (1.0 - self.rate) * old + self.rate * z
            self.offsets[name] = z / abs(z)

    def heading(self, headings: dict[str, float]) -> float | None:
        """The Hips' heading from the sensors' bone headings; None without an offset."""
        votes = {n: np.exp(1j * psi) * self.offsets[n] for n, psi in headings.items()
                 if n in self.offsets}
        if not votes:
            return None
        if len(votes) >= 3:
            total = sum(votes.values())
            off = {n: abs(np.angle(v * np.conj(total - v))) for n, v in votes.items()}
            worst = max(off, key=off.get)
            if off[worst] > self.outlier:
                del votes[worst]
        return float(np.angle(sum(votes.values())))
