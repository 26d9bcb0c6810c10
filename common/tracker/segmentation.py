"""Tracker stage 1: the person's pixels and camera-space points in a depth frame.

Method (docs/tracker_stages.md, "Segmentation"):
1. Background = the large planes of the room (floor, back wall, maybe a side
   wall), found by RANSAC on the first frame and refined by least squares.
   Since the camera does not move, they become one per-pixel background depth
   map, so a frame costs one comparison per pixel: a pixel is foreground when
   it lies clearly (more than tol(z)) in front of the background.
2. Every frame the same pass counts pixels on and behind the background; when
   the room no longer matches (too few on it, too many behind it) the planes
   are fitted again.
3. The person = the largest 8-connected component of foreground pixels whose
   neighbours differ by less than ``max_jump`` in depth.  Flying pixels between
   the person and the wall sit at in-between depths, so they neither belong to
   the (removed) wall nor bridge the jump to it.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from common.camera import Intrinsics
from common.kernels.segment import (attached_component, foreground, gather_component,
                                   largest_component, plane_hypotheses)


FLOOR_MIN_UP = 0.8  # |n_y| of a plane that can be the floor (camera tilted < ~35°)


class SegmentationError(ValueError):
    """A depth frame or parameter the segmentation cannot use."""


@dataclass(frozen=True)
class SegmentParams:
    z_min: float = 0.5            # m, sensor range; nearer/farther = no measurement
    z_max: float = 4.5
    tol_a: float = 0.02           # m; tol(z) = tol_a + tol_b·z²: the depth residual that
    tol_b: float = 0.005          # 1/m  still counts as "on a plane" (~3σ Kinect v1 noise + ½ step)
    max_jump: float = 0.10        # m, largest depth step between neighbours of one component
    min_person_px: int = 300      # smaller largest component = nobody there
    min_plane_frac: float = 0.10  # of the image: smaller planes are not room surfaces
    max_behind_frac: float = 0.05  # of a plane's inliers may lie behind it: noise, and the room
                                   #   seen past a wall's edge (a doorway; a wide lens)
    max_planes: int = 3           # 0 = no room model (only the component test)
    ransac_iters: int = 200
    ransac_points: int = 4000     # random subset that scores the hypotheses
    verify_min_on: float = 0.5    # refit when fewer pixels than this share of the fit's lie on the planes
    retry_frames: int = 30        # with no plane found, try again after this many frames
    seed: int = 0


@dataclass(frozen=True)
class Segmentation:
    mask: np.ndarray      # (H, W) bool, the person's pixels
    points: np.ndarray    # (N, 3) float64 camera space, row-major pixel order
    pixels: np.ndarray    # (N,) int32 flat pixel index v·W + u
    centroid: np.ndarray  # (3,) float64 mean of points; NaN when N = 0

    @property
    def n(self) -> int:
        return len(self.points)


def rays(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Per column rx and per row ry so that pixel (v, u) at depth z is z·(rx[u], ry[v], 1)."""
    rx = -(np.arange(intr.width, dtype=np.float64) - intr.cx) / intr.fx
    ry = -(np.arange(intr.height, dtype=np.float64) - intr.cy) / intr.fy
    return rx, ry


def background_depth(planes: np.ndarray, rx: np.ndarray, ry: np.ndarray) -> np.ndarray:
    """(H, W) depth of the nearest plane along each pixel's ray; inf where none is hit."""
    bg = np.full((len(ry), len(rx)), np.inf)
    for nx, ny, nz, d in planes:
        s = nx * rx[None, :] + ny * ry[:, None] + nz
        with np.errstate(divide="ignore"):
            hit = np.where(s < 0.0, -d / s, np.inf)
        np.minimum(bg, hit, out=bg)
    return bg


class Segmenter:
    """Stateful stage 1 for one fixed camera: call :meth:`segment` once per frame."""

    def __init__(self, intr: Intrinsics, params: SegmentParams = SegmentParams()):
        if not isinstance(intr, Intrinsics):
            raise SegmentationError(f"intr must be an Intrinsics, got {type(intr).__name__}")
        _check_params(params)
        self.intr = intr
        self.params = params
        self._rx, self._ry = rays(intr)
        shape = (intr.height, intr.width)
        self._z = np.zeros(shape)
        self._fg = np.empty(intr.width * intr.height, np.int32)
        self._n_fg = 0
        self._members = np.empty(intr.width * intr.height, np.int32)
        self._visited = np.zeros(intr.width * intr.height, bool)
        self._rng = np.random.default_rng(params.seed)
        self.reset()

    @property
    def planes(self) -> np.ndarray:
        """(P, 4) background planes (n, d), n·p + d = 0, in camera space."""
        return self._planes.copy()

    def with_attached(self, seg: Segmentation) -> Segmentation:
        """``seg`` (this frame's person) with every other foreground component that
        touches it in the image, whatever the depth step between them.

        A forearm held more than ``max_jump`` in front of the torso is a component
        of its own, and the largest component leaves it out; the dense stage needs
        it (a model forearm placed there would otherwise be pushed off it).  Only
        for the frame last segmented.
        """
        if seg.n == 0:
            return seg
        n = attached_component(self._z.reshape(-1), self.intr.width, self._fg[:self._n_fg],
                               seg.pixels, self._visited, self._members)
        return _gather(self._z, np.sort(self._members[:n]), self._rx, self._ry)

    def up(self) -> np.ndarray | None:
        """Gravity's up in camera space: the floor's normal, or None without a floor.

        The floor is the room plane most nearly along the camera's +y (cameras
        stand roughly upright), oriented towards the camera, which is above it.
        """
        if not len(self._planes):
            return None
        n = self._planes[np.argmax(np.abs(self._planes[:, 1]))]
        if abs(n[1]) < FLOOR_MIN_UP:
            return None
        return n[:3] * (1.0 if n[3] > 0 else -1.0)

    def reset(self) -> None:
        """Forget the background; the next frame fits it again."""
        self._planes = np.zeros((0, 4))
        self._bg = np.full((self.intr.height, self.intr.width), np.inf)
        self._on_fit = 0
        self._frames_since_fit: int | None = None

    def segment(self, depth: np.ndarray, scale: float) -> Segmentation:
        """Person of a uint16 depth frame (``scale`` metres per unit, 0 = no measurement)."""
        depth = self._check_frame(depth, scale)
        if self._due_for_fit():
            self.fit_background(depth, scale)
        else:
            self._frames_since_fit += 1
            n_on, n_behind = self._foreground(depth, scale)
            if self._stale(n_on, n_behind):
                self.fit_background(depth, scale)
        return self._person()

    def fit_background(self, depth: np.ndarray, scale: float) -> np.ndarray:
        """Find the room's planes in this frame and cache them; returns them (P, 4).

        Leaves this frame's foreground ready for :meth:`_person`.
        """
        depth = self._check_frame(depth, scale)
        p = self.params
        z = depth.astype(np.float64) * scale
        valid = (depth > 0) & (z >= p.z_min) & (z <= p.z_max)
        v, u = np.nonzero(valid)
        pts = (z[valid], self._rx[u], self._ry[v])
        xyz = np.stack([pts[0] * pts[1], pts[0] * pts[2], pts[0]], axis=1)
        remaining = np.ones(len(v), bool)
        min_px = p.min_plane_frac * depth.size
        planes = []
        while len(planes) < p.max_planes and remaining.sum() >= max(min_px, 3):
            plane = self._ransac(*(a[remaining] for a in pts))
            if plane is None:
                break
            plane = _refine_plane(plane, xyz, *pts, p.tol_a, p.tol_b)
            on, behind = _plane_classes(plane, *pts, p.tol_a, p.tol_b)
            if on.sum() < min_px or behind.sum() > p.max_behind_frac * on.sum():
                break
            planes.append(plane)
            remaining &= ~(on | behind)
        self._planes = np.array(planes).reshape(-1, 4)
        self._bg = background_depth(self._planes, self._rx, self._ry)
        self._frames_since_fit = 0
        self._on_fit = self._foreground(depth, scale)[0]
        return self.planes

    def _due_for_fit(self) -> bool:
        if self._frames_since_fit is None:
            return True
        return len(self._planes) == 0 and self._frames_since_fit >= self.params.retry_frames

    def _stale(self, n_on: int, n_behind: int) -> bool:
        if len(self._planes) == 0:
            return False
        p = self.params
        return n_on < p.verify_min_on * self._on_fit or n_behind > p.max_behind_frac * self._on_fit

    def _foreground(self, depth, scale) -> tuple[int, int]:
        """Fill the foreground buffers; returns (n_on, n_behind) for the background check."""
        p = self.params
        self._n_fg, n_on, n_behind = foreground(depth, float(scale), self._bg,
                                                p.tol_a, p.tol_b, p.z_min, p.z_max, self._z, self._fg)
        return n_on, n_behind

    def _person(self) -> Segmentation:
        fg = self._fg[:self._n_fg]
        start, size = largest_component(self._z.reshape(-1), self.intr.width, fg,
                                        self.params.max_jump, self._members, self._visited)
        if size < self.params.min_person_px:
            size = 0
        return _gather(self._z, self._members[start:start + size], self._rx, self._ry)

    def _ransac(self, z, rx, ry) -> np.ndarray | None:
        p = self.params
        if len(z) > p.ransac_points:
            pick = self._rng.choice(len(z), p.ransac_points, replace=False)
            z, rx, ry = z[pick], rx[pick], ry[pick]
        triples = self._rng.integers(0, len(z), (p.ransac_iters, 3)).astype(np.int32)
        planes = np.zeros((p.ransac_iters, 4))
        counts = np.zeros(p.ransac_iters, np.int64)
        plane_hypotheses(z, rx, ry, triples, p.tol_a, p.tol_b, planes, counts)
        best = int(np.argmax(counts))
        return planes[best] if counts[best] >= 3 else None

    def _check_frame(self, depth, scale) -> np.ndarray:
        if not isinstance(depth, np.ndarray) or depth.dtype != np.uint16:
            raise SegmentationError(f"depth must be a uint16 numpy array, got "
                                    f"{type(depth).__name__} {getattr(depth, 'dtype', '')}")
        shape = (self.intr.height, self.intr.width)
        if depth.shape != shape:
            raise SegmentationError(f"depth has shape {depth.shape}, the camera gives {shape}")
        if not (_is_number(scale) and math.isfinite(scale) and scale > 0):
            raise SegmentationError(f"scale must be a positive number of metres per unit, got {scale!r}")
        return np.ascontiguousarray(depth)


def segment_rendered(depth_m: np.ndarray, intr: Intrinsics, mask: np.ndarray | None = None) -> Segmentation:
    """Points of a rendered (virtual) depth image in metres; ``mask`` defaults to depth > 0.

    A rendered body has no background, so nothing is removed.
    """
    depth_m = np.asarray(depth_m)
    shape = (intr.height, intr.width)
    if depth_m.shape != shape or depth_m.dtype.kind != "f":
        raise SegmentationError(f"depth_m must be a float array of shape {shape}, "
                                f"got {depth_m.dtype} {depth_m.shape}")
    mask = depth_m > 0 if mask is None else np.asarray(mask)
    if mask.shape != shape or mask.dtype != bool:
        raise SegmentationError(f"mask must be a bool array of shape {shape}, got {mask.dtype} {mask.shape}")
    z = np.ascontiguousarray(depth_m, dtype=np.float64)
    inside = z[mask]
    if not (np.isfinite(inside).all() and (inside > 0).all()):
        raise SegmentationError("depth_m must be finite and positive inside the mask")
    return _gather(z, np.flatnonzero(mask).astype(np.int32), *rays(intr))


def _gather(z: np.ndarray, members: np.ndarray, rx: np.ndarray, ry: np.ndarray) -> Segmentation:
    """Segmentation of the pixels ``members`` (flat indices) of depth image z (metres)."""
    mask = np.empty(z.shape, bool)
    points = np.empty((len(members), 3))
    pixels = np.empty(len(members), np.int32)
    total = gather_component(z, members, rx, ry, mask, points, pixels)
    centroid = total / len(members) if len(members) else np.full(3, np.nan)
    return Segmentation(mask, points, pixels, centroid)


def _plane_classes(plane, z, rx, ry, tol_a, tol_b) -> tuple[np.ndarray, np.ndarray]:
    """Masks of points on the plane (within tol(z) in depth) and behind it."""
    nx, ny, nz, d = plane
    s = nx * rx + ny * ry + nz
    with np.errstate(divide="ignore", invalid="ignore"):
        resid = np.where(s < 0.0, z + d / s, -np.inf)
    tol = tol_a + tol_b * z * z
    return np.abs(resid) < tol, resid > tol


def _refine_plane(plane, pts, z, rx, ry, tol_a, tol_b, rounds: int = 2) -> np.ndarray:
    """Least-squares plane through the inliers (smallest eigenvector of their scatter), twice."""
    for _ in range(rounds):
        on = _plane_classes(plane, z, rx, ry, tol_a, tol_b)[0]
        if on.sum() < 3:
            break
        q = pts[on]
        centre = q.mean(axis=0)
        normal = np.linalg.eigh(q.T @ q / len(q) - np.outer(centre, centre))[1][:, 0]
        d = -float(normal @ centre)
        plane = np.append(normal, d) * (1.0 if d > 0 else -1.0)
    return plane


def _is_number(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _check_params(p: SegmentParams) -> None:
    if not isinstance(p, SegmentParams):
        raise SegmentationError(f"params must be a SegmentParams, got {type(p).__name__}")
    positive = ("z_min", "z_max", "tol_a", "max_jump", "min_plane_frac", "ransac_iters",
                "ransac_points", "retry_frames", "verify_min_on")
    bad = [name for name in positive if not (_is_number(getattr(p, name)) and getattr(p, name) > 0)]
    bad += [name for name in ("tol_b", "max_planes", "max_behind_frac", "min_person_px")
            if not (_is_number(getattr(p, name)) and getattr(p, name) >= 0)]
    bad += [name for name in ("ransac_iters", "ransac_points", "max_planes", "retry_frames",
                              "min_person_px") if not isinstance(getattr(p, name), (int, np.integer))]
    if not bad and not p.z_max > p.z_min:
        bad.append("z_max <= z_min")
    if bad:
        raise SegmentationError(f"bad segmentation parameters: {', '.join(bad)} in {p}")
