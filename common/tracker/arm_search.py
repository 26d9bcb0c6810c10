"""Stage 7's arm proposals: where a forearm's IMU and the depth image put the arm.

A forearm IMU gives the forearm's direction d.  With the shoulder where the last
pose has it and the bones' lengths, the elbow lies on a cone about d, one point
per bend of the elbow and roll about d; the hand lies one forearm past it.
An arm the tracker carries wrongly meets its sensor as well as the right one
does (boxing's far arm held straight behind the body while the person's is
bent at the face), and the database holds no pose near the person's, so neither
X^last nor X^DB's arm leads there.  The depth image tells the cone's points
apart: a point of the arm on the observed surface is supported, one in front of
it (where the camera sees past) or off the person with background behind it
violates the data, one behind the surface is hidden.  The cone's best point
becomes a start (X^last with that arm) when the data support it more than
X^last's own arm; the dense energy then decides, as for every start
(docs/tracker_stages.md, "Arm proposals").
"""
from __future__ import annotations

import math

import numpy as np

from common import quat
from common.camera import Intrinsics
from common.skeleton import (DOF_AXIS, DOF_JOINT, DOF_TRANSLATION, INDEX, LIMITS, PARENTS,
                             joint_angles)

# Elbow bends (from straight) and rolls about the forearm the cone is sampled at:
# 30° apart in bend over the hinge's range, 45° in roll.
BENDS = np.radians([30.0, 60.0, 90.0, 120.0])
ROLLS = np.radians(np.arange(0.0, 360.0, 45.0))
# Points along the arm the data are read at: shares of the upper arm, then of the forearm.
ALONG = np.array([0.5, 1.0, 1.5, 2.0])
SLACK = 0.08     # m: an arm's thickness plus the depth noise at 4 m
# The best point must score more than half the arm's points above X^last's arm, so
# a point or two landing on the torso behind a hidden arm propose nothing.
MARGIN = len(ALONG) // 2

_BEND, _ROLL = (g.ravel() for g in np.meshgrid(BENDS, ROLLS, indexing="ij"))
# A cone direction is cos(bend)·d + sin(bend)·(cos(roll)·e1 + sin(roll)·e2).
_GRID = np.stack([np.cos(_BEND), np.sin(_BEND) * np.cos(_ROLL),
                  np.sin(_BEND) * np.sin(_ROLL)], axis=1)
_UPPER_SHARE = np.minimum(ALONG, 1.0)[:, None]
_FORE_SHARE = np.maximum(ALONG - 1.0, 0.0)[:, None]


class Arm:
    """One arm's joints and parameter columns."""

    def __init__(self, side: str, name: str):
        self.name = f"last+{name}-cone"
        self.arm = INDEX[f"{side}Arm"]
        self.elbow = INDEX[f"{side}ForeArm"]
        self.hand = INDEX[f"{side}Hand"]
        self.cols = np.flatnonzero((DOF_JOINT == self.arm) & ~DOF_TRANSLATION)
        self.hinge = int(np.flatnonzero(DOF_JOINT == self.elbow)[0])


ARMS = (Arm("Left", "larm"), Arm("Right", "rarm"))   # the forearms' order in propose


def cone_points(shoulder: np.ndarray, d: np.ndarray, upper: float, fore: float,
                seed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elbow directions (C, 3) on the cone about the forearm direction ``d`` and each
    candidate's points along the arm (C, len(ALONG), 3); ``seed`` (3,) any direction
    not along ``d`` fixes where the rolls start."""
    e1 = _cross(d, seed)
    if np.linalg.norm(e1) < 1e-6:
        e1 = _cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    u = _GRID @ np.stack([d, e1, _cross(d, e1)])
    return u, along_arm(shoulder, upper * u[:, None, :], fore * d)


def along_arm(shoulder: np.ndarray, upper: np.ndarray, fore: np.ndarray) -> np.ndarray:
    """The points ALONG an arm from ``shoulder`` with upper arm and forearm vectors
    ``upper`` (…, 1, 3) and ``fore`` (3,): (…, len(ALONG), 3)."""
    return shoulder + _UPPER_SHARE * upper + _FORE_SHARE * fore


def support(points: np.ndarray, z: np.ndarray, mask: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Per candidate (…, K, 3) points: how many lie on the observed person, less
    twice how many the data rule out (seen through, or off the person with
    background behind)."""
    with np.errstate(divide="ignore", invalid="ignore"):   # z <= 0 is ruled out below
        uv = np.rint(intr.project(points)).astype(np.int64)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] < intr.width) & (uv[..., 1] >= 0) \
        & (uv[..., 1] < intr.height) & (points[..., 2] > 0)
    u = np.clip(uv[..., 0], 0, intr.width - 1)
    v = np.clip(uv[..., 1], 0, intr.height - 1)
    zo = z[v, u]
    on = mask[v, u]
    pz = points[..., 2]
    measured = zo > 0
    seen_on = inside & on & (np.abs(pz - zo) <= SLACK)
    seen_through = inside & measured & (pz < zo - SLACK)
    return seen_on.sum(axis=-1) - 2 * seen_through.sum(axis=-1) - 2 * (~inside).sum(axis=-1)


def aim(x: np.ndarray, arm: Arm, u: np.ndarray, d: np.ndarray, rotations, offsets) -> np.ndarray:
    """``x`` with ``arm``'s upper arm along ``u`` and its forearm along ``d``."""
    rot = rotations(x)
    a = offsets[arm.elbow] / np.linalg.norm(offsets[arm.elbow])
    b = offsets[arm.hand] / np.linalg.norm(offsets[arm.hand])
    out = x.copy()
    angle = _hinge_angle(DOF_AXIS[arm.hinge], a, b, float(u @ d), *LIMITS[arm.hinge])
    out[arm.hinge] = angle
    # The upper arm turned by the shortest arc onto u, then rolled about u until the
    # bent forearm points along d.
    r1 = quat.mul(quat.arc(quat.rotate(rot[arm.arm], a), u), rot[arm.arm])
    f0 = quat.rotate(r1, quat.rotate(quat.from_axis_angle(DOF_AXIS[arm.hinge], angle), b))
    p0, p1 = f0 - (f0 @ u) * u, d - (d @ u) * u
    roll = math.atan2(float(_cross(p0, p1) @ u), float(p0 @ p1))
    local = quat.mul(quat.conj(rot[PARENTS[arm.arm]]),
                     quat.mul(quat.from_axis_angle(u, roll), r1))
    out[arm.cols] = joint_angles(arm.arm, local)
    return out


def _cross(a, b) -> np.ndarray:
    """a × b of two 3-vectors (np.cross costs more than the products on one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _hinge_angle(k: np.ndarray, a: np.ndarray, b: np.ndarray, cos_bend: float,
                 lo: float, hi: float) -> float:
    """The hinge angle θ (about unit ``k``; within [lo, hi] where it can, the more
    flexed of two) at which the forearm's direction H(θ)·b makes ``cos_bend`` with
    the upper arm's ``a``.

    The hinge's axis is not quite across the bones, so the bend between them is not
    θ itself: by Rodrigues a·H(θ)b = A cos θ + B sin θ + C."""
    kb, ka = float(k @ b), float(k @ a)
    big_a, big_b, c = float(a @ b) - ka * kb, float(a @ _cross(k, b)), ka * kb
    r, phase = math.hypot(big_a, big_b), math.atan2(big_b, big_a)
    spread = math.acos(max(-1.0, min(1.0, (cos_bend - c) / r)))
    options = [phase + spread, phase - spread]
    options = [(t + math.pi) % (2 * math.pi) - math.pi for t in options]
    inside = [t for t in options if lo <= t <= hi]
    return max(inside) if inside else min(options, key=lambda t: min(abs(t - lo), abs(t - hi)))


def propose(x_last: np.ndarray, forearms: np.ndarray, joints, rotations, offsets,
            z: np.ndarray, mask: np.ndarray, intr: Intrinsics) -> dict[str, np.ndarray]:
    """Per arm whose sensor reads (``forearms`` (2, 4), camera-space forearm bone
    rotations, NaN: none): X^last with the arm at the cone's best-supported point,
    when the data support it more than X^last's arm."""
    pos = joints(x_last)
    out = {}
    for arm, g in zip(ARMS, forearms):
        if not np.isfinite(g).all():
            continue
        b = offsets[arm.hand] / np.linalg.norm(offsets[arm.hand])
        d = quat.rotate(g, b)
        shoulder, elbow = pos[arm.arm], pos[arm.elbow]
        here = support(along_arm(shoulder, (elbow - shoulder)[None], pos[arm.hand] - elbow),
                       z, mask, intr)
        if here + MARGIN >= len(ALONG):   # no point of the cone can do better enough
            continue
        u, points = cone_points(shoulder, d, float(np.linalg.norm(offsets[arm.elbow])),
                                float(np.linalg.norm(offsets[arm.hand])), elbow - shoulder)
        score = support(points, z, mask, intr)
        best = int(np.argmax(score))
        if score[best] > here + MARGIN:
            out[arm.name] = aim(x_last, arm, u[best], d, rotations, offsets)
    return out
