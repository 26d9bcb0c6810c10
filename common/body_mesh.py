"""Deriving the body meshes from the MakeHuman/Anny source files (run once, then cached).

Render mesh: the MakeHuman ``body`` group of ``legacy_default.obj`` (metres),
quads split, unreferenced vertices dropped, checked closed and wound outward.
Tracker mesh: the render mesh with its densest regions decimated.  Skinning
weights (``weights.cmu_mb.json``, 31 rig bones) are folded onto the 23
tracker joints; joint positions are the rig's bone heads (joint cubes of
``base.obj``, decimetres).  Axes are measured on the asset and brought to the
tracker's: facing +Z, +Y up, left side at +X.  See docs/body_model.md.
"""
from __future__ import annotations

import json
from pathlib import Path

import fast_simplification
import numpy as np
from scipy.spatial import cKDTree

from common.config import DataError
from common.skeleton import INDEX, JOINT_PARTS, JOINTS

PARTS: tuple[str, ...] = ("larm", "rarm", "lleg", "rleg", "body")
MAX_INFLUENCES = 4
TRACKER_VERTICES = 6449
SOURCES = ("legacy_default.obj", "base.obj", "rig.cmu_mb.json", "weights.cmu_mb.json",
           "basemesh_vertex_groups.json")

_N_JOINTS = len(JOINTS)
_BASE_VERTICES = 19158
_DECIMETRE = 0.1
# Rig bones the tracker folds into a neighbour (architecture.md, "Skeleton").
_FOLDED = {"LHipJoint": "Hips", "RHipJoint": "Hips",
           "LThumb": "LeftHand", "LeftFingerBase": "LeftHand", "LeftHandFinger1": "LeftHand",
           "RThumb": "RightHand", "RightFingerBase": "RightHand", "RightHandFinger1": "RightHand"}
_JOINT_PART = np.array([PARTS.index(p) for p in JOINT_PARTS], dtype=np.int8)
# Smaller weights are dropped: the source has stray ones (e.g. 0.06 % of the left
# index finger on a right-hand vertex) that would tie the arms together in X_b.
_MIN_WEIGHT = 0.01
# Gentler than the library's default 7, which pinches non-manifold edges into
# the head and toes of this mesh.
_DECIMATION_AGG = 3.0


# ---------------------------------------------------------------- source files

def _read_obj(path: Path) -> tuple[np.ndarray, list[list[int]]]:
    """Vertices and 0-based polygon vertex indices of an OBJ file."""
    verts, faces = [], []
    try:
        with open(path) as fh:
            for line in fh:
                if line.startswith("v "):
                    verts.append(line.split()[1:4])
                elif line.startswith("f "):
                    faces.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
        v = np.asarray(verts, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read mesh {path}: {exc}") from exc
    if v.ndim != 2 or v.shape[1] != 3 or not faces:
        raise DataError(f"mesh {path} has no usable vertices/faces")
    return v, faces


def _read_json(path: Path) -> dict:
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read {path}: {exc}") from exc


def _triangulate(faces: list[list[int]], verts: np.ndarray) -> np.ndarray:
    """Triangles keeping each polygon's winding; quads split along the shorter diagonal."""
    tris = np.array([f for f in faces if len(f) == 3], dtype=np.int32).reshape(-1, 3)
    quads = np.array([f for f in faces if len(f) == 4], dtype=np.int32).reshape(-1, 4)
    if len(tris) + len(quads) != len(faces):
        raise DataError("mesh has faces with more than 4 vertices (only triangles and quads)")
    a, b, c, d = (verts[quads[:, k]] for k in range(4))
    short_ac = (np.sum((a - c) ** 2, axis=1) <= np.sum((b - d) ** 2, axis=1))[:, None]
    first = np.where(short_ac, quads[:, [0, 1, 2]], quads[:, [0, 1, 3]])
    second = np.where(short_ac, quads[:, [0, 2, 3]], quads[:, [1, 2, 3]])
    return np.concatenate([tris, first, second])


def _orient_outward(verts: np.ndarray, tris: np.ndarray, what: str) -> np.ndarray:
    """Check the mesh is closed and consistently wound; return it wound outward."""
    e = tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    n = len(verts)
    keys = e[:, 0] * n + e[:, 1]
    if len(np.unique(keys)) != len(keys) or not np.isin(e[:, 1] * n + e[:, 0], keys).all():
        raise DataError(f"{what} mesh is not closed and consistently wound")
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    volume = np.einsum("ij,ij->", a, np.cross(b, c)) / 6.0
    return tris if volume > 0 else tris[:, ::-1].copy()


def _group(groups: dict, name: str) -> np.ndarray:
    """Vertex indices of a basemesh vertex group (inclusive index ranges)."""
    if name not in groups:
        raise DataError(f"vertex group {name!r} missing from basemesh_vertex_groups.json")
    return np.concatenate([np.arange(a, b + 1) for a, b in groups[name]])


def _rig_joints(base: np.ndarray, rig: dict, groups: dict) -> np.ndarray:
    """Tracker joint positions: heads of the rig bones of the same name (metres, mesh axes)."""
    joints = np.empty((_N_JOINTS, 3))
    for j, name in enumerate(JOINTS):
        head = rig.get(name, {}).get("head")
        if head is None:
            raise DataError(f"rig has no bone {name!r}")
        if head["strategy"] == "CUBE":
            joints[j] = base[_group(groups, head["cube_name"])].mean(axis=0)
        elif head["strategy"] == "MEAN":
            joints[j] = base[head["vertex_indices"]].mean(axis=0)
        else:
            raise DataError(f"rig bone {name}: unknown joint strategy {head['strategy']!r}")
    return joints


def _measured_axes(base: np.ndarray, groups: dict) -> np.ndarray:
    """Rotation taking the mesh's axes to the tracker's (facing +Z, +Y up, left at +X).

    Left from the l-/r- joint cubes, up from ankles to head, front from the
    toes and eyes; snapped to the nearest axis permutation (the asset is axis
    aligned; the measurement only decides which way).
    """
    def centre(names):
        return np.mean([base[_group(groups, n)].mean(axis=0) for n in names], axis=0)
    lefts = [n for n in groups if n.startswith("joint-l-")]
    rights = ["joint-r-" + n[len("joint-l-"):] for n in lefts]
    left = centre(lefts) - centre(rights)
    up = centre(["joint-head"]) - centre(["joint-l-ankle", "joint-r-ankle"])
    front = (centre(["joint-l-toe-3-1", "joint-r-toe-3-1", "joint-l-eye", "joint-r-eye"])
             - centre(["joint-l-ankle", "joint-r-ankle", "joint-head"]))
    up = up / np.linalg.norm(up)
    left = left - (left @ up) * up
    left = left / np.linalg.norm(left)
    if np.cross(left, up) @ front <= 0:
        raise DataError("body mesh looks mirrored: its front is not left × up")
    measured = np.stack([left, up, np.cross(left, up)])
    snapped = np.zeros((3, 3))
    snapped[np.arange(3), np.abs(measured).argmax(axis=1)] = np.sign(
        measured[np.arange(3), np.abs(measured).argmax(axis=1)])
    if abs(np.linalg.det(snapped) - 1.0) > 1e-9 or np.trace(snapped @ measured.T) < 1 + 2 * np.cos(0.3):
        raise DataError("body mesh is not axis aligned (facing/left directions off by > 17°)")
    return snapped


def _dense_weights(weights: dict) -> np.ndarray:
    """(base vertices, J) weights on the tracker joints, folded bones summed in."""
    dense = np.zeros((_BASE_VERTICES, _N_JOINTS))
    for bone, pairs in weights.items():
        name = _FOLDED.get(bone, bone)
        if name not in INDEX:
            raise DataError(f"weights for unknown rig bone {bone!r}")
        pairs = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)
        np.add.at(dense[:, INDEX[name]], pairs[:, 0].astype(np.int64), pairs[:, 1])
    return dense


def _normalised(dense: np.ndarray) -> np.ndarray:
    total = dense.sum(axis=1, keepdims=True)
    if (total <= 0).any():
        raise DataError(f"{int((total <= 0).sum())} mesh vertices carry no skinning weight")
    return dense / total


def _top_k(dense: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k largest weights per vertex (none below _MIN_WEIGHT), renormalised, largest first."""
    idx = np.argsort(-dense, axis=1, kind="stable")[:, :k]
    val = np.take_along_axis(dense, idx, axis=1)
    val = np.where(val >= _MIN_WEIGHT, val, 0.0)
    return idx.astype(np.int32), val / val.sum(axis=1, keepdims=True)


# ------------------------------------------------------------ closest point

def _closest_on_triangles(p, a, b, c):
    """Closest point on triangles (a, b, c) to points p (all (n, 3)): barycentrics, distances."""
    ab, ac = b - a, c - a
    normal = np.cross(ab, ac)
    nn = np.einsum("ij,ij->i", normal, normal)
    ap = p - a
    safe = np.where(nn > 0, nn, 1.0)
    v = np.einsum("ij,ij->i", np.cross(ap, ac), normal) / safe
    w = np.einsum("ij,ij->i", np.cross(ab, ap), normal) / safe
    bary = np.stack([1 - v - w, v, w], axis=1)
    inside = (nn > 0) & (bary >= 0).all(axis=1)
    proj = a + v[:, None] * ab + w[:, None] * ac
    best = np.where(inside, np.linalg.norm(p - proj, axis=1), np.inf)
    # Outside the triangle the closest point lies on an edge.
    for i, j in ((0, 1), (1, 2), (2, 0)):
        s, e = (a, b, c)[i], (a, b, c)[j]
        se = e - s
        length2 = np.maximum(np.einsum("ij,ij->i", se, se), 1e-300)
        t = np.clip(np.einsum("ij,ij->i", p - s, se) / length2, 0.0, 1.0)
        d = np.linalg.norm(p - (s + t[:, None] * se), axis=1)
        better = ~inside & (d < best)
        best = np.where(better, d, best)
        edge = np.zeros((len(p), 3))
        edge[:, i], edge[:, j] = 1 - t, t
        bary = np.where(better[:, None], edge, bary)
    return bary, best


def closest_points(points: np.ndarray, verts: np.ndarray, tris: np.ndarray):
    """For each point the closest triangle of a mesh: (triangle index, barycentrics, distance).

    Exact: a triangle of radius r (centroid to farthest corner) can only beat
    the best distance d found so far if its centroid lies within d + r.
    Triangles are searched in bins of similar radius, small ones first, so
    that d is tight before the few large triangles are searched.
    """
    corners = verts[tris]
    centroid = corners.mean(axis=1)
    radius = np.linalg.norm(corners - centroid[:, None], axis=2).max(axis=1)
    best_d, _ = cKDTree(verts).query(points)
    best_d = best_d + 1e-12
    best_t = np.full(len(points), -1, dtype=np.int64)
    best_b = np.zeros((len(points), 3))
    size_bin = np.floor(np.log2(np.maximum(radius, 1e-6))).astype(np.int64)
    for b in np.unique(size_bin):
        sel = np.flatnonzero(size_bin == b)
        cand = cKDTree(centroid[sel]).query_ball_point(points, best_d + radius[sel].max())
        owner = np.repeat(np.arange(len(points)), [len(c) for c in cand])
        if len(owner) == 0:
            continue
        tri = sel[np.concatenate([np.asarray(c, dtype=np.int64) for c in cand])]
        bary, dist = _closest_on_triangles(points[owner], *(corners[tri, k] for k in range(3)))
        order = np.lexsort((dist, owner))
        first = order[np.r_[0, np.flatnonzero(np.diff(owner[order])) + 1]]
        who = owner[first]
        better = dist[first] < best_d[who]
        who, first = who[better], first[better]
        best_d[who], best_t[who], best_b[who] = dist[first], tri[first], bary[first]
    return best_t, best_b, best_d


# ------------------------------------------------------------ tracker mesh

def _triangle_areas(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _decimate_dense_regions(verts: np.ndarray, tris: np.ndarray, region: np.ndarray):
    """The tracker mesh: regions (by dominant joint) denser than a common density are decimated.

    The MakeHuman mesh spends a third of its vertices on the head and a quarter
    on the hands; decimating only the regions denser than the density δ that
    leaves TRACKER_VERTICES keeps a body part's vertex share close to its area
    share (the paper's visibility is a vertex ratio).  Region borders are kept
    exactly, so the pieces weld back into one closed mesh.
    """
    r0, r1, r2 = region[tris[:, 0]], region[tris[:, 1]], region[tris[:, 2]]
    tri_region = np.where((r1 == r2) & (r0 != r1), r1, r0)  # majority, else the first corner's
    pieces = [_Piece(verts, tris, np.flatnonzero(tri_region == r)) for r in np.unique(tri_region)]
    density = _common_density(tris, pieces)
    keep = np.ones(len(tris), dtype=bool)
    points, kept_tris = [verts], []
    for piece in pieces:
        if piece.count <= density * piece.area:
            continue
        keep[piece.tris] = False
        new_p, new_t = piece.decimate(verts, tris, density * piece.area)
        index = _weld_border(verts[piece.border], piece.border, new_p, sum(len(p) for p in points))
        points.append(new_p[index >= len(verts)])
        kept_tris.append(index[new_t])
    all_t = np.concatenate([tris[keep]] + kept_tris)
    used = np.unique(all_t)
    return np.concatenate(points)[used], np.searchsorted(used, all_t).astype(np.int32)


class _Piece:
    """The triangles of one region: vertex count, area, border vertices."""

    def __init__(self, verts: np.ndarray, tris: np.ndarray, subset: np.ndarray):
        self.tris = subset
        self.used = np.unique(tris[subset])
        self.count = len(self.used)
        self.area = float(_triangle_areas(verts, tris[subset]).sum())
        self.border = _border_vertices(tris[subset])

    def decimate(self, verts: np.ndarray, tris: np.ndarray, n_verts: float):
        """Quadric decimation to about n_verts vertices, border untouched."""
        local = np.searchsorted(self.used, tris[self.tris]).astype(np.int32)
        # A triangulated surface has F = 2V - B - 2χ faces (B border vertices, χ its Euler number).
        euler = self.count - len(_edges(local)[0]) + len(local)
        target = max(4, round(2 * n_verts - len(self.border) - 2 * euler))
        return fast_simplification.simplify(verts[self.used], local, target_count=target,
                                            agg=_DECIMATION_AGG, preserve_border=True)


def _common_density(tris: np.ndarray, pieces: list[_Piece]) -> float:
    """Vertices per m² that leaves about TRACKER_VERTICES once denser pieces are decimated."""
    def total(density: float) -> float:
        dense = [p for p in pieces if p.count > density * p.area]
        sparse = [p.tris for p in pieces if p.count <= density * p.area]
        kept = len(np.unique(tris[np.concatenate(sparse)])) if sparse else 0
        return kept + sum(max(density * p.area - len(p.border), 0.0) for p in dense)

    lo, hi = 0.0, max(p.count / p.area for p in pieces)
    for _ in range(50):  # bisection: total() grows with the density
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if total(mid) < TRACKER_VERTICES else (lo, mid)
    return hi


def _edges(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges and how many triangles use each."""
    edges = np.sort(tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(edges, axis=0, return_counts=True)


def _border_vertices(tris: np.ndarray) -> np.ndarray:
    edges, count = _edges(tris)
    return np.unique(edges[count == 1])


def _weld_border(border_p: np.ndarray, border_index: np.ndarray, new_p: np.ndarray,
                 first_new: int) -> np.ndarray:
    """Global vertex index of each decimated point: border points keep their original one."""
    dist, near = cKDTree(new_p).query(border_p)
    if dist.max() > 0.0 or len(np.unique(near)) != len(border_p):
        raise DataError("mesh decimation moved a region border")
    index = np.full(len(new_p), -1, dtype=np.int64)
    index[near] = border_index
    fresh = index < 0
    index[fresh] = first_new + np.arange(int(fresh.sum()))
    return index


# ------------------------------------------------------------ both meshes

def _read_base(body_dir: Path):
    """legacy_default.obj (metres) with its faces, and base.obj in its own decimetres."""
    legacy, faces = _read_obj(body_dir / "legacy_default.obj")
    base_dm, _ = _read_obj(body_dir / "base.obj")
    if legacy.shape != (_BASE_VERTICES, 3) or base_dm.shape != legacy.shape:
        raise DataError("legacy_default.obj/base.obj do not have the MakeHuman base vertex list")
    if np.abs(base_dm * _DECIMETRE - legacy).max() > 1e-6:
        raise DataError("base.obj (decimetres) and legacy_default.obj (metres) disagree")
    return legacy, faces, base_dm


def shaped_render(body_dir: Path, offsets_dm: np.ndarray) -> dict[str, np.ndarray]:
    """Render-mesh vertices and joints of the base mesh moved by per-vertex offsets
    (base.obj order, decimetres: a body shape's targets), derived as build() derives them.

    Triangles, weights and parts stay the average body's: a shape moves vertices,
    and the axes are measured on the average body (a shape must not turn them).
    With zero offsets the result equals build()'s exactly.
    """
    legacy, faces, base_dm = _read_base(body_dir)
    groups = _read_json(body_dir / "basemesh_vertex_groups.json")
    axes = _measured_axes(base_dm * _DECIMETRE, groups)
    used = np.unique(np.concatenate(faces))  # the render vertices, as build() keeps them
    verts = (legacy + _DECIMETRE * offsets_dm)[used] @ axes.T
    joints = _rig_joints((base_dm + offsets_dm) * _DECIMETRE,
                         _read_json(body_dir / "rig.cmu_mb.json"), groups) @ axes.T
    return {"render_verts": verts, "joints": joints}


def build(body_dir: Path) -> dict[str, np.ndarray]:
    """Derive both meshes from the source files (seconds; the result is cached)."""
    legacy, faces, base = _read_base(body_dir)
    base = base * _DECIMETRE
    groups = _read_json(body_dir / "basemesh_vertex_groups.json")
    axes = _measured_axes(base, groups)
    joints = _rig_joints(base, _read_json(body_dir / "rig.cmu_mb.json"), groups) @ axes.T
    dense = _dense_weights(_read_json(body_dir / "weights.cmu_mb.json").get("weights", {}))

    tris_full = _triangulate(faces, legacy)
    used = np.unique(tris_full)
    compact = np.full(_BASE_VERTICES, -1, dtype=np.int32)
    compact[used] = np.arange(len(used), dtype=np.int32)
    render_v = legacy[used] @ axes.T
    render_t = _orient_outward(render_v, compact[tris_full], "render")
    render_w = _normalised(dense[used])

    tracker_v, tracker_t = _decimate_dense_regions(render_v, render_t, render_w.argmax(axis=1))
    tracker_t = _orient_outward(tracker_v, tracker_t, "tracker")
    if not 5000 <= len(tracker_v) <= 8000:
        raise DataError(f"decimation gave {len(tracker_v)} vertices, expected 5000-8000")
    tri, bary, _ = closest_points(tracker_v, render_v, render_t)
    tracker_w = np.einsum("vk,vkj->vj", bary, render_w[render_t[tri]])

    out = {"joints": joints}
    for name, v, t, w in (("render", render_v, render_t, render_w),
                          ("tracker", tracker_v, tracker_t, tracker_w)):
        idx, val = _top_k(w, MAX_INFLUENCES)
        out.update({f"{name}_verts": v, f"{name}_tris": t, f"{name}_w_idx": idx,
                    f"{name}_w_val": val, f"{name}_part": _JOINT_PART[idx[:, 0]]})
    return out
