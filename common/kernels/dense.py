"""The dense generative energy and its Levenberg–Marquardt solver (numba).

Every residual of the data terms is r = g · v_i(θ) - c for one skinned
vertex v_i and a fixed 3-vector g: point-to-plane rows (g a normal) and the
silhouette's rows (g spanning the image plane).  Its Jacobian row is exact
and touches only the ancestors of the vertex's skinning joints: rotating
DOF k of joint j (camera-space axis a_k through p_j) moves the part of the
vertex that joint m below j carries, w_m M_m v0, by a_k × (M_m v0 - p_j), so

    ∂r/∂θ_k = Σ_{m below j} w_m a_k · ((M_m v0 - p_j) × g),   ∂r/∂t = dir_t · g.

Each row goes into JᵀWJ and JᵀWr over the columns it touches (a sparse
rank-1 update).  The IMU rows (an axis fixed in bone b, rotated by the
bone's global rotation, against the measured axis) have ∂d/∂θ_k = a_k × d;
the temporal and limit rows are per parameter.  Terms are robust
(Geman–McClure ρ(s) = s²/(1+s²) of the residual in units of its scale,
reweighted every association) and each is a mean over its rows, so every
term's weight reads the same whatever the person's size in the image.
Weights and scales: :class:`common.tracker.dense.DenseWeights`.
References: central finite differences of the skinned vertices and a dense
numpy normal-equations solve (tests/test_dense.py).
"""
import math
from collections import namedtuple

import numba as nb
import numpy as np

from common.kernels.nngrid import grid_fill, grid_layout, grid_nearest
from common.kernels.posing import pose_matrices
from common.kernels.qmath import qrot

# One depth frame: mask bool[H,W], points/normals f8[H,W,3] (the person's pixels),
# near_v/near_u int32[H,W] (nearest person pixel), samples/sample_px: the data
# points f8[S,3] pulled onto the model; fx fy cx cy the intrinsics.
Image = namedtuple("Image", "mask points normals near_v near_u samples fx fy cx cy")

# Term weights and scales (floats; common.tracker.dense.DenseWeights documents each).
Terms = namedtuple("Terms", "model sigma_model gate_model silhouette sigma_sil data sigma_data "
                            "gate_data orient sigma_orient temporal sigma_rot sigma_trans "
                            "limits limit_margin visible_tol")

# The body's constant surface data: rest normals f8[V,3] and the vertices whose
# model -> data rows are evaluated, subset int32[M] (spread over the mesh).
Surface = namedtuple("Surface", "normals0 subset")

# Scratch of one solve (common.tracker.dense.new_work sizes it).
Work = namedtuple("Work", "pos rot axes mats verts normals facing visible zbuf vis_pts vis_idx "
                          "origin dims start order cell_id jac touched mark stamp "
                          "h b h_try b_try terms terms_try")

# Indices of the per-term energies in Work.terms.
E_MODEL, E_SIL, E_DATA, E_ORIENT, E_TEMPORAL, E_LIMITS = range(6)
N_TERMS = 6
MAX_GRID_CELLS = 1 << 14


@nb.njit(cache=True, inline="always")
def _rho(s2):
    """Geman–McClure of a squared scaled residual, and its reweighting factor."""
    d = 1.0 + s2
    return s2 / d, 1.0 / (d * d)


@nb.njit(cache=True)
def pose_surface(rig, surface, params, work):
    """Pose ``params``: joints, DOF axes, skinning matrices, every vertex and its
    normal (rest normals through the blended linear part, renormalised)."""
    pose_matrices(rig, params, work.pos, work.rot, work.axes, work.mats)
    verts, w_idx, w_val, mats, n0 = rig.verts, rig.w_idx, rig.w_val, work.mats, surface.normals0
    for i in range(verts.shape[0]):
        x, y, z = verts[i, 0], verts[i, 1], verts[i, 2]
        a, b, c = n0[i, 0], n0[i, 1], n0[i, 2]
        ox = oy = oz = nx = ny = nz = 0.0
        for k in range(w_idx.shape[1]):
            w = w_val[i, k]
            if w == 0.0:
                continue
            j = w_idx[i, k]
            m = mats[j]
            ox += w * (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3])
            oy += w * (m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3])
            oz += w * (m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3])
            nx += w * (m[0, 0] * a + m[0, 1] * b + m[0, 2] * c)
            ny += w * (m[1, 0] * a + m[1, 1] * b + m[1, 2] * c)
            nz += w * (m[2, 0] * a + m[2, 1] * b + m[2, 2] * c)
        work.verts[i, 0], work.verts[i, 1], work.verts[i, 2] = ox, oy, oz
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if norm > 0.0:
            nx, ny, nz = nx / norm, ny / norm, nz / norm
        work.normals[i, 0], work.normals[i, 1], work.normals[i, 2] = nx, ny, nz


@nb.njit(cache=True)
def splat_visibility(verts, normals, fx, fy, cx, cy, tol, zbuf, facing, visible):
    """Which vertices the camera sees in the current pose.

    A vertex faces the camera when its normal points against its viewing
    ray; the facing vertices are splatted into zbuf f8[h,w] (a z-buffer at
    1/s of the image, s = the image width over w) and a facing vertex is
    visible unless the splat is nearer than it by more than ``tol``.
    Returns how many are visible.
    """
    h, w = zbuf.shape
    zbuf[:] = np.inf
    for i in range(verts.shape[0]):
        x, y, z = verts[i, 0], verts[i, 1], verts[i, 2]
        f = z > 0.0 and normals[i, 0] * x + normals[i, 1] * y + normals[i, 2] * z < 0.0
        facing[i] = f
        if f:
            u, v = _cell(x, y, z, fx, fy, cx, cy, zbuf.shape)
            if u >= 0 and z < zbuf[v, u]:
                zbuf[v, u] = z
    count = 0
    for i in range(verts.shape[0]):
        seen = False
        if facing[i]:
            u, v = _cell(verts[i, 0], verts[i, 1], verts[i, 2], fx, fy, cx, cy, zbuf.shape)
            seen = u < 0 or verts[i, 2] <= zbuf[v, u] + tol
        visible[i] = seen
        count += seen
    return count


@nb.njit(cache=True, inline="always")
def _cell(x, y, z, fx, fy, cx, cy, shape):
    """z-buffer cell of a camera-space point ((-1, -1) off the image); the buffer
    covers the image (2·cx + 1 columns) at ``shape``."""
    h, w = shape
    scale = w / (2.0 * cx + 1.0)
    u = math.floor((cx - fx * x / z + 0.5) * scale)
    v = math.floor((cy - fy * y / z + 0.5) * scale)
    if 0 <= u < w and 0 <= v < h:
        return int(u), int(v)
    return -1, -1


@nb.njit(cache=True, inline="always")
def point_jacobian(parents, col_start, cols, trans, verts, w_idx, w_val, mats, pos, axes, i,
                   g0, g1, g2, jac, touched, mark, stamp):
    """jac[c] = ∂(g · v_i)/∂θ_c for every column c the vertex depends on, listed in
    touched[:n]; returns n.  mark int64[P] / stamp: columns seen in this row."""
    n = 0
    for c in trans:
        jac[c] = axes[c, 0] * g0 + axes[c, 1] * g1 + axes[c, 2] * g2
        mark[c] = stamp
        touched[n] = c
        n += 1
    x, y, z = verts[i, 0], verts[i, 1], verts[i, 2]
    for k in range(w_idx.shape[1]):
        w = w_val[i, k]
        if w == 0.0:
            continue
        m = w_idx[i, k]
        ux = mats[m, 0, 0] * x + mats[m, 0, 1] * y + mats[m, 0, 2] * z + mats[m, 0, 3]
        uy = mats[m, 1, 0] * x + mats[m, 1, 1] * y + mats[m, 1, 2] * z + mats[m, 1, 3]
        uz = mats[m, 2, 0] * x + mats[m, 2, 1] * y + mats[m, 2, 2] * z + mats[m, 2, 3]
        a = m
        while a >= 0:
            if col_start[a] < col_start[a + 1]:
                # (u - p_a) × g
                dx, dy, dz = ux - pos[a, 0], uy - pos[a, 1], uz - pos[a, 2]
                qx = dy * g2 - dz * g1
                qy = dz * g0 - dx * g2
                qz = dx * g1 - dy * g0
                for s in range(col_start[a], col_start[a + 1]):
                    c = cols[s]
                    val = w * (axes[c, 0] * qx + axes[c, 1] * qy + axes[c, 2] * qz)
                    if mark[c] != stamp:
                        mark[c] = stamp
                        jac[c] = val
                        touched[n] = c
                        n += 1
                    else:
                        jac[c] += val
            a = parents[a]
    return n


@nb.njit(cache=True, inline="always")
def _add_row(jac, touched, n, r, weight, h, b):
    """JᵀWJ and JᵀWr of one row into h (either triangle; see _symmetrise) and b."""
    for p in range(n):
        a = touched[p]
        wa = weight * jac[a]
        b[a] += wa * r
        for q in range(p, n):
            c = touched[q]
            h[a, c] += wa * jac[c]


@nb.njit(cache=True)
def _symmetrise(h):
    """Each pair's sum lies in h[a, c] + h[c, a] (rows list columns in any order)."""
    n = h.shape[0]
    for a in range(n):
        for c in range(a + 1, n):
            s = h[a, c] + h[c, a]
            h[a, c] = s
            h[c, a] = s


@nb.njit(cache=True)
def build(rig, surface, image, orient, prior, has_prior, lo, hi, wrap, terms, params, work,
          h, b, energies):
    """Associate in pose ``params`` and build the normal equations there.

    Fills h f8[P,P] = JᵀWJ, b f8[P] = JᵀWr (W: each row's weight with its
    Geman–McClure reweighting) and energies f8[N_TERMS]; returns the total
    energy.  orient: :data:`common.kernels.energy.Orient` (weights: the
    relative weight of each axis, 0 = off); prior f8[P] the velocity-
    predicted pose the temporal term pulls towards (when ``has_prior``);
    lo/hi/wrap the parameter limits.
    """
    pose_surface(rig, surface, params, work)
    h[:] = 0.0
    b[:] = 0.0
    energies[:] = 0.0
    splat_visibility(work.verts, work.normals, image.fx, image.fy, image.cx, image.cy,
                     terms.visible_tol, work.zbuf, work.facing, work.visible)
    _model_terms(rig, surface, image, terms, work, h, b, energies)
    _data_term(rig, image, terms, work, h, b, energies)
    if orient.joints.shape[0] > 0 and terms.orient > 0.0:
        energies[E_ORIENT] = _orient_term(rig, orient, terms, work, h, b)
    _prior_terms(params, prior, has_prior, lo, hi, wrap, terms, h, b, energies)
    _symmetrise(h)
    return energies.sum()


@nb.njit(cache=True)
def _model_terms(rig, surface, image, terms, work, h, b, energies):
    """Model -> data: each visible vertex of the subset against the observed surface
    at its pixel (point-to-plane, gated in depth), or, off the person, towards the
    nearest person pixel's ray (silhouette)."""
    hh, ww = image.mask.shape
    verts, normals = work.verts, work.normals
    n_vis = 0
    for s in range(surface.subset.shape[0]):
        n_vis += work.visible[surface.subset[s]]
    if n_vis == 0:
        return
    w_model = terms.model / (n_vis * terms.sigma_model ** 2)
    w_sil = terms.silhouette / (n_vis * terms.sigma_sil ** 2)
    e_model = 0.0
    e_sil = 0.0
    jac, touched, mark = work.jac, work.touched, work.mark
    fx, fy, cx, cy = image.fx, image.fy, image.cx, image.cy
    for s in range(surface.subset.shape[0]):
        i = surface.subset[s]
        if not work.visible[i]:
            continue
        x, y, z = verts[i, 0], verts[i, 1], verts[i, 2]
        u = int(math.floor(cx - fx * x / z + 0.5))
        v = int(math.floor(cy - fy * y / z + 0.5))
        inside = 0 <= u < ww and 0 <= v < hh
        if inside and image.mask[v, u]:
            p = image.points[v, u]
            if abs(z - p[2]) > terms.gate_model:
                e_model += 1.0   # an occluder, or a part the data do not show here
                continue
            g = image.normals[v, u]
            r = g[0] * (x - p[0]) + g[1] * (y - p[1]) + g[2] * (z - p[2])
            rho, rw = _rho(r * r / terms.sigma_model ** 2)
            e_model += rho
            work.stamp[0] += 1
            n = point_jacobian(rig.parents, rig.col_start, rig.cols, rig.trans, rig.verts,
                               rig.w_idx, rig.w_val, work.mats, work.pos, work.axes, i,
                               g[0], g[1], g[2], jac, touched, mark, work.stamp[0])
            _add_row(jac, touched, n, r, w_model * rw, h, b)
            continue
        nv = image.near_v[min(max(v, 0), hh - 1), min(max(u, 0), ww - 1)]
        nu = image.near_u[min(max(v, 0), hh - 1), min(max(u, 0), ww - 1)]
        if nv < 0:
            e_sil += 1.0
            continue
        # Offsets from the ray through the nearest person pixel, at the vertex's depth:
        # linear in the vertex, so its rows are exact.
        gu = (nu - cx) / fx
        gv = (nv - cy) / fy
        ru = x + gu * z
        rv = y + gv * z
        rho, rw = _rho((ru * ru + rv * rv) / terms.sigma_sil ** 2)
        e_sil += rho
        work.stamp[0] += 1
        n = point_jacobian(rig.parents, rig.col_start, rig.cols, rig.trans, rig.verts, rig.w_idx,
                           rig.w_val, work.mats, work.pos, work.axes, i, 1.0, 0.0, gu, jac,
                           touched, mark, work.stamp[0])
        _add_row(jac, touched, n, ru, w_sil * rw, h, b)
        work.stamp[0] += 1
        n = point_jacobian(rig.parents, rig.col_start, rig.cols, rig.trans, rig.verts, rig.w_idx,
                           rig.w_val, work.mats, work.pos, work.axes, i, 0.0, 1.0, gv, jac,
                           touched, mark, work.stamp[0])
        _add_row(jac, touched, n, rv, w_sil * rw, h, b)
    energies[E_MODEL] = terms.model * e_model / n_vis
    energies[E_SIL] = terms.silhouette * e_sil / n_vis


@nb.njit(cache=True)
def _data_term(rig, image, terms, work, h, b, energies):
    """Data -> model: each sample to its nearest visible vertex, point-to-plane on the
    model's normal there, gated by the distance."""
    n_samples = image.samples.shape[0]
    if n_samples == 0 or terms.data == 0.0:
        return
    n = 0
    for i in range(work.verts.shape[0]):
        if work.visible[i]:
            work.vis_pts[n] = work.verts[i]
            work.vis_idx[n] = i
            n += 1
    pts = work.vis_pts[:n]
    weight = terms.data / (n_samples * terms.sigma_data ** 2)
    if n == 0:
        energies[E_DATA] = terms.data
        return
    cell = grid_layout(pts, 0.04, MAX_GRID_CELLS, work.origin, work.dims)
    grid_fill(pts, work.origin, cell, work.dims, work.start, work.order, work.cell_id)
    e = 0.0
    jac, touched, mark = work.jac, work.touched, work.mark
    gate2 = terms.gate_data ** 2
    for s in range(n_samples):
        p = image.samples[s]
        k, d2 = grid_nearest(pts, work.origin, work.dims, cell, work.start, work.order, p, -1)
        if d2 > gate2:
            e += 1.0
            continue
        i = work.vis_idx[k]
        g = work.normals[i]
        r = g[0] * (pts[k, 0] - p[0]) + g[1] * (pts[k, 1] - p[1]) + g[2] * (pts[k, 2] - p[2])
        rho, rw = _rho(r * r / terms.sigma_data ** 2)
        e += rho
        work.stamp[0] += 1
        m = point_jacobian(rig.parents, rig.col_start, rig.cols, rig.trans, rig.verts, rig.w_idx,
                           rig.w_val, work.mats, work.pos, work.axes, i, g[0], g[1], g[2], jac,
                           touched, mark, work.stamp[0])
        _add_row(jac, touched, m, r, weight * rw, h, b)
    energies[E_DATA] = terms.data * e / n_samples


@nb.njit(cache=True)
def orient_jacobian(parents, col_start, cols, axes, joint, d, jac, touched):
    """Rows ∂d/∂θ_c = a_c × d of an axis d carried by ``joint``: jac f8[P,3] for the
    columns listed in touched[:n]; returns n."""
    n = 0
    a = joint
    while a >= 0:
        for s in range(col_start[a], col_start[a + 1]):
            c = cols[s]
            jac[c, 0] = axes[c, 1] * d[2] - axes[c, 2] * d[1]
            jac[c, 1] = axes[c, 2] * d[0] - axes[c, 0] * d[2]
            jac[c, 2] = axes[c, 0] * d[1] - axes[c, 1] * d[0]
            touched[n] = c
            n += 1
        a = parents[a]
    return n


@nb.njit(cache=True)
def _orient_term(rig, orient, terms, work, h, b):
    """The IMU axes: Σ w_b |R_b u_b - t_b|² / σ², a mean over the weighted axes."""
    total_w = 0.0
    for k in range(orient.joints.shape[0]):
        total_w += orient.weights[k]
    if total_w == 0.0:
        return 0.0
    scale = terms.orient / (total_w * terms.sigma_orient ** 2)
    d = np.empty(3)
    rows = np.empty((work.jac.shape[0], 3))
    touched = np.empty(work.jac.shape[0], np.int32)
    e = 0.0
    for k in range(orient.joints.shape[0]):
        w = orient.weights[k] * scale
        if w == 0.0:
            continue
        qrot(work.rot[orient.joints[k]], orient.local[k], d)
        n = orient_jacobian(rig.parents, rig.col_start, rig.cols, work.axes, orient.joints[k], d,
                            rows, touched)
        for comp in range(3):
            r = d[comp] - orient.targets[k, comp]
            e += w * r * r
            for p in range(n):
                a = touched[p]
                wa = w * rows[a, comp]
                b[a] += wa * r
                for q in range(p, n):
                    h[a, touched[q]] += wa * rows[touched[q], comp]
    return e


@nb.njit(cache=True)
def _prior_terms(params, prior, has_prior, lo, hi, wrap, terms, h, b, energies):
    """Per parameter: towards the predicted pose (temporal) and away from the limits
    (quadratic inside a margin before each finite limit)."""
    n = params.shape[0]
    e_t = 0.0
    e_l = 0.0
    for c in range(n):
        trans = not math.isfinite(lo[c])
        if has_prior and terms.temporal > 0.0:
            d = params[c] - prior[c]
            if not trans:
                d = (d + math.pi) % (2.0 * math.pi) - math.pi
            sigma = terms.sigma_trans if trans else terms.sigma_rot
            w = terms.temporal / (n * sigma * sigma)
            e_t += w * d * d
            h[c, c] += w
            b[c] += w * d
        if trans or wrap[c] or terms.limits == 0.0:
            continue
        m = terms.limit_margin
        over = params[c] - (hi[c] - m)
        under = params[c] - (lo[c] + m)
        d = over if over > 0.0 else (under if under < 0.0 else 0.0)
        if d != 0.0:
            w = terms.limits / (m * m)
            e_l += w * d * d
            h[c, c] += w
            b[c] += w * d
    energies[E_TEMPORAL] = e_t
    energies[E_LIMITS] = e_l


@nb.njit(cache=True)
def damped_step(h, b, active, damping, step):
    """step f8[P] = -(H + damping·diag(H))⁻¹ b over the active columns (0 elsewhere),
    by Cholesky; False if the damped matrix is not positive definite."""
    n = active.shape[0]
    a = np.empty((n, n))
    floor = 0.0
    for i in range(n):
        floor = max(floor, h[active[i], active[i]])
    floor = 1e-9 * floor + 1e-12
    for i in range(n):
        for j in range(n):
            a[i, j] = h[active[i], active[j]]
        a[i, i] += damping * h[active[i], active[i]] + floor
    # Cholesky a = L Lᵀ in place (lower triangle).
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        if s <= 0.0:
            return False
        a[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / a[j, j]
    y = np.empty(n)
    for i in range(n):
        s = -b[active[i]]
        for k in range(i):
            s -= a[i, k] * y[k]
        y[i] = s / a[i, i]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= a[k, i] * y[k]
        y[i] = s / a[i, i]
    step[:] = 0.0
    for i in range(n):
        step[active[i]] = y[i]
    return True


@nb.njit(cache=True, inline="always")
def _limit(value, lo, hi, wrap):
    if wrap:
        return lo + (value - lo) % (hi - lo)
    return min(max(value, lo), hi)


@nb.njit(cache=True)
def solve(rig, surface, image, orient, prior, has_prior, lo, hi, wrap, terms, x, active,
          n_iter, damping0, work, history):
    """Levenberg–Marquardt from x f8[P] (in/out) over the DOFs ``active`` int32[A].

    Every iteration associates again in the trial pose and builds its normal
    equations there; a trial with lower energy is kept and the damping cut,
    otherwise the damping grows and the step is taken again from the kept
    pose's equations.  history f8[n_iter+1]: the kept energy per iteration.
    Returns the energy of the pose left in x (its terms in work.terms).
    """
    energy = build(rig, surface, image, orient, prior, has_prior, lo, hi, wrap, terms, x, work,
                   work.h, work.b, work.terms)
    history[0] = energy
    damping = damping0
    step = np.empty(x.shape[0])
    trial = np.empty(x.shape[0])
    for it in range(n_iter):
        if damped_step(work.h, work.b, active, damping, step):
            for c in range(x.shape[0]):
                trial[c] = _limit(x[c] + step[c], lo[c], hi[c], wrap[c])
            e = build(rig, surface, image, orient, prior, has_prior, lo, hi, wrap, terms, trial,
                      work, work.h_try, work.b_try, work.terms_try)
            if e < energy:
                energy = e
                x[:] = trial
                work.h[:] = work.h_try
                work.b[:] = work.b_try
                work.terms[:] = work.terms_try
                damping = max(damping * 0.3, 1e-4)
            else:
                damping *= 4.0
        else:
            damping *= 4.0
        history[it + 1] = energy
    return energy
