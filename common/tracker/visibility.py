"""Tracker stage 5: the visibility model (paper Sect. 4, Eq. 2).

Render the tracker mesh in a pose (X^DB in the pipeline) into a z-buffer,
decide per vertex whether the camera sees it (C_X), measure each body
part's visible share V_b, keep the parts above τ3 (B_vis) and their
parameters (X_act), and take the first M geodesic extrema of the virtual
depth image back to the mesh vertices that produced them (C_X^M).
See docs/tracker_stages.md, section 5.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common.body import PARTS, FittedBody
from common.camera import Intrinsics
from common.kernels.visibility import depth_centroid, surface_ring, vertex_visibility
from common.render import new_result, render_into
from common.skeleton import DOF_JOINT, DOF_TRANSLATION
from common.tracker.energy import PoseModel, check_params
from common.tracker.geodesic import Extrema, extrema_from_depth

ZNEAR = 0.1  # m, as common.render
# What evaluate(..., sparse=False) leaves in place of C_X^M's extrema.
NO_EXTREMA = Extrema(np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros(0, np.int32),
                     np.full(5, np.nan), np.zeros(0), -1)


class VisibilityError(ValueError):
    """Bad settings or input for the visibility model."""


@dataclass(frozen=True)
class Visibility:
    params: np.ndarray            # (42,) the pose evaluated
    verts: np.ndarray             # (V, 3) skinned tracker mesh, camera space
    visible: np.ndarray           # (V,) bool, C_X: vertices the camera sees
    part_visibility: dict         # part -> V_b (Eq. 2)
    visible_parts: tuple          # B_vis = {b : V_b > τ3}, in PARTS order
    active: np.ndarray            # (A,) int32 X_act = ∪_{b ∈ B_vis} X_b, sorted
    depth: np.ndarray | None      # (H, W) virtual depth image I_X, metres, 0 = empty
                                  #   (None when evaluated for the dense stage)
    depth_centroid: np.ndarray    # (3,) mean camera-space point of I_X (NaN when empty)
    extrema: Extrema              # first M geodesic extrema of ``depth``
    model_vertices: np.ndarray    # (≤M,) int32 C_X^M: extrema -> vertices, visible parts only
    surface: np.ndarray           # (S,) int32 searched by Eq. 5: visible parts' C_X + one ring
    surface_mask: np.ndarray      # (V,) bool, the same as a mask
    timings: dict                 # ms: "skin", "render", "visibility", "extrema", "total"


class VisibilityModel:
    """Visibility of the fitted tracker mesh to one camera."""

    def __init__(self, fitted: FittedBody, intrinsics: Intrinsics, tau3: float = 0.1,
                 n_model_extrema: int = 50, depth_tol: float = 0.02, extrema_step: int = 2,
                 max_edge: float = 0.06):
        if not isinstance(intrinsics, Intrinsics):
            raise VisibilityError(f"intrinsics must be an Intrinsics, "
                                  f"got {type(intrinsics).__name__}")
        if not 0.0 <= tau3 < 1.0:
            raise VisibilityError(f"tau3 must lie in [0, 1), got {tau3!r}")
        if not (isinstance(n_model_extrema, (int, np.integer)) and n_model_extrema >= 1):
            raise VisibilityError(f"n_model_extrema must be a positive integer, "
                                  f"got {n_model_extrema!r}")
        if not depth_tol > 0.0:
            raise VisibilityError(f"depth_tol must be a positive distance, got {depth_tol!r}")
        self.pose = PoseModel(fitted)
        self.intr = intrinsics
        self.tau3 = float(tau3)
        self.n_model_extrema = int(n_model_extrema)
        self.depth_tol = float(depth_tol)
        self.extrema_options = {"step": extrema_step, "max_edge": max_edge}
        model = fitted.model
        self.tris = np.ascontiguousarray(model.tris, dtype=np.int32)
        self.part_of = np.ascontiguousarray(model.part_of, dtype=np.int8)
        self.part_sizes = np.bincount(self.part_of, minlength=len(PARTS))
        if np.any(self.part_sizes == 0):
            raise VisibilityError(f"every body part needs vertices, got sizes {self.part_sizes}")
        self.part_params = _part_params(model.part_joints)
        self._render = new_result(intrinsics)
        self._visible = np.empty(self.pose.n_vertices, bool)
        self._part_seen = np.zeros(len(PARTS), np.int64)
        self._ring = np.empty(self.pose.n_vertices, bool)
        self._state = np.empty(self.pose.n_vertices, np.int8)

    def active_params(self, visible_parts) -> np.ndarray:
        """X_act: sorted indices of every parameter that moves a vertex of a visible part."""
        unknown = set(visible_parts) - set(PARTS)
        if unknown:
            raise VisibilityError(f"unknown body parts {sorted(unknown)}, expected some of {PARTS}")
        chosen = [self.part_params[p] for p in visible_parts]
        return np.unique(np.concatenate(chosen)).astype(np.int32) if chosen \
            else np.zeros(0, np.int32)

    def evaluate(self, params, sparse: bool = True) -> Visibility:
        """Render the mesh in pose ``params`` and derive C_X, V_b, B_vis, X_act, I_X and C_X^M.

        Without ``sparse`` only what the dense stage reads (C_X, V_b, B_vis, X_act and
        I_X's centroid): no C_X^M (empty extrema and model vertices), no searched
        surface (empty) and no copy of I_X (``depth`` None)."""
        clock = [time.perf_counter()]
        params = check_params(params).copy()
        verts = self.pose.skin(params)
        clock.append(time.perf_counter())
        out = render_into(self._render, verts, self.tris, self.intr, ZNEAR)
        clock.append(time.perf_counter())
        i = self.intr
        vertex_visibility(verts, out.depth, float(i.fx), float(i.fy), float(i.cx), float(i.cy),
                          ZNEAR, self.depth_tol, self.part_of, self._visible, self._part_seen)
        share = self._part_seen / self.part_sizes
        part_ok = share > self.tau3
        centroid = np.empty(3)
        depth_centroid(out.depth, float(i.fx), float(i.fy), float(i.cx), float(i.cy), centroid)
        visible, depth = self._visible.copy(), out.depth.copy() if sparse else None
        if sparse:
            surface_ring(self._visible, self.part_of, part_ok, self.tris, self._state, self._ring)
            surface_mask = self._ring.copy()
        else:
            surface_mask = np.zeros(len(visible), bool)
        clock.append(time.perf_counter())
        if sparse:
            extrema = extrema_from_depth(depth, self.intr, n_extrema=self.n_model_extrema,
                                         **self.extrema_options)
            hit = out.vert_id.reshape(-1)[extrema.pixels]
            model_vertices = hit[part_ok[self.part_of[hit]]].astype(np.int32)
        else:
            extrema, model_vertices = NO_EXTREMA, np.zeros(0, np.int32)
        clock.append(time.perf_counter())
        visible_parts = tuple(p for k, p in enumerate(PARTS) if part_ok[k])
        ms = np.diff(clock) * 1e3
        timings = dict(zip(("skin", "render", "visibility", "extrema"), ms.tolist()),
                       total=float(ms.sum()))
        return Visibility(params, verts, visible, dict(zip(PARTS, share.tolist())), visible_parts,
                          self.active_params(visible_parts), depth, centroid, extrema,
                          model_vertices,
                          np.flatnonzero(surface_mask).astype(np.int32), surface_mask, timings)


def _part_params(part_joints: dict) -> dict:
    """X_b per part: the DOFs of the joints that move its vertices, plus the root translation."""
    out = {}
    for part in PARTS:
        moves = np.isin(DOF_JOINT, part_joints[part]) | DOF_TRANSLATION
        out[part] = np.flatnonzero(moves).astype(np.int32)
    return out
