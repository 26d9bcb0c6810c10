"""Tracker stage 6: the generative energy (paper Sect. 5, Eq. 3-5) and its gradient.

    d(M_X, M_I) = 1/M Σ_{v ∈ C_X^M} min_{p ∈ M_I} |p - v| + 1/N Σ_{e ∈ E_I^N} min_{v ∈ S} |e - v|

M_I = the observed person's points, E_I^N = their first N geodesic extrema,
M_X = the tracker mesh skinned in pose X, C_X^M = M visible mesh vertices
(the virtual depth image's extrema), S ⊆ M_X the vertices Eq. 5 searches
(all of M_X by default; the visibility model's surface in the tracker, see
:mod:`common.tracker.visibility`).  Nearest neighbours come from uniform
grids (exact); the gradient holds them fixed (the distance function is
differentiable wherever the nearest neighbour is unique and the distance
non-zero, i.e. almost everywhere).  See docs/tracker_stages.md, section 6.

Beyond the paper (variant ``hdbi``): an optional orientation term
λ Σ_b w_b Σ_a |R_b(X) a_b - a_b^IMU|² over the axis of each IMU along its
bone and, for the bones whose joints can take a twist, one across it too,
i.e. their whole measured orientation (:func:`orientation_targets`); see
docs/tracker_stages.md, "Beyond the paper: hdbi".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import quat
from common.body import FittedBody
from common.kernels import energy as kernel
from common.kernels.nngrid import grid_fill, grid_layout
from common.kernels.posing import Rig, pose_joints, pose_matrices, skin_all
from common.sensors import BONE_AXIS, IMU_BONE_INDEX, IMU_NAMES, MOUNTS
from common.skeleton import DOF_AXIS, DOF_JOINT, DOF_TRANSLATION, JOINTS, N_PARAMS, PARENTS

CLOUD_CELL = 0.07   # m; grid edge for the observed points (queries lie up to ~20 cm off them)
VERTEX_CELL = 0.04  # m; grid edge for the skinned mesh (vertices ~2 cm apart)
COARSE_CELL = 0.05  # m; one seed vertex per cube of this edge (rest mesh)
MAX_CELLS = 1 << 16  # a grid with more cells gets larger ones


class EnergyError(ValueError):
    """Input the energy cannot be evaluated on."""


def _rig(fitted: FittedBody) -> Rig:
    if not (PARENTS[0] == -1 and np.all(PARENTS[1:] < np.arange(1, len(PARENTS)))):
        raise EnergyError("the skeleton's joints must list parents before children, root first")
    rotational = ~DOF_TRANSLATION
    cols = [np.flatnonzero((DOF_JOINT == j) & rotational) for j in range(len(JOINTS))]
    col_start = np.concatenate([[0], np.cumsum([len(c) for c in cols])]).astype(np.int32)
    m = fitted.model
    if m.w_idx.min() < 0 or m.w_idx.max() >= len(JOINTS):
        raise EnergyError("skinning weights index joints outside the skeleton")
    c = np.ascontiguousarray
    own = np.array   # a copy: PoseModel.refit writes these in place
    adj_start, adj = _adjacency(m.tris, len(m.verts))
    return Rig(parents=c(PARENTS, np.int32), offsets=own(fitted.actor.offsets, np.float64),
               col_start=col_start, cols=np.concatenate(cols).astype(np.int32),
               dof_axis=c(DOF_AXIS, np.float64),
               trans=np.flatnonzero(DOF_TRANSLATION).astype(np.int32),
               lin=own(fitted.inv_bind_lin, np.float64), off=own(fitted.inv_bind_off, np.float64),
               verts=c(m.verts, np.float64), w_idx=c(m.w_idx, np.int32),
               w_val=c(m.w_val, np.float64), adj_start=adj_start, adj=adj)


def _adjacency(tris: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Mesh neighbours as CSR (start int32[V+1], neighbours int32[E]), each edge both ways."""
    t = np.asarray(tris, dtype=np.int64)
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    edges = np.unique(np.concatenate([edges, edges[:, ::-1]]), axis=0)
    start = np.searchsorted(edges[:, 0], np.arange(n_vertices + 1)).astype(np.int32)
    return start, edges[:, 1].astype(np.int32)


def coarse_vertices(verts: np.ndarray, cell: float) -> np.ndarray:
    """One vertex per occupied cube of edge ``cell`` (the first in index order), sorted."""
    keys = np.floor((verts - verts.min(axis=0)) / cell).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first).astype(np.int32)


def new_work(rig: Rig) -> kernel.Work:
    """Scratch buffers for one evaluation at a time (not shared between threads)."""
    nj, nv = len(rig.parents), len(rig.verts)
    return kernel.Work(pos=np.empty((nj, 3)), rot=np.empty((nj, 4)), axes=np.empty((N_PARAMS, 3)),
                       mats=np.empty((nj, 3, 4)), acc_a=np.empty((nj, 3)), acc_b=np.empty((nj, 3)),
                       verts=np.empty((nv, 3)), cell=np.array([VERTEX_CELL]), origin=np.empty(3),
                       dims=np.empty(3, np.int64), start=np.empty(MAX_CELLS + 1, np.int32),
                       order=np.empty(nv, np.int32), cell_id=np.empty(nv, np.int32),
                       cache=np.empty((nv, 3)), stamp=np.zeros(nv, np.int64),
                       tick=np.zeros(1, np.int64))


class PoseModel:
    """A fitted tracker body posed straight from the 42 parameters (numba FK and skinning).

    Holds one set of scratch buffers: one evaluation at a time.
    """

    def __init__(self, fitted: FittedBody):
        if not isinstance(fitted, FittedBody):
            raise EnergyError(f"need a FittedBody, got {type(fitted).__name__}")
        self.fitted = fitted
        self.rig = _rig(fitted)
        self.work = new_work(self.rig)
        self.all_vertices = np.arange(len(self.rig.verts), dtype=np.int32)
        # Where the solver's walks for Eq. 5 start: the nearest of these (about 1 in 8).
        self.coarse = coarse_vertices(self.rig.verts, COARSE_CELL)

    @property
    def n_vertices(self) -> int:
        return len(self.rig.verts)

    def refit(self, fitted: FittedBody) -> None:
        """Pose another fit of the same body model from now on (the actor calibration's
        trials): the rig's skeleton and bind arrays change in place, so solvers built
        on this model follow without being rebuilt."""
        if not isinstance(fitted, FittedBody) or fitted.model is not self.fitted.model:
            raise EnergyError("refit needs a fit of the same body model")
        self.rig.offsets[:] = fitted.actor.offsets
        self.rig.lin[:] = fitted.inv_bind_lin
        self.rig.off[:] = fitted.inv_bind_off
        self.fitted = fitted

    def joints(self, params) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions (J, 3) and global rotations (J, 4) in pose ``params``."""
        w = self.work
        pose_joints(self.rig, check_params(params), w.pos, w.rot, w.axes)
        return w.pos.copy(), w.rot.copy()

    def skin(self, params, out: np.ndarray | None = None) -> np.ndarray:
        """Vertices (V, 3) in pose ``params`` (into ``out`` when given)."""
        shape = (self.n_vertices, 3)
        if out is None:
            out = np.empty(shape)
        elif out.shape != shape or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise EnergyError(f"out must be a C-contiguous float64 array {shape}")
        w = self.work
        pose_matrices(self.rig, check_params(params), w.pos, w.rot, w.axes, w.mats)
        skin_all(self.rig, w.mats, out)
        return out


@dataclass(frozen=True)
class Observation:
    """What one depth frame offers the energy: M_I and E_I^N, with M_I's search structures."""

    cloud: kernel.Cloud  # points (n, 3) M_I and their grid
    extrema: np.ndarray  # (N, 3) geodesic extrema E_I^N

    @property
    def points(self) -> np.ndarray:
        return self.cloud.points

    @property
    def n(self) -> int:
        return len(self.extrema)


def observe(points, extrema, n_extrema: int = 50, cell: float = CLOUD_CELL) -> Observation:
    """Observation from the person's points (stage 1, ``Segmentation.points``) and the
    first ``n_extrema`` of their geodesic extrema (stage 2, ``Extrema.points``)."""
    cloud = _points(points, "points")
    extrema = _points(extrema, "extrema")[:n_extrema]
    if len(cloud) == 0:
        raise EnergyError("the observed point cloud is empty")
    if not (cell > 0 and np.isfinite(cell)):
        raise EnergyError(f"grid cell must be a positive distance, got {cell!r}")
    origin, dims = np.empty(3), np.empty(3, np.int64)
    cell = grid_layout(cloud, float(cell), MAX_CELLS, origin, dims)
    start = np.empty(int(np.prod(dims)) + 1, np.int32)
    order = np.empty(len(cloud), np.int32)
    grid_fill(cloud, origin, cell, dims, start, order, np.empty(len(cloud), np.int32))
    return Observation(kernel.Cloud(cloud, origin, dims, cell, start, order),
                       np.ascontiguousarray(extrema))


# A sensor axis across its bone (x -> y, y -> z): with the bone axis, a whole orientation.
_CROSS_AXIS = np.roll(BONE_AXIS, 1, axis=1)
# Both axes in their bone's frame (the model's axis is G_bone[this]), per sensor.
_BONE_LOCAL = quat.rotate(MOUNTS, BONE_AXIS)
_CROSS_LOCAL = quat.rotate(MOUNTS, _CROSS_AXIS)
NO_ORIENTATION = kernel.Orient(np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros((0, 3)),
                               np.zeros(0))


def bone_axes(offsets: np.ndarray) -> np.ndarray:
    """(6, 3) each IMU bone's own direction in its frame, for a skeleton's ``offsets``
    (J, 3): towards its only child (the hand of a forearm, the foot of a shin), or
    the nominal sensor's bone axis where the bone has none (Hips, Head).

    The sensor axes at rest need not lie along a real skeleton's bones (CMU's
    forearms point 8-18° off the X axis), and a direction compared along a sensor
    axis off the bone also compares the bone's twist about itself: a forearm the
    model twists the other way from the person's (its elbow bent on the other
    branch of the upper arm's roll) looked twice that angle off.
    """
    off = np.asarray(offsets, dtype=np.float64)
    if off.shape != (len(PARENTS), 3) or not np.isfinite(off).all():
        raise EnergyError(f"skeleton offsets must be finite ({len(PARENTS)}, 3), got {off.shape}")
    axes = _BONE_LOCAL.copy()
    for b, j in enumerate(IMU_BONE_INDEX):
        kids = np.flatnonzero(PARENTS == j)
        if kids.size == 1 and np.linalg.norm(off[kids[0]]) > 1e-9:
            axes[b] = off[kids[0]] / np.linalg.norm(off[kids[0]])
    return axes


def orientation_targets(sensors_cam, weights, whole=None, axes=None) -> kernel.Orient:
    """The orientation term for IMU readings already in camera space.

    ``sensors_cam`` (6, 4): the virtual-sensor orientations q_b the IMUs
    measured (``RootOrientation.sensors_in_camera``), in ``IMU_NAMES`` order;
    ``weights`` (6,): λ·w_b per sensor, 0 leaves a sensor out.  The target of
    sensor b is its bone's axis a_b (``axes`` (6, 3) in the bone's frame, from
    :func:`bone_axes`; the nominal sensor axes M_b·d_b when left out) as q_b
    reads it, q_b ∘ M_b⁻¹ [a_b]: the bone's measured direction; where ``whole``
    (6,) bool is set, also a sensor axis across the bone, so the term holds that
    bone's whole orientation, its twist too.
    """
    q = np.asarray(sensors_cam, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    n = len(IMU_NAMES)
    if q.shape != (n, 4) or not np.isfinite(q).all():
        raise EnergyError(f"sensor orientations must be finite ({n}, 4), got {q.shape}")
    if w.shape != (n,) or not (np.isfinite(w).all() and (w >= 0).all()):
        raise EnergyError(f"orientation weights must be {n} finite numbers >= 0, got {w!r}")
    whole = np.zeros(n, bool) if whole is None else np.asarray(whole, dtype=bool)
    if whole.shape != (n,):
        raise EnergyError(f"whole must name {n} sensors, got shape {whole.shape}")
    axes = _BONE_LOCAL if axes is None else np.asarray(axes, dtype=np.float64)
    if axes.shape != (n, 3) or not np.isfinite(axes).all():
        raise EnergyError(f"bone axes must be finite ({n}, 3), got {axes.shape}")
    along, across = np.flatnonzero(w > 0), np.flatnonzero((w > 0) & whole)
    sensor = np.concatenate([along, across])
    # The bone's axis in the sensor's frame: M_b⁻¹ [a_b].
    axis = np.concatenate([quat.rotate(quat.conj(MOUNTS[along]), axes[along]),
                           _CROSS_AXIS[across]])
    local = np.concatenate([axes[along], _CROSS_LOCAL[across]])
    c = np.ascontiguousarray
    return kernel.Orient(c(IMU_BONE_INDEX[sensor], np.int32), c(local),
                         c(quat.rotate(quat.normalize(q[sensor]), axis)), c(w[sensor]))


@dataclass(frozen=True)
class Correspondences:
    model_vertices: np.ndarray     # (M,) int32 C_X^M
    cloud_targets: np.ndarray      # (M,) int32 row of the nearest point of M_I to each
    extremum_vertices: np.ndarray  # (N,) int32 nearest searched vertex of M_X to each extremum


@dataclass(frozen=True)
class EnergyValue:
    value: float          # d (Eq. 3), plus the orientation term when one is given
    d_model: float        # d_{M_X -> M_I} (Eq. 4)
    d_image: float        # d_{M_I -> M_X} (Eq. 5)
    gradient: np.ndarray  # (42,) ∂value/∂params with the correspondences held fixed
    correspondences: Correspondences
    d_orient: float = 0.0  # the orientation term (0 without one)


def correspond(model: PoseModel, params, model_vertices, obs: Observation,
               surface=None) -> Correspondences:
    """Nearest neighbours of both terms in pose ``params``.

    ``surface``: the vertices Eq. 5 searches (default all of M_X; the
    visibility model passes the visible ones, see docs/tracker_stages.md §5).
    """
    params = check_params(params)
    verts = check_vertices(model_vertices, model.n_vertices, "model vertices")
    surface = model.all_vertices if surface is None else \
        check_vertices(surface, model.n_vertices, "surface vertices")
    if obs.n and not len(surface):
        raise EnergyError("no surface vertices for the extrema to match")
    targets = np.empty(len(verts), np.int32)
    ext = np.empty(obs.n, np.int32)
    kernel.correspond(model.rig, params, obs.cloud, verts, surface, obs.extrema, model.work,
                      targets, ext)
    return Correspondences(verts, targets, ext)


def energy_fixed(model: PoseModel, params, corr: Correspondences, obs: Observation,
                 orient: kernel.Orient | None = None) -> tuple[float, float, float, np.ndarray]:
    """(d, d_model, d_image, gradient) in pose ``params`` with ``corr`` held fixed.

    With ``orient`` (:func:`orientation_targets`) d and the gradient include
    the orientation term (d - d_model - d_image).
    """
    d_model, d_image, d_orient, grad = _evaluate(model, params, corr, obs, orient)
    return d_model + d_image + d_orient, d_model, d_image, grad


def _evaluate(model, params, corr, obs, orient):
    params = check_params(params)
    orient = check_orient(orient)
    if len(corr.extremum_vertices) != obs.n:
        raise EnergyError(f"correspondences are for {len(corr.extremum_vertices)} extrema, "
                          f"the observation has {obs.n}")
    grad = np.empty(N_PARAMS)
    d_model, d_image, d_orient = kernel.energy_gradient(
        model.rig, params, obs.points, corr.model_vertices, corr.cloud_targets,
        corr.extremum_vertices, obs.extrema, orient, model.work, grad)
    return d_model, d_image, d_orient, grad


def energy(model: PoseModel, params, model_vertices, obs: Observation, surface=None,
           orient: kernel.Orient | None = None) -> EnergyValue:
    """Eq. 3 in pose ``params`` (plus ``orient``'s term): fresh correspondences, value,
    terms and gradient."""
    corr = correspond(model, params, model_vertices, obs, surface)
    d_model, d_image, d_orient, grad = _evaluate(model, params, corr, obs, orient)
    return EnergyValue(d_model + d_image + d_orient, d_model, d_image, grad, corr, d_orient)


def check_orient(orient) -> kernel.Orient:
    """``orient`` as the kernel takes it (None: no orientation term)."""
    if orient is None:
        return NO_ORIENTATION
    if not isinstance(orient, kernel.Orient):
        raise EnergyError(f"orient must come from orientation_targets, got {type(orient).__name__}")
    return orient


def check_params(params) -> np.ndarray:
    p = np.asarray(params, dtype=np.float64)
    if p.shape != (N_PARAMS,) or not np.isfinite(p).all():
        raise EnergyError(f"params must be {N_PARAMS} finite numbers, got shape {p.shape}")
    return np.ascontiguousarray(p)


def check_vertices(indices, n_vertices: int, what: str = "vertices") -> np.ndarray:
    idx = np.asarray(indices)
    if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
        raise EnergyError(f"{what} must be a 1-D integer array, got {idx.dtype} {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= n_vertices):
        raise EnergyError(f"{what} must index 0..{n_vertices - 1}")
    return np.ascontiguousarray(idx, dtype=np.int32)


def _points(a, what: str) -> np.ndarray:
    p = np.asarray(a)
    if p.ndim != 2 or p.shape[1] != 3 or p.dtype.kind != "f":
        raise EnergyError(f"{what} must be float (n, 3), got {p.dtype} {p.shape}")
    if not np.isfinite(p).all():
        raise EnergyError(f"{what} must be finite")
    return np.ascontiguousarray(p, dtype=np.float64)
