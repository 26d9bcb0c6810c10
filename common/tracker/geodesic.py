"""Tracker stage 2: geodesic extrema of the segmented person (Baak et al. 2011; paper Sect. 6).

The person's pixels form a graph (8-neighbours closer than ``max_edge`` in
3-D, weighted by 3-D distance).  Dijkstra from the vertex nearest the
centroid gives the first extremum (the farthest vertex); each extremum then
becomes a zero-cost source and the distances are lowered exactly and
incrementally; the next extremum is the farthest vertex again.
``eps[i]`` = the first pass's distance of extremum i (i < 5) from the centroid
vertex, the paper's ε_i (Eq. 6).

The cost grows with the vertices, so a person near the camera is put on a
coarser grid: above ``PIXEL_BUDGET`` points the grid step grows until the
graph is no larger than a person of that many pixels would give (below it,
the graph is the full one, unchanged).

Works on real frames (:class:`~common.tracker.segmentation.Segmentation`) and
on rendered depth images in metres (:func:`extrema_from_depth`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.camera import Intrinsics
from common.kernels import geodesic as kernel
from common.tracker.segmentation import segment_rendered

N_EPS = 5
# Person pixels above which the graph is built on a coarser grid (docs/tracker_stages.md §2).
PIXEL_BUDGET = 7_000


class GeodesicError(ValueError):
    """Input the geodesic extrema cannot be computed from."""


@dataclass(frozen=True)
class Extrema:
    indices: np.ndarray          # (M,) int32 rows of the input points, in the order found
    points: np.ndarray           # (M, 3) float64 camera space
    pixels: np.ndarray           # (M,) int32 flat pixel index v·W + u
    eps: np.ndarray              # (5,) float64 first-pass distance of extrema 1..5; NaN if M < i
    dist_first_pass: np.ndarray  # (N,) float64 per input point; inf = not reached (other component,
                                 #   or not on the graph's grid when step > 1)
    source: int                  # row of the centroid vertex; -1 when there are no points
    step: int = 1                # grid step the graph was built on (above the pixel budget:
                                 #   larger than the one asked for)

    @property
    def m(self) -> int:
        return len(self.indices)


def geodesic_extrema(mask: np.ndarray, points: np.ndarray, n_extrema: int = 50,
                     max_edge: float = 0.06, step: int = 1,
                     centroid: np.ndarray | None = None,
                     max_pixels: int | None = PIXEL_BUDGET) -> Extrema:
    """First ``n_extrema`` geodesic extrema of the points of ``mask``.

    ``points`` (N, 3) belong to ``mask``'s True pixels in row-major order (as
    :class:`Segmentation` gives them).  ``step`` = 2 builds the graph on every
    second row and column only (about 4× fewer vertices; exact on that graph).
    ``max_pixels`` bounds the cost: with more points than that, the step is
    raised to the smallest one whose grid has at most ``max_pixels / step²``
    vertices, as for a person of ``max_pixels`` pixels farther away; None
    keeps ``step`` whatever the size.  ``centroid`` defaults to the mean of
    all points.
    """
    mask, points, pixels = _check_input(mask, points, n_extrema, max_edge, step, max_pixels)
    if step > 1 or (max_pixels is not None and len(pixels) > max_pixels):
        rows, step = _grid(mask, len(pixels), step, max_pixels)
        vert_pts, vert_pix = np.ascontiguousarray(points[rows]), pixels[rows]
    else:
        rows, vert_pts, vert_pix = None, points, pixels
    if len(vert_pix) == 0:
        return _empty(len(points), step)
    centre = kernel.mean_point(points) if centroid is None else _check_centroid(centroid)
    source = kernel.nearest_point(vert_pts, centre)
    vid = np.full(mask.shape, -1, np.int32)
    vid.reshape(-1)[vert_pix] = np.arange(len(vert_pix), dtype=np.int32)
    nbr = np.empty((len(vert_pix), 8), np.int32)
    wgt = np.empty((len(vert_pix), 8))
    kernel.build_grid_graph(vid, vert_pix, vert_pts, step, float(max_edge), nbr, wgt)
    dist_first = np.empty(len(vert_pix))
    dist = np.empty(len(vert_pix))
    found = np.empty(n_extrema, np.int32)
    m = kernel.geodesic_extrema(nbr, wgt, source, n_extrema, dist_first, dist, found)
    found = found[:m]
    eps = np.full(N_EPS, np.nan)
    eps[:min(m, N_EPS)] = dist_first[found[:N_EPS]]
    if rows is not None:
        found, source = rows[found].astype(np.int32), rows[source]
        dist_first = _spread(dist_first, rows, len(points))
    return Extrema(found, points[found], pixels[found], eps, dist_first, int(source), step)


def extrema_from_depth(depth_m: np.ndarray, intr: Intrinsics, mask: np.ndarray | None = None,
                       **options) -> Extrema:
    """Extrema of a depth image in metres (e.g. the body model rendered, paper Sect. 4)."""
    seg = segment_rendered(depth_m, intr, mask)
    return geodesic_extrema(seg.mask, seg.points, **options)


def _empty(n_points: int, step: int) -> Extrema:
    return Extrema(np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros(0, np.int32),
                   np.full(N_EPS, np.nan), np.full(n_points, np.inf), -1, step)


def _grid(mask, n_points, step, max_pixels):
    """Rows of the points on the graph's grid and its step: ``step``, or above the pixel
    budget the smallest larger one within it (a step >= the image's longer side
    leaves one pixel at most, so the search ends)."""
    rows = np.empty(n_points, np.int32)
    n = kernel.grid_rows(mask, step, rows)
    if max_pixels is not None and n_points > max_pixels:
        target = max_pixels / step ** 2
        while n > target and step < max(mask.shape):
            step += 1
            n = kernel.grid_rows(mask, step, rows)
    return rows[:n], step


def _spread(values, rows, n):
    out = np.full(n, np.inf)
    out[rows] = values
    return out


def _check_input(mask, points, n_extrema, max_edge, step, max_pixels):
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != bool:
        raise GeodesicError(f"mask must be a 2-D bool array, got {mask.dtype} {mask.shape}")
    points = np.asarray(points)
    pixels = np.flatnonzero(mask).astype(np.int32)
    n = len(pixels)
    if points.shape != (n, 3) or points.dtype.kind != "f":
        raise GeodesicError(f"points must be float (N, 3) with N = {n} mask pixels, "
                            f"got {points.dtype} {points.shape}")
    if not np.isfinite(points).all():
        raise GeodesicError("points must be finite")
    if not (isinstance(n_extrema, (int, np.integer)) and n_extrema >= 1):
        raise GeodesicError(f"n_extrema must be a positive integer, got {n_extrema!r}")
    if not (isinstance(step, (int, np.integer)) and step >= 1):
        raise GeodesicError(f"step must be a positive integer, got {step!r}")
    if not (isinstance(max_edge, (int, float)) and math.isfinite(max_edge) and max_edge > 0):
        raise GeodesicError(f"max_edge must be a positive distance in metres, got {max_edge!r}")
    if not (max_pixels is None or (isinstance(max_pixels, (int, np.integer)) and max_pixels >= 1)):
        raise GeodesicError(f"max_pixels must be a positive integer or None, got {max_pixels!r}")
    return mask, np.ascontiguousarray(points, dtype=np.float64), pixels


def _check_centroid(centroid) -> np.ndarray:
    c = np.asarray(centroid, dtype=np.float64)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise GeodesicError(f"centroid must be 3 finite numbers, got {centroid!r}")
    return c
