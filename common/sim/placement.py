"""Where a mocap clip stands in front of the synthetic camera (one rigid placement).

The rule (documented in docs/simulation.md):
1. Turn the clip about the vertical so the actor faces the camera at the
   first frame: the horizontal forward direction of the Hips maps to -z.
2. The floor of the clip (BVH y = 0) lies ``camera_height`` below the camera,
   which is level (camera +y is up).
3. Among first-frame hip positions on a grid — distance 2.5–3.0 m, lateral
   offset within ±1 m — take the one that keeps the most frames fully in view
   (every joint inside the image with a margin and inside the depth range);
   ties go to the grid point nearest (0, 2.75 m).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import quat
from common.camera import Intrinsics

DISTANCES = np.linspace(2.5, 3.0, 6)
LATERAL = np.linspace(-1.0, 1.0, 21)
MARGIN_PX = 4.0


@dataclass(frozen=True)
class Placement:
    camera_from_world: np.ndarray  # (4, 4): BVH world in metres -> camera space
    frames_in_view: int
    frames_total: int

    def apply(self, points: np.ndarray) -> np.ndarray:
        m = self.camera_from_world
        return np.asarray(points) @ m[:3, :3].T + m[:3, 3]

    @property
    def rotation(self) -> np.ndarray:
        return quat.from_matrix(self.camera_from_world[:3, :3])


def facing_yaw(hips_rot: np.ndarray) -> float:
    """Heading angle about +y of the Hips' forward (+z in the T-pose) direction."""
    fwd = quat.rotate(hips_rot, np.array([0.0, 0.0, 1.0]))
    return float(np.arctan2(fwd[0], fwd[2]))


def _joints_in_view(cam_points: np.ndarray, intr: Intrinsics, depth_range) -> np.ndarray:
    """(F, J, 3) camera points -> (F,) True where every joint is inside the view."""
    z = cam_points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = intr.project(cam_points)
    ok = (z > depth_range[0]) & (z < depth_range[1])
    ok &= (uv[..., 0] >= MARGIN_PX) & (uv[..., 0] <= intr.width - 1 - MARGIN_PX)
    ok &= (uv[..., 1] >= MARGIN_PX) & (uv[..., 1] <= intr.height - 1 - MARGIN_PX)
    return ok.all(axis=-1)


def place_clip(world_joints: np.ndarray, first_hips_rot: np.ndarray, intr: Intrinsics,
               camera_height: float, depth_range: tuple[float, float]) -> Placement:
    """Choose ``camera_from_world`` for joints (F, J, 3) in BVH world metres, joint 0 = Hips."""
    yaw = facing_yaw(first_hips_rot)
    # Rotate about y by (pi - yaw): forward (sin yaw, 0, cos yaw) -> (0, 0, -1).
    rot = quat.to_matrix(quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi - yaw))
    turned = world_joints @ rot.T
    hips0 = turned[0, 0]
    best = None
    for d in DISTANCES:
        for x in LATERAL:
            t = np.array([x - hips0[0], -camera_height, d - hips0[2]])
            count = int(_joints_in_view(turned + t, intr, depth_range).sum())
            key = (count, -np.hypot(x, d - 2.75))
            if best is None or key > best[0]:
                best = (key, t)
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = best[1]
    return Placement(camera_from_world=m, frames_in_view=best[0][0],
                     frames_total=len(world_joints))
