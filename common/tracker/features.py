"""Tracker stage 4: the features that index the pose database (paper Sect. 6).

Normalised frame: the body's global position and heading removed.  The
heading ψ of a pose is the outermost angle of its Hips rotation in Euler
"YZX" (``params[3]``, docs/architecture.md); the normalised frame is
camera space turned by -ψ about +y around a body centre.  There the body
faces +z, its left side at +x, and a camera that sees its front lies
towards +z.  A camera-space point p maps to ``Ry(-ψ)·(p - centre)``.

- **Optical feature** (Baak et al. 2011), 15-D: the five end effectors
  (END_EFFECTORS) relative to the body centre in the normalised frame.
  End effectors are the tips of the actor's tracker mesh (top of the
  head, middle fingertips, toe tips), not joint origins: geodesic extrema
  land on the far end of a limb's surface, 10–20 cm past the wrist or
  ankle joint (docs/database.md has the numbers).  The body centre is the
  centroid of the mesh surface a camera in front of the body sees, which
  is what the centroid of the observed point cloud estimates.
- **Inertial feature**, 15-D: d̂_b = q̂_b[d_b] with q̂_b = q_root⁻¹ ∘ q_b for
  the sensors of INERTIAL_SENSORS and d_b their bone axis
  (``common.sensors.BONE_AXIS``).  A rotation common to all six readings
  (the IMU frame's heading) cancels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import quat
from common.body import FittedBody
from common.kernels.surface import visible_centroids
from common.sensors import BONE_AXIS, IMU_NAMES
from common.skeleton import INDEX

END_EFFECTORS: tuple[str, ...] = ("Head", "LeftHand", "RightHand", "LeftFoot", "RightFoot")
INERTIAL_SENSORS: tuple[str, ...] = ("larm", "rarm", "lleg", "rleg", "head")
FEATURE_DIM = 15
UP = np.array([0.0, 1.0, 0.0])
# The camera's side in the normalised frame of a body that faces it.
TOWARDS_CAMERA = np.array([0.0, 0.0, 1.0])
# Surface quadrature cell: one sample per occupied cell of the rest mesh (docs/database.md).
SURFACE_CELL_M = 0.04
# Hidden-surface removal of the centroid: orthographic z-buffer cells, depth tolerance, extent.
ZBUFFER_CELL_M = 0.05
ZBUFFER_TOL_M = 0.06
ZBUFFER_HALF_CELLS = 40

# Rows of INERTIAL_SENSORS in a bundle of six readings (IMU_NAMES order).
SENSOR_ROWS = np.array([IMU_NAMES.index(s) for s in INERTIAL_SENSORS])
_ROOT_ROW = IMU_NAMES.index("root")
# Mesh joints whose vertices may carry each tip, and the joint the tip is farthest from.
_TIP_JOINTS = {"Head": (("Head",), "Neck1"),
               "LeftHand": (("LeftHand",), "LeftHand"),
               "RightHand": (("RightHand",), "RightHand"),
               "LeftFoot": (("LeftFoot", "LeftToeBase"), "LeftFoot"),
               "RightFoot": (("RightFoot", "RightToeBase"), "RightFoot")}


class FeatureError(ValueError):
    """Input a feature cannot be computed from."""


# ------------------------------------------------------------------ heading

def heading_of(root_rot: np.ndarray) -> np.ndarray:
    """Heading ψ (…,) of global Hips rotations (…, 4): the outer angle of Euler "YZX",
    atan2(-m20, m00) of the rotation matrix (``quat.to_euler``'s arithmetic for it,
    without the other eight entries: this runs several times a frame)."""
    w, x, y, z = np.moveaxis(quat.normalize(np.asarray(root_rot, dtype=np.float64)), -1, 0)
    return np.arctan2(-(2 * (x * z - w * y)), 1 - 2 * (y * y + z * z))


def heading_quat(heading) -> np.ndarray:
    """Rotation (…, 4) by ``heading`` about +y."""
    return quat.from_axis_angle(UP, np.asarray(heading, dtype=np.float64))


def to_normalised(points: np.ndarray, centre: np.ndarray, heading: float) -> np.ndarray:
    """Camera-space points (…, 3) -> the normalised frame of a body at ``centre`` with ``heading``."""
    return quat.rotate(heading_quat(-float(heading)), np.asarray(points, np.float64) - centre)


# ------------------------------------------------------------------ inertial

def _check_readings(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim < 2 or q.shape[-2:] != (len(IMU_NAMES), 4) or not np.isfinite(q).all():
        raise FeatureError(f"IMU orientations must be finite (…, {len(IMU_NAMES)}, 4) in the "
                           f"order {IMU_NAMES}, got shape {q.shape}")
    norm = np.linalg.norm(q, axis=-1)
    if np.any(np.abs(norm - 1.0) > 1e-3):
        raise FeatureError(f"IMU orientations must be unit quaternions (norms {norm.min():.4f}"
                           f"..{norm.max():.4f})")
    return q / norm[..., None]


def normalised_sensors(readings: np.ndarray) -> np.ndarray:
    """q̂_b = q_root⁻¹ ∘ q_b (…, 5, 4) for INERTIAL_SENSORS, from six readings (…, 6, 4)."""
    q = _check_readings(readings)
    root = q[..., _ROOT_ROW:_ROOT_ROW + 1, :]
    return quat.mul(quat.conj(root), q[..., SENSOR_ROWS, :])


def bone_directions(sensors_hat: np.ndarray) -> np.ndarray:
    """Stacked d̂_b = q̂_b[d_b] (…, 15) from normalised orientations (…, 5, 4)."""
    d = quat.rotate(sensors_hat, BONE_AXIS[SENSOR_ROWS])
    return d.reshape(d.shape[:-2] + (FEATURE_DIM,))


def inertial_feature(readings: np.ndarray) -> np.ndarray:
    """Stacked bone directions d̂_b (…, 15) from six sensor orientations (…, 6, 4)."""
    return bone_directions(normalised_sensors(readings))


# ------------------------------------------------------------------ optical

def optical_feature(tips: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Stacked end effectors relative to the centre (…, 15); both already normalised."""
    tips = np.asarray(tips, dtype=np.float64)
    if tips.shape[-2:] != (len(END_EFFECTORS), 3):
        raise FeatureError(f"end effectors must be (…, {len(END_EFFECTORS)}, 3), got {tips.shape}")
    rel = tips - np.asarray(centre, dtype=np.float64)[..., None, :]
    return rel.reshape(rel.shape[:-2] + (FEATURE_DIM,))


@dataclass(frozen=True, eq=False)
class BodySurface:
    """An actor's mesh reduced to what the features need: five tip vertices (skinned
    exactly) and a surface quadrature for the centroid the camera sees: one vertex
    per occupied ``SURFACE_CELL_M`` cell of the rest mesh, standing for the cell's
    area, moving rigidly with its dominant joint (``common.kernels.surface``)."""

    joint: np.ndarray       # (S,) int32 joint each sample moves with
    local: np.ndarray       # (S, 3) sample position in that joint's frame
    normal: np.ndarray      # (S, 3) sample normal in that joint's frame (not unit)
    area: np.ndarray        # (S,) m²
    tip_joint: np.ndarray   # (5, K) int32 skinning joints of the tips
    tip_weight: np.ndarray  # (5, K)
    tip_local: np.ndarray   # (5, K, 3) tip position in each of those joints' frames

    @classmethod
    def of(cls, body: FittedBody, cell: float = SURFACE_CELL_M) -> "BodySurface":
        model = body.model
        lin, off = body.inv_bind_lin, body.inv_bind_off
        area_v, normal_v = _vertex_area_normals(model.verts, model.tris)
        key = np.floor(model.verts / cell).astype(np.int64)
        _, cell_of, n_cells = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        cell_of = cell_of.reshape(-1)
        # Each cell's sample: its vertex of largest area; the cell's area and normal go with it.
        order = np.lexsort((-area_v, cell_of))
        pick = order[np.r_[0, np.cumsum(n_cells)[:-1]]]
        area = np.bincount(cell_of, area_v)
        normal = np.stack([np.bincount(cell_of, normal_v[:, k]) for k in range(3)], axis=1)
        joint = model.w_idx[pick, 0].astype(np.int32)
        local = np.einsum("sab,sb->sa", lin[joint], model.verts[pick]) + off[joint]
        # Normals transform with the inverse transpose of the skinning's linear part.
        normal = np.einsum("sba,sb->sa", np.linalg.inv(lin[joint]), normal)
        tips = tip_vertices(model)
        t_joint = model.w_idx[tips].astype(np.int32)
        t_local = np.einsum("tkab,tb->tka", lin[t_joint], model.verts[tips]) + off[t_joint]
        return cls(joint, np.ascontiguousarray(local), np.ascontiguousarray(normal), area,
                   t_joint, model.w_val[tips].copy(), t_local)

    @property
    def n_samples(self) -> int:
        return len(self.area)

    def tips(self, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """End effector tips (N, 5, 3) for FK results (N, J, 3), (N, J, 4) (exact LBS)."""
        moved = quat.rotate(rot[:, self.tip_joint], self.tip_local) + pos[:, self.tip_joint]
        return np.einsum("ntka,tk->nta", moved, self.tip_weight)

    def centre(self, pos: np.ndarray, rot: np.ndarray,
               towards: np.ndarray = TOWARDS_CAMERA) -> np.ndarray:
        """Centroid (N, 3) of the surface seen from direction ``towards`` (unit)."""
        towards = np.asarray(towards, dtype=np.float64)
        right = np.cross(UP, towards)
        if np.linalg.norm(right) < 1e-6:
            raise FeatureError(f"view direction {towards} must not be vertical")
        right /= np.linalg.norm(right)
        out = np.empty((len(pos), 3))
        visible_centroids(np.ascontiguousarray(pos, np.float64), np.ascontiguousarray(rot, np.float64),
                          self.joint, self.local, self.normal, self.area, towards, right,
                          np.cross(towards, right), ZBUFFER_CELL_M, ZBUFFER_TOL_M, ZBUFFER_HALF_CELLS,
                          out)
        return out


def _vertex_area_normals(verts: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per vertex a third of its triangles' area, and the area-weighted normal (not unit)."""
    a, b, c = (verts[tris[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)  # length 2·area, outward for counter-clockwise triangles
    area_t = 0.5 * np.linalg.norm(cross, axis=1)
    area = np.zeros(len(verts))
    normal = np.zeros((len(verts), 3))
    for k in range(3):
        np.add.at(area, tris[:, k], area_t / 3.0)
        np.add.at(normal, tris[:, k], cross / 6.0)
    return area, normal


def tip_vertices(model) -> np.ndarray:
    """Per end effector the vertex dominated by its joints farthest from its base joint."""
    out = []
    dominant = model.w_idx[:, 0]
    for name in END_EFFECTORS:
        owners, base = _TIP_JOINTS[name]
        cand = np.flatnonzero(np.isin(dominant, [INDEX[o] for o in owners]))
        if cand.size == 0:
            raise FeatureError(f"body mesh has no vertices on {owners}")
        dist = np.linalg.norm(model.verts[cand] - model.joints[INDEX[base]], axis=1)
        out.append(cand[np.argmax(dist)])
    return np.array(out)
