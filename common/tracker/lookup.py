"""Tracker stage 4: optical and inertial database lookup, reliability and selection
(paper Sect. 6, Eq. 6-8).  See docs/database.md.

- Optical: the first five geodesic extrema, relative to the point-cloud
  centroid and turned by -ψ (the heading from f(t)) into the normalised
  frame, are labelled by :func:`label_extrema`; the query is tried with both
  hands and both feet swapped too, and with the other two of the three
  highest extrema as the head (:func:`labellings`); the nearest hit wins.
- Inertial: the bone directions d̂_b of the measured IMU orientations.
- Selection: the optical hit when ε(t) < τ1 and Δ(t) < τ2, else the inertial one.

:class:`LookupStage` is the stage of one tracker: which lookups run (the
variant's record), the actor's ε̄, and the frame's decision with its ε(t)
and Δ(t) (:class:`LookupResult`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common import quat
from common.tracker.database import ActorDatabase
from common.tracker.features import (END_EFFECTORS, FEATURE_DIM, SENSOR_ROWS, FeatureError,
                                     bone_directions, heading_quat, normalised_sensors,
                                     to_normalised)
from common.tracker.variants import Variant

TAU1 = 1.15  # m, Eq. 8
TAU2 = 4.0   # rad, Eq. 8
# A head candidate lies within this horizontal distance of the centroid.
HEAD_RADIUS_M = 0.30
# How many of the highest extrema are tried as the head.
HEAD_CHOICES = 3
# Calibration frames for ε̄: the optical and inertial hits agree within this mean joint distance.
AGREE_M = 0.10
EPS_BAR_FRAMES = 30
# kd-tree search is approximate: a hit is at most (1 + KD_EPS) times farther than the
# nearest pose.  In 15-D the exact search visits most leaves; this is ~4x faster and
# costs < 1 mm of lookup error (docs/database.md).
KD_EPS = 1.0

_N = len(END_EFFECTORS)
# Labellings tried: as labelled, hands swapped, feet swapped, both (rows of END_EFFECTORS order).
_SWAPS = np.array([[0, 1, 2, 3, 4], [0, 2, 1, 3, 4], [0, 1, 2, 4, 3], [0, 2, 1, 4, 3]])


class QueryError(ValueError):
    """A lookup query that cannot be answered (too few extrema, bad numbers)."""


@dataclass(frozen=True)
class Hit:
    index: int                              # database pose
    distance: float                         # feature distance to the query
    labelling: tuple[int, ...] | None = None  # optical: extremum row per END_EFFECTORS entry


# ------------------------------------------------------------------ optical

def label_extrema(points: np.ndarray, head: int | None = None) -> np.ndarray:
    """Rows (5,) of five normalised extrema (5, 3) for Head, LeftHand, RightHand, LeftFoot, RightFoot.

    Head: the highest of the extrema within HEAD_RADIUS_M of the vertical axis
    (the highest of all when none is), unless ``head`` names it; feet: the two
    lowest of the rest; hands: the remaining two; left = larger x (the body's
    left in the normalised frame).
    """
    if head is None:
        horizontal = np.hypot(points[:, 0], points[:, 2])
        near = np.flatnonzero(horizontal < HEAD_RADIUS_M)
        pool = near if near.size else np.arange(_N)
        head = int(pool[np.argmax(points[pool, 1])])
    rest = np.array([i for i in range(_N) if i != head])
    by_height = rest[np.argsort(points[rest, 1], kind="stable")]
    feet, hands = by_height[:2], by_height[2:]
    feet = feet[np.argsort(-points[feet, 0], kind="stable")]
    hands = hands[np.argsort(-points[hands, 0], kind="stable")]
    return np.array([head, hands[0], hands[1], feet[0], feet[1]])


def labellings(points: np.ndarray) -> np.ndarray:
    """Labellings to try (L, 5), most plausible first: :func:`label_extrema`, then the
    other two of the three highest extrema as the head; each with hands and/or feet
    swapped left/right."""
    first = label_extrema(points)
    heads = [first[0]] + [int(i) for i in np.argsort(-points[:, 1])[:HEAD_CHOICES]
                          if i != first[0]][:HEAD_CHOICES - 1]
    base = [first] + [label_extrema(points, h) for h in heads[1:]]
    return np.concatenate([b[_SWAPS] for b in base])


def optical_queries(extrema_points, centroid, heading) -> tuple[np.ndarray, np.ndarray]:
    """Query features (L, 15) of the first five extrema and their labellings (L, 5)."""
    pts = _check_points(extrema_points)
    centre = _check_vector(centroid, "centroid")
    rel = to_normalised(pts[:_N], centre, _check_heading(heading))
    labels = labellings(rel)
    return rel[labels].reshape(len(labels), FEATURE_DIM), labels


def optical_lookup(adb: ActorDatabase, extrema_points, centroid, heading, tree=None) -> Hit:
    """Nearest database pose to the first five extrema over all :func:`labellings`.

    ``tree``: the optical index to search (default the tips', ``adb.optical_tree``;
    the ``hdbr`` variant passes one of ``rendered_index.RenderedIndex.trees``).  Later
    labellings are searched only within the best distance so far, which prunes
    most of their kd-tree search.
    """
    queries, labels = optical_queries(extrema_points, centroid, heading)
    tree = adb.optical_tree if tree is None else tree
    best, index, row = np.inf, -1, 0
    for k, q in enumerate(queries):
        d, i = tree.query(q, eps=KD_EPS, distance_upper_bound=best)
        if d < best:
            best, index, row = float(d), int(i), k
    return Hit(index, best, tuple(int(i) for i in labels[row]))


# ------------------------------------------------------------------ inertial

def inertial_lookup(adb: ActorDatabase, imu_quats, ok=None) -> Hit:
    """Nearest database pose to the bone directions of six IMU readings (6, 4), IMU_NAMES
    order; with ``ok`` (6,) False for a missing sensor, on the others' directions only
    (the root reading, which every direction is relative to, must be there)."""
    feature = bone_directions(_measured(imu_quats))
    columns = _present_columns(ok)
    if columns is None:
        dist, idx = adb.inertial_tree.query(feature, eps=KD_EPS)
    else:
        dist, idx = adb.inertial_tree_of(columns).query(feature[list(columns)], eps=KD_EPS)
    return Hit(int(idx), float(dist))


def _present_columns(ok) -> tuple[int, ...] | None:
    """The inertial feature's columns of the sensors that are ok; None when all are."""
    if ok is None:
        return None
    present = np.asarray(ok, dtype=bool)[SENSOR_ROWS]
    if present.all():
        return None
    if not present.any():
        raise QueryError("no IMU reading besides the root's: nothing to look up")
    return tuple(3 * i + k for i in np.flatnonzero(present) for k in range(3))


# ------------------------------------------------------------------ selection

def epsilon(eps, eps_bar) -> float:
    """ε(t) = Σ_i |ε_i(t) - ε̄_i| (Eq. 6); inf when an extremum is missing (NaN).

    Both are sorted, largest first, before they are compared: the paper's
    index i is the order the extrema were found in, and two extrema found in
    swapped order are no sign of a bad one.
    """
    e = np.asarray(eps, dtype=np.float64).reshape(-1)
    b = np.asarray(eps_bar, dtype=np.float64).reshape(-1)
    if e.shape != (_N,) or b.shape != (_N,):
        raise QueryError(f"eps and eps_bar must have {_N} values, got {e.shape} and {b.shape}")
    if not np.isfinite(e).all():
        return math.inf
    return float(np.abs(np.sort(e)[::-1] - np.sort(b)[::-1]).sum())


def delta(adb: ActorDatabase, index: int, imu_quats, ok=None) -> float:
    """Δ(t) = Σ_b δ(q̂_X,b, q̂_S,b) (Eq. 7) between database pose ``index`` and the readings,
    over the sensors that are ok (all without ``ok``)."""
    angles = quat.angle_between(adb.sensors[index], _measured(imu_quats))
    return float(angles.sum() if ok is None else angles[np.asarray(ok, bool)[SENSOR_ROWS]].sum())


def select(eps: float, delta: float, tau1: float = TAU1, tau2: float = TAU2) -> str:
    """Eq. 8: "optical" when ε < τ1 and Δ < τ2, otherwise "inertial"."""
    return "optical" if eps < tau1 and delta < tau2 else "inertial"


def hits_agree(adb: ActorDatabase, a: Hit, b: Hit, tol: float = AGREE_M) -> bool:
    """Whether two hits are the same pose up to ``tol`` mean joint distance (normalised frame)."""
    pa, pb = adb.positions[a.index], adb.positions[b.index]
    return bool(np.linalg.norm((pa - pa[0]) - (pb - pb[0]), axis=1).mean() < tol)


class EpsBar:
    """ε̄_i of one actor: the mean sorted first-pass distances over the first
    ``frames`` reliable frames (five extrema found, optical and inertial hits agree)."""

    def __init__(self, frames: int = EPS_BAR_FRAMES):
        if not (isinstance(frames, int) and frames >= 1):
            raise QueryError(f"frames must be a positive integer, got {frames!r}")
        self.frames = frames
        self._sum = np.zeros(_N)
        self._count = 0

    def offer(self, eps, agree: bool) -> bool:
        """Use this frame's ε_i if the frame is reliable and ε̄ still learning; True if used."""
        e = np.asarray(eps, dtype=np.float64).reshape(-1)
        if self.ready or not agree or e.shape != (_N,) or not np.isfinite(e).all():
            return False
        self._sum += np.sort(e)[::-1]
        self._count += 1
        return True

    @property
    def ready(self) -> bool:
        return self._count >= self.frames

    @property
    def count(self) -> int:
        return self._count

    @property
    def value(self) -> np.ndarray | None:
        """ε̄ (5,), largest first, once ready; None before."""
        return self._sum / self._count if self.ready else None


# ------------------------------------------------------------------ the stage

@dataclass(frozen=True)
class LookupResult:
    """One frame's stage 4: both hits (None where that lookup did not run) and which
    one X^DB takes; ``eps``/``delta`` are ε(t), Δ(t) where Eq. 8 chose."""
    optical: Hit | None
    inertial: Hit | None
    kind: str                   # "optical" | "inertial" | "none" (nothing to look up)
    eps: float | None = None
    delta: float | None = None

    @property
    def chosen(self) -> Hit | None:
        return self.optical if self.kind == "optical" else self.inertial


class LookupStage:
    """Stage 4 of one tracker: the variant's lookups and, when both hits exist, Eq. 8.

    ``trees``: the optical index by heading (``RenderedIndex.tree``) when the
    variant searches rendered extrema; else the database's tips are searched.
    """

    def __init__(self, adb: ActorDatabase, variant: Variant, tau1: float = TAU1,
                 tau2: float = TAU2, trees=None):
        if variant.optical_index == "rendered" and trees is None:
            raise QueryError(f"variant {variant.name} needs a rendered optical index")
        self.adb = adb
        self.variant = variant
        self.tau1, self.tau2 = float(tau1), float(tau2)
        self._trees = trees
        self.eps_bar = EpsBar()

    def reads_extrema(self, aligned: bool) -> bool:
        """Whether a frame's lookup searches the optical index (so needs stage 2's
        extrema): always before t0 or without an inertial hit, every frame only if the
        variant asks."""
        v = self.variant
        return not (aligned and v.inertial_lookup) or v.optical_lookup

    def __call__(self, ext, centroid, heading: float, imu_quats=None, ok=None,
                 aligned: bool = True) -> LookupResult:
        """``ext``: the frame's geodesic extrema (None where :meth:`reads_extrema` said
        they are not needed); ``imu_quats``: the IMU readings to look up (None without
        IMUs, and before t0 unless the variant looks up before it); ``ok``: which of
        them are there (None: all; a missing one is left out of both lookups and Eq. 7);
        ``aligned``: whether t0 has aligned the IMUs.  Before t0 X^DB is the optical hit
        whenever there is one, the inertial hit only reported beside it."""
        v = self.variant
        hit_i = inertial_lookup(self.adb, imu_quats, ok) \
            if imu_quats is not None and v.inertial_lookup else None
        hit_o = None
        if ext is not None and len(ext.points) >= _N and \
                (hit_i is None or v.optical_lookup or not aligned):
            tree = self._trees(heading) if self._trees is not None else self.adb.optical_tree
            hit_o = optical_lookup(self.adb, ext.points, centroid, heading, tree)
        if hit_i is None:
            return LookupResult(hit_o, None, "optical" if hit_o is not None else "none")
        if hit_o is None:
            return LookupResult(None, hit_i, "inertial")
        if not aligned:
            return LookupResult(hit_o, hit_i, "optical")
        # ε̄ learns only from frames on the full-resolution graph: a coarser grid's
        # geodesic distances are a few per cent shorter (it skips the noise's zig-zag),
        # and ε(t) compares every later frame with ε̄.
        self.eps_bar.offer(ext.eps, ext.step == 1 and hits_agree(self.adb, hit_o, hit_i))
        if not self.eps_bar.ready:
            return LookupResult(hit_o, hit_i, "inertial")
        eps = epsilon(ext.eps, self.eps_bar.value)
        dlt = delta(self.adb, hit_o.index, imu_quats, ok)
        return LookupResult(hit_o, hit_i, select(eps, dlt, self.tau1, self.tau2), eps, dlt)


# ------------------------------------------------------------------ back to the camera

def pose_in_camera(adb: ActorDatabase, index: int, heading, centroid) -> np.ndarray:
    """Parameters (42,) of database pose ``index`` in camera space: heading ψ, and the
    root placed so that the pose's visible centroid lands on ``centroid``."""
    psi = _check_heading(heading)
    centre = _check_vector(centroid, "centroid")
    params = adb.params[index].copy()
    params[3] = math.remainder(psi, 2.0 * math.pi)
    hips = centre - quat.rotate(heading_quat(psi), adb.centre_offset[index])
    params[0:3] = hips - adb.skeleton.offsets[0]
    return params


# ------------------------------------------------------------------ input checks

def _check_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < _N:
        raise QueryError(f"need at least {_N} extrema as an (M, 3) array, got shape {p.shape}")
    if not np.isfinite(p[:_N]).all():
        raise QueryError("extrema points must be finite")
    return p


def _check_vector(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise QueryError(f"{name} must be 3 finite numbers, got {v!r}")
    return a


def _check_heading(heading) -> float:
    try:
        psi = float(heading)
    except (TypeError, ValueError):
        raise QueryError(f"heading must be a number (rad), got {heading!r}") from None
    if not math.isfinite(psi):
        raise QueryError(f"heading must be finite, got {heading!r}")
    return psi


def _measured(imu_quats) -> np.ndarray:
    """Normalised orientations q̂_S,b (5, 4) of one bundle of six readings (6, 4)."""
    if np.shape(imu_quats) != (6, 4):
        raise QueryError(f"imu_quats must be (6, 4), got shape {np.shape(imu_quats)}")
    try:
        return normalised_sensors(imu_quats)
    except FeatureError as exc:
        raise QueryError(str(exc)) from None
