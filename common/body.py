"""Body model (paper Sect. 3): skinned meshes, body parts, bind pose, fitting to an actor.

Two meshes share one rig: the *render* mesh (MakeHuman body, 13,380 vertices)
and the *tracker* mesh (its densest regions decimated, about 6,500 vertices;
the paper's has 6,449).  Both stand in the mesh's own rest (an A-pose), in
tracker axes (facing +Z, +Y up, left side at +X), metres.  Skinning of a pose on an actor:

    M_j(pose) = [G_j, p_j] ∘ [A_j, c_j] ∘ [B_j, J_j]^-1

with J_j the joint on the mesh, B_j the bind rotation (T-pose bone direction →
mesh bone direction), A_j the per-bone scale to the actor and c_j the offset
of the mesh joint from the actor's joint in the T-pose (zero except where the
two skeletons place a joint differently).  See docs/body_model.md.
"""
from __future__ import annotations

import hashlib
import os
import zipfile
from dataclasses import astuple, dataclass
from pathlib import Path

import numpy as np

from common import quat
from common.body_mesh import MAX_INFLUENCES, PARTS, SOURCES, TRACKER_VERTICES, build, shaped_render
from common.body_shape import AVERAGE, TARGET_DIR, BodyShape, shape_offsets, shape_targets
from common.config import DataError, cache_dir, data_dir
from common.kernels.skinning import lbs, skinning_matrices
from common.skeleton import INDEX, JOINTS, PARENTS, Skeleton
from common.skeleton import fk as forward_kinematics

__all__ = ["PARTS", "MESHES", "BodyError", "BodyModel", "FittedBody", "load_arrays",
           "load_shaped_render"]

MESHES: tuple[str, ...] = ("render", "tracker")
CACHE_VERSION = "body-1"

_N_JOINTS = len(JOINTS)
_TORSO = ("Hips", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head")
# The child that defines a joint's bone direction where there are several.
_MAIN_CHILD_NAME = {"Hips": "LowerBack", "Spine1": "Neck"}
# T-pose bone directions of the limbs; every other bone keeps the mesh's own direction.
_X, _Y = np.eye(3)[0], np.eye(3)[1]
_TPOSE_DIR = {"LeftArm": _X, "LeftForeArm": _X, "RightArm": -_X, "RightForeArm": -_X,
              "LeftUpLeg": -_Y, "LeftLeg": -_Y, "RightUpLeg": -_Y, "RightLeg": -_Y}
# Joints that mean the same place on every skeleton; they fix the torso's scale.
_ANCHORS = np.array([INDEX[n] for n in ("LeftUpLeg", "RightUpLeg", "LeftArm", "RightArm", "Head")])
_SCALE_PRIOR = 1e-4  # m²: pulls a torso axis the anchors leave undetermined to the height ratio
_MIN_AIM = 0.3       # a limb bone shorter than this share of the scaled mesh bone is degenerate
_MAX_SCALE_RATIO = 3.0


class BodyError(ValueError):
    """Unusable input to the body model (actor skeleton or pose arrays)."""


def _children() -> list[list[int]]:
    kids: list[list[int]] = [[] for _ in JOINTS]
    for j, p in enumerate(PARENTS):
        if p >= 0:
            kids[p].append(j)
    return kids


_CHILDREN = _children()
_MAIN_CHILD = np.array([INDEX[_MAIN_CHILD_NAME[n]] if n in _MAIN_CHILD_NAME
                        else (_CHILDREN[j][0] if _CHILDREN[j] else -1)
                        for j, n in enumerate(JOINTS)], dtype=np.int32)


# ------------------------------------------------------------ cache

def _cache_path(body_dir: Path, cache: Path, prefix: str, sources, key: list[str]) -> Path:
    """Cache file named by a hash of the version, settings and the sources' sizes/mtimes."""
    key = [CACHE_VERSION, *key]
    for name in sources:
        path = body_dir / name
        try:
            st = path.stat()
        except OSError as exc:
            raise DataError(f"body data file missing: {path}") from exc
        key.append(f"{name}:{st.st_size}:{st.st_mtime_ns}")
    return cache / f"{prefix}-{hashlib.sha1('|'.join(key).encode()).hexdigest()[:16]}.npz"


def _cached(path: Path, make) -> dict[str, np.ndarray]:
    """The arrays in ``path``, or ``make()``'s, written there atomically."""
    if path.exists():
        try:
            with np.load(path) as npz:
                return {k: npz[k] for k in npz.files}
        except (OSError, ValueError, zipfile.BadZipFile):
            pass  # unreadable (e.g. another numpy): rebuild it
    arrays = make()
    tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return arrays


def load_arrays(data: Path | None = None, cache: Path | None = None) -> dict[str, np.ndarray]:
    """Derived arrays of both meshes, from the cache or built (and cached) on first use."""
    body_dir = Path(data or data_dir()) / "body"
    path = _cache_path(body_dir, Path(cache or cache_dir()), "body", SOURCES,
                       [str(MAX_INFLUENCES), str(TRACKER_VERTICES)])
    return _cached(path, lambda: build(body_dir))


def load_shaped_render(shape: BodyShape, data: Path | None = None,
                       cache: Path | None = None) -> dict[str, np.ndarray]:
    """Render-mesh vertices and joints of a body shape, cached by shape (body_shape.py)."""
    body_dir = Path(data or data_dir()) / "body"
    sources = (*SOURCES, f"{TARGET_DIR}/macro.json", *shape_targets(body_dir, shape))
    path = _cache_path(body_dir, Path(cache or cache_dir()), "body-shape", sources,
                       [repr(astuple(shape))])
    return _cached(path, lambda: shaped_render(body_dir, shape_offsets(body_dir, shape)))


# ------------------------------------------------------------ bind pose

def _swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation taking unit vector a onto unit vector b."""
    q = np.concatenate([[1.0 + a @ b], np.cross(a, b)])
    if q[0] < 1e-12:  # opposite: any half turn about an axis perpendicular to a
        axis = np.cross(a, _X if abs(a[0]) < 0.9 else _Y)
        return np.concatenate([[0.0], axis / np.linalg.norm(axis)])
    return q / np.linalg.norm(q)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _tpose_positions(offsets: np.ndarray) -> np.ndarray:
    """Joint positions in the T-pose relative to the root joint."""
    pos = np.zeros((_N_JOINTS, 3))
    for j in range(1, _N_JOINTS):
        pos[j] = pos[PARENTS[j]] + offsets[j]
    return pos


def _height(tpose: np.ndarray) -> float:
    return float(tpose[INDEX["Head"], 1] - tpose[:, 1].min())


def _torso_affine(mesh: np.ndarray, actor: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis scale and shift mapping the mesh's T-pose anchors onto the actor's (least squares).

    Depth (z) is not measured by a T-pose skeleton: it takes the height ratio.
    """
    x, y = mesh[_ANCHORS], actor[_ANCHORS]
    scale = np.full(3, sigma)
    for k in (0, 1):
        dx, dy = x[:, k] - x[:, k].mean(), y[:, k] - y[:, k].mean()
        scale[k] = (dx @ dy + _SCALE_PRIOR * sigma) / (dx @ dx + _SCALE_PRIOR)
    shift = (y - scale * x).mean(axis=0)
    return scale, shift


# ------------------------------------------------------------ models

@dataclass(frozen=True, eq=False)
class BodyModel:
    """One skinned mesh in its own rest pose (A-pose), tracker axes, metres."""

    name: str
    verts: np.ndarray   # (V, 3)
    tris: np.ndarray    # (F, 3) int32, counter-clockwise seen from outside
    w_idx: np.ndarray   # (V, K) int32 joint indices, largest weight first
    w_val: np.ndarray   # (V, K) float64, rows sum to 1
    joints: np.ndarray  # (J, 3) joint positions on the mesh
    part_of: np.ndarray  # (V,) int8 index into PARTS (by dominant joint)
    shape: BodyShape = AVERAGE

    @classmethod
    def load(cls, mesh: str = "tracker", data: Path | None = None,
             cache: Path | None = None, shape: BodyShape = AVERAGE) -> "BodyModel":
        """The "render" or "tracker" mesh; ``data``/``cache`` default to common.config.

        ``shape`` (render mesh only: the tracker's mesh is the average body)
        moves the vertices and joints; triangles, weights and parts stay.
        """
        if mesh not in MESHES:
            raise BodyError(f"unknown body mesh {mesh!r}, expected one of {MESHES}")
        if mesh != "render" and shape != AVERAGE:
            raise BodyError(f"only the render mesh takes a body shape, not {mesh!r}")
        a = load_arrays(data, cache)
        verts, joints = a[f"{mesh}_verts"], a["joints"]
        if shape != AVERAGE:
            shaped = load_shaped_render(shape, data, cache)
            verts, joints = shaped["render_verts"], shaped["joints"]
        return cls(name=mesh, verts=verts, tris=a[f"{mesh}_tris"], w_idx=a[f"{mesh}_w_idx"],
                   w_val=a[f"{mesh}_w_val"], joints=joints, part_of=a[f"{mesh}_part"],
                   shape=shape)

    @property
    def parts(self) -> dict[str, np.ndarray]:
        """Vertex indices of the five disjoint body parts."""
        return {p: np.flatnonzero(self.part_of == i) for i, p in enumerate(PARTS)}

    @property
    def part_joints(self) -> dict[str, np.ndarray]:
        """Per part the joints whose rotation moves some of its vertices (the paper's X_b).

        A joint with weight on the part, or any ancestor of one; the root's
        translation and rotation affect every part.
        """
        out = {}
        for i, p in enumerate(PARTS):
            sel = self.part_of == i
            moving = set(np.unique(self.w_idx[sel][self.w_val[sel] > 0]).tolist())
            for j in list(moving):
                while PARENTS[j] >= 0:
                    j = int(PARENTS[j])
                    moving.add(j)
            out[p] = np.array(sorted(moving), dtype=np.int32)
        return out

    def bind_rotations(self) -> np.ndarray:
        """B_j (J, 4): takes joint j's T-pose bone direction onto the mesh's (shortest arc).

        Limbs (upper/lower arms and legs) straighten to ±X / -Y; torso, clavicles,
        feet keep their mesh direction (B = identity); hands and toes follow
        their parent.
        """
        bind = np.empty((_N_JOINTS, 4))
        for j, name in enumerate(JOINTS):
            m = _MAIN_CHILD[j]
            if m < 0:
                bind[j] = bind[PARENTS[j]]
                continue
            d = _unit(self.joints[m] - self.joints[j])
            bind[j] = _swing(_TPOSE_DIR.get(name, d), d)
        return bind

    def mesh_skeleton(self) -> Skeleton:
        """The skeleton with the mesh's own proportions: T-pose offsets B_parent^-1 (J_j - J_parent)."""
        bind = self.bind_rotations()
        offsets = np.zeros((_N_JOINTS, 3))
        for j in range(1, _N_JOINTS):
            p = PARENTS[j]
            offsets[j] = quat.rotate(quat.conj(bind[p]), self.joints[j] - self.joints[p])
        return Skeleton(offsets=offsets)

    def fit(self, actor: Skeleton, girth: float = 1.0) -> "FittedBody":
        """Scale the mesh to an actor skeleton; posing then uses the actor's FK.

        Limb bones stretch along the bone to the actor's bone length (girth by
        the height ratio σ); the torso takes a per-axis scale fitted to the
        actor's hips, shoulders and head; hands and toes scale by σ.  ``girth``
        widens the limbs' cross-sections and the torso's width and depth on top
        of that (a heavier or slimmer person on the same skeleton), leaving
        every joint where it was.
        """
        offsets = _check_actor(actor)
        if not (isinstance(girth, (int, float)) and 0.5 <= girth <= 2.0):
            raise BodyError(f"girth must be a number in 0.5-2, got {girth!r}")
        target = _tpose_positions(offsets)
        mesh_pos = _tpose_positions(self.mesh_skeleton().offsets)
        sigma = _height(target) / _height(mesh_pos)
        if not np.isfinite(sigma) or sigma <= 0.1:
            raise BodyError(f"actor skeleton has no usable height "
                            f"(head {_height(target):.3f} m above the feet)")
        scale, shift = _torso_affine(mesh_pos, target, sigma)
        if not (np.all(scale > sigma / _MAX_SCALE_RATIO) and np.all(scale < sigma * _MAX_SCALE_RATIO)):
            raise BodyError(f"actor torso proportions {np.round(scale / sigma, 2)} (x, y, z relative "
                            f"to height) are too far from the body mesh's")
        canon = self.bind_rotations()
        bind = np.empty((_N_JOINTS, 4))
        lin = np.empty((_N_JOINTS, 3, 3))
        off = np.empty((_N_JOINTS, 3))
        land = np.zeros((_N_JOINTS, 3))  # where each mesh joint lands in the actor's T-pose
        land[0] = shift
        for j, name in enumerate(JOINTS):
            m = _MAIN_CHILD[j]
            if name in _TORSO:
                bind[j], a = canon[j], np.diag(scale * (girth, 1.0, girth))
                for c in _CHILDREN[j]:
                    land[c] = land[j] + scale * (mesh_pos[c] - mesh_pos[j])
            elif m >= 0:
                bind[j], a, land[m] = self._aim(j, canon[j], target[m] - land[j], land[j], sigma,
                                                girth)
            else:
                bind[j], a = bind[PARENTS[j]], sigma * np.eye(3)
            lin[j] = a @ quat.to_matrix(bind[j]).T
            off[j] = land[j] - target[j] - lin[j] @ self.joints[j]
        bind_root = self.joints[0] - quat.rotate(bind[0], land[0]) - offsets[0]
        return FittedBody(model=self, actor=Skeleton(offsets=offsets), bind_rot=bind,
                          inv_bind_lin=lin, inv_bind_off=off, bind_root=bind_root,
                          girth=float(girth))

    def _aim(self, j: int, canon: np.ndarray, want: np.ndarray, start: np.ndarray, sigma: float,
             girth: float):
        """Bind rotation, scale and child landing of a limb bone aimed at the actor's child joint."""
        m = _MAIN_CHILD[j]
        bone = self.joints[m] - self.joints[j]
        length = np.linalg.norm(bone)
        if np.linalg.norm(want) < _MIN_AIM * sigma * length:
            # Degenerate actor bone: keep the mesh bone, scaled by σ, in its T-pose direction.
            aim, stretch = quat.rotate(quat.conj(canon), _unit(bone)), sigma
        else:
            aim, stretch = _unit(want), np.linalg.norm(want) / length
        cross = sigma * girth
        a = cross * np.eye(3) + (stretch - cross) * np.outer(aim, aim)
        return _swing(aim, _unit(bone)), a, start + stretch * length * aim


def _check_actor(actor: Skeleton) -> np.ndarray:
    offsets = np.asarray(getattr(actor, "offsets", None), dtype=np.float64)
    if offsets.shape != (_N_JOINTS, 3) or not np.isfinite(offsets).all():
        raise BodyError(f"actor skeleton needs finite offsets of shape ({_N_JOINTS}, 3), "
                        f"got {offsets.shape}")
    return offsets


@dataclass(frozen=True, eq=False)
class FittedBody:
    """A body model scaled to one actor: pose → vertices."""

    model: BodyModel
    actor: Skeleton
    bind_rot: np.ndarray      # (J, 4) B_j
    inv_bind_lin: np.ndarray  # (J, 3, 3) A_j B_j^-1
    inv_bind_off: np.ndarray  # (J, 3) c_j - A_j B_j^-1 J_j
    bind_root: np.ndarray     # (3,) root position of the bind pose
    girth: float = 1.0        # cross-section scale on top of the skeleton's (BodyModel.fit)

    @property
    def tris(self) -> np.ndarray:
        return self.model.tris

    @property
    def parts(self) -> dict[str, np.ndarray]:
        return self.model.parts

    def bind_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(root_pos, local_rot) with G_j = B_j: the mesh's own posture on this actor.

        For the mesh's own skeleton, skinning it gives back the mesh exactly.
        """
        local = quat.mul(quat.conj(self.bind_rot[PARENTS]), self.bind_rot)
        local[0] = self.bind_rot[0]
        return self.bind_root.copy(), local

    def fk(self, root_pos, local_rot) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions (J, 3) and global rotations (J, 4) of the actor in a pose."""
        return forward_kinematics(self.actor, root_pos, local_rot)

    def matrices(self, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Skinning matrices (J, 3, 4) from FK results."""
        pos = np.ascontiguousarray(pos, dtype=np.float64)
        rot = np.ascontiguousarray(rot, dtype=np.float64)
        if pos.shape != (_N_JOINTS, 3) or rot.shape != (_N_JOINTS, 4):
            raise BodyError(f"FK results must be ({_N_JOINTS}, 3) and ({_N_JOINTS}, 4), "
                            f"got {pos.shape} and {rot.shape}")
        out = np.empty((_N_JOINTS, 3, 4))
        skinning_matrices(pos, rot, self.inv_bind_lin, self.inv_bind_off, out)
        return out

    def skin_fk(self, pos: np.ndarray, rot: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Vertices (V, 3) from FK results (for callers that already ran FK)."""
        if out is None:
            out = np.empty_like(self.model.verts)
        elif (out.shape != self.model.verts.shape or out.dtype != np.float64
              or not out.flags.c_contiguous):
            raise BodyError(f"out must be a C-contiguous float64 array {self.model.verts.shape}")
        lbs(self.model.verts, self.model.w_idx, self.model.w_val, self.matrices(pos, rot), out)
        return out

    def skin(self, root_pos, local_rot, out: np.ndarray | None = None) -> np.ndarray:
        """Vertices (V, 3) of the body in a pose (root position, local rotations (J, 4))."""
        return self.skin_fk(*self.fk(root_pos, local_rot), out=out)
