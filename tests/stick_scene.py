"""A small analytic person for the stage-1/2 tests: a stick figure of capsules.

Rendered per pixel by exact ray-capsule intersection into a clean depth
image (metres, 0 = none); ``common.sim.depth_model`` puts it before the floor and
wall and adds the Kinect effects.
"""
from __future__ import annotations

import numpy as np

from common.camera import Intrinsics

CAMERA_HEIGHT = 0.95

# Capsules in a floor frame (y up, floor y = 0, person facing the camera):
# (ax, ay, az, bx, by, bz, radius); b is the free end of each limb.
FIGURE = np.array([
    (0.0, 0.95, 0.0, 0.0, 1.40, 0.0, 0.15),       # torso
    (0.0, 1.54, 0.0, 0.0, 1.64, 0.0, 0.10),       # head (top at 1.74)
    (0.17, 1.40, 0.0, 0.70, 1.05, 0.0, 0.045),    # left arm
    (-0.17, 1.40, 0.0, -0.70, 1.05, 0.0, 0.045),  # right arm
    (0.09, 0.92, 0.0, 0.22, 0.07, 0.0, 0.065),    # left leg
    (-0.09, 0.92, 0.0, -0.22, 0.07, 0.0, 0.065),  # right leg
])
LIMBS = (1, 2, 3, 4, 5)  # head, arms, legs: the figure's five ends


def place(figure: np.ndarray = FIGURE, distance: float = 2.75, lateral: float = 0.0,
          camera_height: float = CAMERA_HEIGHT) -> np.ndarray:
    """Floor-frame capsules -> camera space (camera level, ``camera_height`` above the floor)."""
    caps = figure.copy()
    for off in (0, 3):
        caps[:, off] += lateral
        caps[:, off + 1] -= camera_height
        caps[:, off + 2] += distance
    return caps


def tips(caps: np.ndarray) -> np.ndarray:
    """(5, 3) free end of each limb capsule: its end point one radius beyond the segment."""
    a, b, r = caps[LIMBS, :3], caps[LIMBS, 3:6], caps[LIMBS, 6:7]
    return b + r * (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)


def depth(caps: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(H, W) depth of the nearest capsule along each pixel's ray, 0 = none."""
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    ray = np.stack([-(u - intr.cx) / intr.fx, -(v - intr.cy) / intr.fy, np.ones(u.shape)], -1)
    rd = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
    best = np.full(u.shape, np.inf)
    for cap in caps:
        np.minimum(best, _ray_capsule(rd, cap[:3], cap[3:6], cap[6]) * rd[..., 2], out=best)
    return np.where(np.isfinite(best), best, 0.0)


def _ray_capsule(rd, a, b, r):
    """Distance along unit rays from the origin to a capsule; inf = miss."""
    ba, oa = b - a, -a
    baba, baoa, oaoa = ba @ ba, ba @ oa, oa @ oa
    bard, rdoa = rd @ ba, rd @ oa
    qa = baba - bard ** 2
    qb = baba * rdoa - baoa * bard
    qc = baba * oaoa - baoa ** 2 - r * r * baba
    disc = qb ** 2 - qa * qc
    with np.errstate(invalid="ignore", divide="ignore"):
        t_cyl = (-qb - np.sqrt(disc)) / qa
        y = baoa + t_cyl * bard
        on_side = (disc >= 0) & (y > 0) & (y < baba) & (t_cyl > 0)
        # Beyond the side, a hit can only be on the end sphere nearer along the axis.
        oc = -np.where((y <= 0)[..., None], a, b)
        sb = (rd * oc).sum(-1)
        sdisc = sb ** 2 - ((oc * oc).sum(-1) - r * r)
        t_sph = -sb - np.sqrt(sdisc)
    on_cap = (disc >= 0) & (sdisc > 0) & (t_sph > 0)
    return np.where(on_side, t_cyl, np.where(on_cap, t_sph, np.inf))
