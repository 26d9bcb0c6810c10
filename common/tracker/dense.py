"""Tracker stage 6, variant ``dense``: the generative fit against every visible pixel.

The paper's energy (Eq. 3-5) compares a few dozen extrema and their nearest
points; it cannot tell an arm held in front of the torso from the torso.
This stage compares the model with the whole depth image instead, and
re-associates every iteration (docs/tracker_stages.md, "Dense generative
stage"):

- model -> data, projective: each visible vertex (of a spread subset) is
  projected into the depth image and compared with the observed surface at
  its pixel, point-to-plane on the observed normal, gated in depth so an
  occluder does not pull;
- silhouette: a visible vertex that projects off the person is pulled
  towards the ray of the nearest person pixel (a feature transform of the
  mask), which stops a limb from hiding beside the body;
- data -> model: a spread subsample of the person's pixels, each to the
  nearest visible vertex, point-to-plane on the model's normal;
- hidden pull: a sample no visible vertex explains pulls the nearest hidden
  vertex (facing the camera, behind another part of the model) towards it,
  which brings back a limb that went behind the head or torso;
- the IMU orientation term of hdbi, joint limits as a smooth penalty, and a
  temporal term towards the velocity-predicted pose.

All terms are robust (Geman–McClure) means over their rows; every weight and
scale is a field of :class:`DenseWeights`.  The solver is Levenberg–Marquardt
over the active parameters with exact Jacobians (``common.kernels.dense``).
"""
from __future__ import annotations

import copy
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import astuple, dataclass, field

import numpy as np

from common.camera import Intrinsics
from common.kernels import dense as kernel
from common.kernels.depth_image import feature_transform
from common.kernels.energy import Orient
from common.skeleton import LIMITS, N_PARAMS
from common.tracker.energy import (EnergyError, PoseModel, check_orient, check_params,
                                   coarse_vertices)

TERM_NAMES = ("model", "silhouette", "data", "orient", "temporal", "limits", "hidden")
ARM_STARTS = ("off", "screened", "all")


@dataclass(frozen=True)
class DenseWeights:
    """Every weight and scale of the dense energy, in one place.

    A term's energy is weight × the mean over its rows of ρ(r/σ),
    ρ(s) = s²/(1+s²): a row near its optimum costs (r/σ)², a gated or far
    row costs 1 (an outlier's price), so a weight says what a term is worth
    when every row is an outlier.  Scales follow the sensor and the model:
    σ_model = 2 cm is the depth noise at 3-4 m plus the mesh's misfit to a
    body; σ_sil 3 cm is a pixel at 4 m plus the silhouette's noise; the gates
    are the largest misfit a right association shows (10 cm in depth, 15 cm
    in space); σ_orient = 0.1 is the chord of ~6°, an IMU's orientation error
    after its mounting; the temporal scales are what a body part moves
    beyond its predicted path in one frame at 30 Hz.  The hidden pull's scale
    is a forearm's length (30 cm: how far a limb gone behind another part
    lies from the pixels it should explain) and its gate an arm's reach
    (80 cm); its weight is per row 1/22 of a seen vertex's data row
    (λ/σ² = 111 against 2,500), a gentle pull on parts no other data term
    holds (docs/benchmark.md, "The hidden pull", for the weights tried).
    """
    model: float = 1.0            # model -> data, point-to-plane
    sigma_model: float = 0.02     # m
    gate_model: float = 0.10      # m, |z_model - z_observed| beyond which a row is an outlier
    silhouette: float = 1.0       # visible model points off the person
    sigma_sil: float = 0.03       # m, at the vertex's depth
    data: float = 1.0             # data -> model, point-to-plane
    sigma_data: float = 0.02      # m
    gate_data: float = 0.15       # m, to the nearest visible vertex
    hidden: float = 10.0          # samples no seen vertex explains pull hidden model parts
    sigma_hidden: float = 0.3     # m
    gate_hidden: float = 0.8      # m, to the nearest hidden vertex
    orient: float = 0.5           # the IMUs' bone axes (hdbi's sensors)
    sigma_orient: float = 0.1     # chord of a unit axis (~6°)
    temporal: float = 0.02        # towards the velocity-predicted pose
    sigma_rot: float = 0.1        # rad per frame
    sigma_trans: float = 0.03     # m per frame
    limits: float = 1.0           # inside limit_margin of a joint limit
    limit_margin: float = math.radians(5.0)
    visible_tol: float = 0.03     # m behind the z-buffer a vertex still counts as seen


@dataclass(frozen=True)
class DenseParams:
    n_iter: int = 3               # LM iterations, each re-associating
    damping: float = 0.01         # first LM damping (relative to the diagonal)
    tol: float = 1e-3             # a kept step gaining less than this share of E ends the solve
    n_samples: int = 1000         # data -> model samples (about; a regular pixel grid)
    subset_cell: float = 0.03     # m: one model -> data vertex per cube of this edge (rest mesh)
    zbuf_scale: int = 2           # the visibility z-buffer at 1/this of the image
    data_reach: float = 0.04      # m beside a sample searched for its vertex: about the
                                  #   subset's spacing, so a sample meets its own surface patch,
                                  #   not a part beside it (docs/benchmark.md)
    normal_step: int = 2          # px between the neighbours a normal is taken from
    normal_jump: float = 0.05     # m: a larger depth step is an edge, not the surface
    silhouette_margin: int = 40   # px around the person where nearest person pixels are
                                  #   known; farther model points use the box's border
    velocity_decay: float = 0.5   # the predicted pose: last + this × (last - the one before)
    arm_starts: str = "screened"  # after t0, also X^last with either arm of X^DB
                                  #   (fusion.arm_starts): "all" solves every one (a fifth
                                  #   more frame time), "screened" goes on only with those
                                  #   below X^last after screen_iter iterations, "off"
                                  #   makes none (docs/benchmark.md, "Arm starts")
    arm_search: bool = True       # with the arm starts, also X^last with an arm at the
                                  #   point of its forearm IMU's cone the depth data
                                  #   support best (arm_search.propose), screened alike
    screen_iter: int = 1          # LM iterations an arm start gets before it must be
                                  #   below X^last (0: compared as they start)
    arm_gate: float = 0.15        # m: an arm start moving elbow and hand
                                  #   less than this from X^last's is left out (the data
                                  #   term's gate: it meets X^last's associations)
    weights: DenseWeights = field(default_factory=DenseWeights)


@dataclass(frozen=True)
class DenseResult:
    params: np.ndarray     # (42,) optimised pose
    energy: float          # dense energy at params (fresh associations)
    start_energy: float    # ... at the (limited) start pose
    terms: dict            # term -> energy at params
    history: np.ndarray    # (n_iter + 1,) kept energy per iteration
    ms: float              # wall time of the solve


def rest_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a mesh (outward for counter-clockwise faces)."""
    v = np.asarray(verts, dtype=np.float64)
    t = np.asarray(tris, dtype=np.int64)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, t[:, k], face)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.ascontiguousarray(out / np.where(norm > 0, norm, 1.0))


def surface_of(model: PoseModel, subset_cell: float) -> kernel.Surface:
    """The constant per-vertex and per-joint data of the dense rows for ``model``."""
    rig, mesh = model.rig, model.fitted.model
    parents = rig.parents
    depth = np.zeros(len(parents), np.int64)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    top = np.empty(len(rig.verts), np.int32)
    rigid = np.empty(len(rig.verts), np.bool_)
    for i, (idx, w) in enumerate(zip(rig.w_idx, rig.w_val)):
        joints = set(idx[w > 0].tolist())
        t = joints.pop()
        for j in joints:
            t = _common_ancestor(parents, depth, t, j)
        top[i] = t
        rigid[i] = bool(np.all(idx[w > 0] == t))
    per_joint = [list(rig.trans) if j == 0 else [] for j in range(len(parents))]
    for j in range(len(parents)):
        per_joint[j] += rig.cols[rig.col_start[j]:rig.col_start[j + 1]].tolist()
    dof_start = np.concatenate([[0], np.cumsum([len(d) for d in per_joint])]).astype(np.int32)
    is_trans = np.zeros(N_PARAMS, np.bool_)
    is_trans[rig.trans] = True
    return kernel.Surface(rest_normals(mesh.verts, mesh.tris),
                          coarse_vertices(mesh.verts, subset_cell),
                          top, rigid, dof_start, np.concatenate(per_joint).astype(np.int32),
                          is_trans)


def _common_ancestor(parents, depth, a: int, b: int) -> int:
    while depth[a] > depth[b]:
        a = parents[a]
    while depth[b] > depth[a]:
        b = parents[b]
    while a != b:
        a, b = parents[a], parents[b]
    return int(a)


def new_work(model: PoseModel, surface: kernel.Surface, intr: Intrinsics,
             params: DenseParams) -> kernel.Work:
    rig = model.rig
    nj, nv, p = len(rig.parents), len(rig.verts), N_PARAMS
    zh, zw = -(-intr.height // params.zbuf_scale), -(-intr.width // params.zbuf_scale)
    n_log = 3 * len(surface.subset)
    return kernel.Work(
        pos=np.empty((nj, 3)), rot=np.empty((nj, 4)), axes=np.empty((p, 3)),
        mats=np.empty((nj, 3, 4)), verts=np.empty((nv, 3)), normals=np.empty((nv, 3)),
        facing=np.empty(nv, np.bool_), visible=np.empty(nv, np.bool_),
        zbuf=np.empty((zh, zw)), zid=np.empty((zh, zw), np.int32),
        acc_w=np.zeros(nv), acc_r=np.zeros(nv), merged=np.empty(nv, np.int32),
        jac=np.empty(p), touched=np.empty(p, np.int32), stamp=np.zeros(1, np.int64),
        twist=np.empty((p, 6)), omega_row=np.empty(6), omega=np.empty((nj, 6)),
        joint_mark=np.zeros(nj, np.int64), joint_list=np.empty(nj, np.int32),
        blocks=np.empty((nj, 6, 6)), block_b=np.empty((nj, 6)), cross=np.empty((p, nj, 6)),
        row_vertex=np.empty(n_log, np.int32), row_g=np.empty((n_log, 3)),
        row_rw=np.empty((n_log, 2)), n_rows=np.zeros(1, np.int64),
        h=np.empty((p, p)), b=np.empty(p), h_try=np.empty((p, p)), b_try=np.empty(p),
        terms=np.empty(kernel.N_TERMS), terms_try=np.empty(kernel.N_TERMS),
        hidden_list=np.empty(len(surface.subset), np.int32),
        hidden_height=np.empty(len(surface.subset)), hid_w=np.zeros(nv),
        hid_r=np.zeros((nv, 3)))


class DenseImage:
    """What one depth frame offers the dense terms (built once per frame; valid until
    the next).  Normals are computed only at the pixels the model reads, so
    their cost does not grow with the person's size in the image."""

    def __init__(self, intr: Intrinsics, params: DenseParams = DenseParams()):
        h, w = intr.height, intr.width
        self.intr = intr
        self.params = params
        self._z = np.zeros((h, w))
        self._normals = np.zeros((h, w, 3))
        self._seen = np.zeros((h, w), np.int64)
        self._frame = 0
        self._near_v = np.empty((h, w), np.int32)
        self._near_u = np.empty((h, w), np.int32)
        n = max(h, w)
        self._scratch = (np.empty((h, w), np.int32), np.empty(n, np.int32), np.empty(n + 1),
                         np.empty(n))

    def observe(self, mask: np.ndarray, points: np.ndarray, pixels: np.ndarray,
                depth: np.ndarray, scale: float) -> kernel.Image:
        """The person's mask (H, W) bool, points (N, 3) and flat pixel indices (N,)
        (``Segmentation``), with the frame (uint16, ``scale`` m per unit), as the
        kernel reads them."""
        intr, p = self.intr, self.params
        if mask.shape != (intr.height, intr.width) or mask.dtype != np.bool_:
            raise EnergyError(f"mask must be bool {(intr.height, intr.width)}, "
                              f"got {mask.dtype} {mask.shape}")
        np.multiply(depth, float(scale), out=self._z)
        self._frame += 1
        box = self._box(pixels)
        feature_transform(mask, box, self._near_v, self._near_u, *self._scratch)
        return kernel.Image(mask, self._z, self._normals, self._seen, self._frame, self._near_v,
                            self._near_u, box, _samples(points, pixels, intr.width, p.n_samples),
                            float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy),
                            int(p.normal_step), float(p.normal_jump))

    def _box(self, pixels: np.ndarray) -> np.ndarray:
        """The person's bounding box widened by ``silhouette_margin`` px, in the image:
        (v0, v1, u0, u1).  The silhouette term looks up nearest person pixels there."""
        intr, m = self.intr, self.params.silhouette_margin
        if not len(pixels):
            return np.array([0, 0, 0, 0], np.int64)
        v, u = pixels // intr.width, pixels % intr.width
        return np.array([max(v.min() - m, 0), min(v.max() + 1 + m, intr.height),
                         max(u.min() - m, 0), min(u.max() + 1 + m, intr.width)], np.int64)


def _samples(points: np.ndarray, pixels: np.ndarray, width: int, target: int) -> np.ndarray:
    """The person's points on a regular pixel grid of about ``target`` points."""
    stride = max(1, int(round(math.sqrt(len(points) / max(target, 1)))))
    if stride == 1:
        return np.ascontiguousarray(points)
    u, v = pixels % width, pixels // width
    keep = (u % stride == 0) & (v % stride == 0)
    return np.ascontiguousarray(points[keep])


def add_arm_starts_argument(parser) -> None:
    """``--arm-starts [MODE]`` of ``fusepose eval`` and ``fusepose tracker``."""
    parser.add_argument("--arm-starts", nargs="?", const="all", choices=ARM_STARTS,
                        default=DenseParams.arm_starts, metavar="MODE",
                        help="dense: also start each frame's fit from the last pose with "
                             "either arm of the database pose, and with an arm where its "
                             "forearm IMU's cone meets the depth data: screened (the default: "
                             "only those below the last pose after one iteration go on), "
                             "all (every one; MODE left out), off (docs/benchmark.md)")


class DenseSolver:
    """Minimises the dense energy from a start pose over a set of active parameters."""

    def __init__(self, model: PoseModel, intr: Intrinsics, params: DenseParams = DenseParams()):
        if not isinstance(model, PoseModel):
            raise EnergyError(f"need a PoseModel, got {type(model).__name__}")
        _check(params)
        self.model = model
        self.intr = intr
        self.params = params
        self.surface = surface_of(model, params.subset_cell)
        self.terms = kernel.Terms(*(float(v) for v in astuple(params.weights)),
                                  float(params.data_reach))
        self.work = new_work(model, self.surface, intr, params)
        self._lo = np.ascontiguousarray(LIMITS[:, 0])
        self._hi = np.ascontiguousarray(LIMITS[:, 1])
        self._wrap = np.isfinite(self._lo) & (self._hi - self._lo >= 2 * np.pi - 1e-9)
        self._history = np.empty(params.n_iter + 1)
        self._no_prior = np.zeros(N_PARAMS)

    def limit(self, params) -> np.ndarray:
        p = check_params(params).copy()
        w = self._wrap
        p[w] = self._lo[w] + np.mod(p[w] - self._lo[w], self._hi[w] - self._lo[w])
        return np.clip(p, self._lo, self._hi)

    def predict(self, last: np.ndarray | None, before: np.ndarray | None) -> np.ndarray | None:
        """The temporal term's target: the last pose moved on by its damped velocity."""
        if last is None:
            return None
        if before is None:
            return last.copy()
        step = last - before
        rot = np.isfinite(self._lo)
        step[rot] = np.mod(step[rot] + np.pi, 2 * np.pi) - np.pi
        return self.limit(last + self.params.velocity_decay * step)

    def solve(self, x0, image: kernel.Image, active, orient: Orient | None = None,
              prior: np.ndarray | None = None, n_iter: int | None = None) -> DenseResult:
        """Optimise from ``x0`` over the parameter indices ``active`` (``n_iter``
        iterations, default the settings'; 0 only scores ``x0``)."""
        t0 = time.perf_counter()
        n_iter = self.params.n_iter if n_iter is None else n_iter
        x = self.limit(x0)
        active = np.ascontiguousarray(active, dtype=np.int32)
        orient = check_orient(orient)
        has_prior = prior is not None
        prior = self._no_prior if prior is None else check_params(prior)
        if n_iter + 1 > len(self._history):   # the kernel writes one entry per iteration
            self._history = np.empty(n_iter + 1)
        energy = kernel.solve(self.model.rig, self.surface, image, orient, prior, has_prior,
                              self._lo, self._hi, self._wrap, self.terms, x, active,
                              int(n_iter), float(self.params.damping), float(self.params.tol),
                              self.work, self._history)
        return DenseResult(x, float(energy), float(self._history[0]),
                           dict(zip(TERM_NAMES, self.work.terms.tolist())),
                           self._history[:n_iter + 1].copy(), (time.perf_counter() - t0) * 1e3)

    def choice_energy(self, result: DenseResult, prior: np.ndarray | None) -> float:
        """What late fusion compares: ``result``'s energy with its temporal term robust,
        λ_t/P Σ ρ((X_k − X̂_k)/σ_k) with ρ(s) = s²/(1+s²), in place of the quadratic
        the solve minimised.  The quadratic holds a solve near the prediction; between
        starts it presumes the prediction right, and charges a start that leaves it
        (an arm the last pose carried wrongly, put back) without bound; robust, a
        parameter far off costs at most λ_t/P."""
        if prior is None:
            return result.energy
        w = self.params.weights
        d = result.params - check_params(prior)
        rot = np.isfinite(self._lo)
        d[rot] = np.mod(d[rot] + np.pi, 2 * np.pi) - np.pi
        s2 = (d / np.where(rot, w.sigma_rot, w.sigma_trans)) ** 2
        robust = w.temporal / len(d) * float(np.sum(s2 / (1.0 + s2)))
        return result.energy - result.terms["temporal"] + robust

    def solve_each(self, starts, image: kernel.Image, active, orient: Orient | None = None,
                   prior: np.ndarray | None = None,
                   n_iter: int | None = None) -> list[DenseResult]:
        """:meth:`solve` from each of ``starts``, one after another."""
        return [self.solve(x0, image, active, orient, prior, n_iter) for x0 in starts]

    def twin(self) -> "DenseSolver":
        """A solver of the same model and settings with buffers of its own, so another
        start can be solved at the same time."""
        other = copy.copy(self)
        other.work = new_work(self.model, self.surface, self.intr, self.params)
        other._history = np.empty(self.params.n_iter + 1)
        return other


class ThreadedSolver:
    """A frame's starts solved at once, up to ``threads`` at a time: the kernel runs
    without the GIL, each thread with a twin of ``solver`` (buffers of its own) and
    a view of the image with its own cache of the normals the solve reads (the one
    shared array the kernel writes).  The results equal :meth:`DenseSolver.solve_each`'s
    bit for bit: every solve reads the same inputs, whatever thread runs it."""

    def __init__(self, solver: DenseSolver, threads: int):
        if not (isinstance(threads, int) and threads >= 2):
            raise EnergyError(f"a threaded solver needs 2 threads or more, got {threads!r}")
        self.solver = solver
        self.choice_energy = solver.choice_energy
        self._twins = [solver] + [solver.twin() for _ in range(threads - 1)]
        h, w = solver.intr.height, solver.intr.width
        self._caches = [(np.zeros((h, w, 3)), np.zeros((h, w), np.int64))
                        for _ in range(threads - 1)]
        self._pool = ThreadPoolExecutor(threads - 1, thread_name_prefix="dense-solve")

    def solve_each(self, starts, image: kernel.Image, active, orient: Orient | None = None,
                   prior: np.ndarray | None = None,
                   n_iter: int | None = None) -> list[DenseResult]:
        starts = list(starts)
        if len(starts) < 2:
            return self.solver.solve_each(starts, image, active, orient, prior, n_iter)
        views = [image] + [image._replace(normals=n, normal_seen=seen)
                           for n, seen in self._caches]
        n = min(len(self._twins), len(starts))

        def share(k: int) -> list[tuple[int, DenseResult]]:
            return [(i, self._twins[k].solve(starts[i], views[k], active, orient, prior,
                                             n_iter))
                    for i in range(k, len(starts), n)]

        others = [self._pool.submit(share, k) for k in range(1, n)]
        done = share(0)
        for job in others:
            done += job.result()
        return [result for _, result in sorted(done, key=lambda pair: pair[0])]


def _check(p: DenseParams) -> None:
    if not isinstance(p, DenseParams):
        raise EnergyError(f"dense settings must be a DenseParams, got {type(p).__name__}")
    bad = [n for n in ("n_iter", "n_samples", "zbuf_scale", "normal_step",
                       "silhouette_margin")
           if not (isinstance(getattr(p, n), int) and getattr(p, n) >= (0 if n == "n_iter" else 1))]
    bad += [n for n in ("damping", "tol", "subset_cell", "normal_jump", "data_reach")
            if not (math.isfinite(getattr(p, n)) and getattr(p, n) > 0)]
    if not 0.0 <= p.velocity_decay <= 1.0:
        bad.append("velocity_decay in [0, 1]")
    if not (math.isfinite(p.arm_gate) and p.arm_gate >= 0):
        bad.append("arm_gate")
    if p.arm_starts not in ARM_STARTS:
        bad.append(f"arm_starts in {ARM_STARTS}")
    if not isinstance(p.arm_search, bool):
        bad.append("arm_search a bool")
    if not (isinstance(p.screen_iter, int) and 0 <= p.screen_iter <= p.n_iter):
        bad.append("screen_iter in [0, n_iter]")
    w = p.weights
    sigmas = ("sigma_model", "gate_model", "sigma_sil", "sigma_data", "gate_data",
              "sigma_hidden", "gate_hidden",
              "sigma_orient", "sigma_rot", "sigma_trans", "limit_margin", "visible_tol")
    bad += [n for n in sigmas if not (math.isfinite(getattr(w, n)) and getattr(w, n) > 0)]
    bad += [n for n in TERM_NAMES if not (math.isfinite(getattr(w, n)) and getattr(w, n) >= 0)]
    if bad:
        raise EnergyError(f"bad dense settings: {', '.join(bad)}")
