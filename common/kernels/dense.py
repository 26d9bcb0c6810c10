"""The dense generative energy and its Levenberg–Marquardt solver (numba).

Every residual of the data terms is r = g · v_i(θ) - c for one skinned
vertex v_i and a fixed 3-vector g: point-to-plane rows (g a normal) and the
silhouette's rows (g spanning the image plane).  Its Jacobian row is exact
and touches only the ancestors of the vertex's skinning joints: rotating
DOF k of joint j (camera-space axis a_k through p_j) moves the part of the
vertex that joint m below j carries, w_m M_m v0, by a_k × (M_m v0 - p_j), so

    ∂r/∂θ_k = Σ_{m below j} w_m a_k · ((M_m v0 - p_j) × g),   ∂r/∂t = dir_t · g.

With the twist of DOF k, ξ_k = (a_k, p_j × a_k), and ω = (v × g, g) this is
ξ_k · ω for every DOF at or above the joints that skin the vertex, so the
rows' share of JᵀWJ is summed as 6×6 blocks w ω ωᵀ per joint and spread
over the DOFs once per build (:func:`rows_into_equations`); only a blended
vertex's deeper joints get entries of their own.  The IMU rows (an axis
fixed in bone b, rotated by the bone's global rotation, against the
measured axis) have ∂d/∂θ_k = a_k × d; the temporal and limit rows are per
parameter.  Terms are robust (Geman–McClure ρ(s) = s²/(1+s²) of the residual in units of its scale,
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

from common.kernels.depth_image import depth_normal
from common.kernels.descent import limit_value
from common.kernels.posing import pose_matrices, skin_vertex
from common.kernels.qmath import qrot

# One depth frame: mask bool[H,W] the person (with what touches it); z f8[H,W]
# its depth in metres (0 = no measurement); normals f8[H,W,3] the surface
# normals, computed at a pixel when first read (normal_seen int64[H,W] holds
# the frame stamp each was computed for; frame this frame's; normal_step,
# normal_jump their neighbourhood, common.kernels.depth_image.depth_normal);
# near_v/near_u int32[H,W] the nearest person pixel, inside box int64[4] =
# v0 v1 u0 u1 only; samples f8[S,3] the data points pulled onto the model;
# fx fy cx cy the intrinsics.
Image = namedtuple("Image", "mask z normals normal_seen frame near_v near_u box samples "
                            "fx fy cx cy normal_step normal_jump")

# Term weights and scales (floats; common.tracker.dense.DenseWeights documents each).
Terms = namedtuple("Terms", "model sigma_model gate_model silhouette sigma_sil data sigma_data "
                            "gate_data hidden sigma_hidden gate_hidden orient sigma_orient "
                            "temporal sigma_rot sigma_trans limits limit_margin visible_tol "
                            "data_reach")

# The body's constant data: rest normals f8[V,3]; the vertices whose model -> data
# rows are evaluated, subset int32[M] (spread over the mesh); per vertex its top
# joint int32[V] (the deepest joint above all its skinning joints) and whether it
# is rigid bool[V] (skinned to that joint alone); per joint its DOFs
# (dof_start int32[J+1], dofs int32[P]; the root's translations first) and
# is_trans bool[P].
Surface = namedtuple("Surface", "normals0 subset top rigid dof_start dofs is_trans")

# Scratch of one solve (common.tracker.dense.new_work sizes it).
# The row log (row_vertex int32[R], row_g f8[R,3], row_rw f8[R,2] value and
# weight, n_rows int64[1]) holds the build's data rows (R: three per vertex of
# the subset, the most a build makes: a seen vertex two silhouette rows and one
# merged data -> model row, a hidden one the hidden pull's three).  The hidden
# pull's scratch: hidden_list int32[M] this build's hidden vertices sorted by
# height (hidden_height f8[M] their heights), and per
# vertex the pull's summed weight hid_w f8[V] and weighted offset hid_r f8[V,3]
# (zero between builds, as acc_w and acc_r of the data rows).
Work = namedtuple("Work", "pos rot axes mats verts normals facing visible zbuf zid "
                          "acc_w acc_r merged jac touched stamp twist omega_row "
                          "omega joint_mark joint_list blocks block_b cross row_vertex row_g row_rw "
                          "n_rows h b h_try b_try terms terms_try hidden_list hidden_height hid_w "
                          "hid_r")

# The data -> model search's largest window, in z-buffer cells either side: nearer the
# camera than where the reach spans it (0.7 m for 4 cm at 320x240) the reach shrinks,
# so a sample's search stays bounded.
MAX_WINDOW = 8

# Indices of the per-term energies in Work.terms.
E_MODEL, E_SIL, E_DATA, E_ORIENT, E_TEMPORAL, E_LIMITS, E_HIDDEN = range(7)
N_TERMS = 7


@nb.njit(cache=True, inline="always")
def _rho(s2):
    """Geman–McClure of a squared scaled residual, and its reweighting factor."""
    d = 1.0 + s2
    return s2 / d, 1.0 / (d * d)


@nb.njit(cache=True)
def pose_surface(rig, surface, params, work):
    """Pose ``params``: joints, DOF axes, skinning matrices, and the subset's vertices
    and normals (rest normals through the blended linear part, renormalised)."""
    pose_matrices(rig, params, work.pos, work.rot, work.axes, work.mats)
    verts, w_idx, w_val, mats, n0 = rig.verts, rig.w_idx, rig.w_val, work.mats, surface.normals0
    for i in surface.subset:
        work.verts[i, 0], work.verts[i, 1], work.verts[i, 2] = skin_vertex(verts, w_idx, w_val,
                                                                           mats, i)
        a, b, c = n0[i, 0], n0[i, 1], n0[i, 2]
        nx = ny = nz = 0.0
        for k in range(w_idx.shape[1]):
            w = w_val[i, k]
            if w == 0.0:
                continue
            j = w_idx[i, k]
            nx += w * (mats[j, 0, 0] * a + mats[j, 0, 1] * b + mats[j, 0, 2] * c)
            ny += w * (mats[j, 1, 0] * a + mats[j, 1, 1] * b + mats[j, 1, 2] * c)
            nz += w * (mats[j, 2, 0] * a + mats[j, 2, 1] * b + mats[j, 2, 2] * c)
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if norm > 0.0:
            nx, ny, nz = nx / norm, ny / norm, nz / norm
        work.normals[i, 0], work.normals[i, 1], work.normals[i, 2] = nx, ny, nz


@nb.njit(cache=True)
def splat_visibility(subset, verts, normals, fx, fy, cx, cy, tol, zbuf, zid, facing, visible):
    """Which vertices of ``subset`` the camera sees in the current pose.

    A vertex faces the camera when its normal points against its viewing
    ray; the facing vertices are splatted into zbuf f8[h,w] (a z-buffer at
    1/s of the image, s = the image width over w) and a facing vertex is
    visible when it projects into the image (off it the data say nothing) and
    the buffer at its cell is not nearer than it by more than ``tol``.
    Returns how many are visible.
    """
    h, w = zbuf.shape
    zbuf[:] = np.inf
    zid[:] = -1
    for i in subset:
        x, y, z = verts[i, 0], verts[i, 1], verts[i, 2]
        f = z > 0.0 and normals[i, 0] * x + normals[i, 1] * y + normals[i, 2] * z < 0.0
        facing[i] = f
        if f:
            u, v = _cell(x, y, z, fx, fy, cx, cy, zbuf.shape)
            if u >= 0 and z < zbuf[v, u]:
                zbuf[v, u] = z
                zid[v, u] = i
    count = 0
    for i in subset:
        seen = False
        if facing[i]:
            u, v = _cell(verts[i, 0], verts[i, 1], verts[i, 2], fx, fy, cx, cy, zbuf.shape)
            seen = u >= 0 and verts[i, 2] <= zbuf[v, u] + tol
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


@nb.njit(cache=True)
def twists(rig, surface, work):
    """Per DOF its twist (a, p × a) (a rotation about axis a through p) or (0, dir)
    (a translation), so a row's Jacobian entry is twist · (v × g, g)."""
    tw = work.twist
    for j in range(rig.parents.shape[0]):
        px, py, pz = work.pos[j, 0], work.pos[j, 1], work.pos[j, 2]
        for s in range(surface.dof_start[j], surface.dof_start[j + 1]):
            c = surface.dofs[s]
            ax, ay, az = work.axes[c, 0], work.axes[c, 1], work.axes[c, 2]
            if surface.is_trans[c]:
                tw[c, 0] = tw[c, 1] = tw[c, 2] = 0.0
                tw[c, 3], tw[c, 4], tw[c, 5] = ax, ay, az
            else:
                tw[c, 0], tw[c, 1], tw[c, 2] = ax, ay, az
                tw[c, 3] = py * az - pz * ay
                tw[c, 4] = pz * ax - px * az
                tw[c, 5] = px * ay - py * ax


@nb.njit(cache=True, inline="always")
def _dot6(tw, c, o):
    return (tw[c, 0] * o[0] + tw[c, 1] * o[1] + tw[c, 2] * o[2] + tw[c, 3] * o[3]
            + tw[c, 4] * o[4] + tw[c, 5] * o[5])


@nb.njit(cache=True)
def add_row(row_vertex, row_g, row_rw, n_rows, i, g0, g1, g2, r, weight):
    """Log one row r = g · v_i - c (value r, weight w); :func:`rows_into_equations`
    adds the build's rows to the normal equations in one pass.  The term loops
    call this with the log's arrays, never the Work tuple: handing a tuple of
    arrays to a function costs a reference count per array, several times a
    row's arithmetic."""
    n = n_rows[0]
    if n < row_vertex.shape[0]:   # always, as new_work sizes the log; never past it
        row_vertex[n] = i
        row_g[n, 0], row_g[n, 1], row_g[n, 2] = g0, g1, g2
        row_rw[n, 0], row_rw[n, 1] = r, weight
        n_rows[0] = n + 1


@nb.njit(cache=True)
def rows_into_equations(rig, surface, work, h, b):
    """The logged rows into the normal equations.

    With ω = (v × g, g) every DOF of a joint at or above the vertex's top
    joint (the deepest joint above all its skinning joints) has the entry
    twist · ω; those rows' share of JᵀWJ is twistᵀ (w ω ωᵀ) twist, summed per
    top joint here and spread over the DOFs once per build
    (:func:`_spread_blocks`).  The DOFs of joints below the top (a blended
    vertex's deeper skinning joints) carry only part of the vertex: their
    entries and their products among themselves are added explicitly, their
    products with the DOFs above as w J_k ω per top joint (spread alike).
    """
    verts, top_of, rigid = work.verts, surface.top, surface.rigid
    blocks, block_b, o = work.blocks, work.block_b, work.omega_row
    row_vertex, row_g, row_rw = work.row_vertex, work.row_g, work.row_rw
    rest, w_idx, w_val, parents, mats = rig.verts, rig.w_idx, rig.w_val, rig.parents, work.mats
    dof_start, dofs, tw = surface.dof_start, surface.dofs, work.twist
    omega, mark, plist = work.omega, work.joint_mark, work.joint_list
    jac, touched, cross = work.jac, work.touched, work.cross
    for n in range(work.n_rows[0]):
        i = row_vertex[n]
        g0, g1, g2 = row_g[n, 0], row_g[n, 1], row_g[n, 2]
        r, weight = row_rw[n, 0], row_rw[n, 1]
        x, y, z = verts[i, 0], verts[i, 1], verts[i, 2]
        o[0], o[1], o[2] = y * g2 - z * g1, z * g0 - x * g2, x * g1 - y * g0
        o[3], o[4], o[5] = g0, g1, g2
        top = top_of[i]
        for a in range(6):
            wa = weight * o[a]
            block_b[top, a] += wa * r
            for c in range(6):
                blocks[top, a, c] += wa * o[c]
        if not rigid[i]:
            work.stamp[0] += 1
            _partial_rows(rest, w_idx, w_val, parents, mats, dof_start, dofs, tw, omega, mark,
                          plist, jac, touched, o, cross, work.stamp[0], i, top, g0, g1, g2, r,
                          weight, h, b)


@nb.njit(cache=True, inline="always")
def _partial_rows(rest, w_idx, w_val, parents, mats, dof_start, dofs, tw, omega, mark, plist,
                  jac, touched, o, cross, stamp, i, top, g0, g1, g2, r, weight, h, b):
    """The entries of a blended vertex's DOFs below its top joint (see
    rows_into_equations); ``stamp`` marks the joints this row has met."""
    x, y, z = rest[i, 0], rest[i, 1], rest[i, 2]
    n_joints = 0
    for k in range(w_idx.shape[1]):
        w = w_val[i, k]
        m = w_idx[i, k]
        if w == 0.0 or m == top:
            continue
        ux = mats[m, 0, 0] * x + mats[m, 0, 1] * y + mats[m, 0, 2] * z + mats[m, 0, 3]
        uy = mats[m, 1, 0] * x + mats[m, 1, 1] * y + mats[m, 1, 2] * z + mats[m, 1, 3]
        uz = mats[m, 2, 0] * x + mats[m, 2, 1] * y + mats[m, 2, 2] * z + mats[m, 2, 3]
        a = m
        while a != top:
            if mark[a] != stamp:
                mark[a] = stamp
                for e in range(6):
                    omega[a, e] = 0.0
                plist[n_joints] = a
                n_joints += 1
            omega[a, 0] += w * (uy * g2 - uz * g1)
            omega[a, 1] += w * (uz * g0 - ux * g2)
            omega[a, 2] += w * (ux * g1 - uy * g0)
            omega[a, 3] += w * g0
            omega[a, 4] += w * g1
            omega[a, 5] += w * g2
            a = parents[a]
    n = 0
    for p in range(n_joints):
        a = plist[p]
        for s in range(dof_start[a], dof_start[a + 1]):
            c = dofs[s]
            jac[c] = (tw[c, 0] * omega[a, 0] + tw[c, 1] * omega[a, 1] + tw[c, 2] * omega[a, 2]
                      + tw[c, 3] * omega[a, 3] + tw[c, 4] * omega[a, 4] + tw[c, 5] * omega[a, 5])
            touched[n] = c
            n += 1
    for p in range(n):
        k = touched[p]
        wk = weight * jac[k]
        b[k] += wk * r
        for q in range(p, n):
            c = touched[q]
            h[k, c] += wk * jac[c]
        # With every DOF l at or above the top joint: w J_k (twist_l · ω), summed as
        # w J_k ω per top joint and spread once per build (_spread_blocks).
        for e in range(6):
            cross[k, top, e] += wk * o[e]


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
def _spread_blocks(rig, surface, work, h, b):
    """The per-top-joint sums of the rows' w ω ωᵀ (and w r ω) summed over subtrees,
    then H_kl += twist_kᵀ S_j twist_l for DOF l of joint j and DOF k of j or above;
    likewise the blended rows' w J_k ω of their deeper DOFs k: H_kl += twist_l · C_kj."""
    blocks, block_b, tw = work.blocks, work.block_b, work.twist
    for j in range(rig.parents.shape[0] - 1, 0, -1):
        p = rig.parents[j]
        for a in range(6):
            block_b[p, a] += block_b[j, a]
            for c in range(6):
                blocks[p, a, c] += blocks[j, a, c]
    cross = work.cross
    n_dofs = cross.shape[0]
    for j in range(rig.parents.shape[0] - 1, 0, -1):
        p = rig.parents[j]
        for k in range(n_dofs):
            for e in range(6):
                cross[k, p, e] += cross[k, j, e]
    s_tw = np.empty(6)
    for j in range(rig.parents.shape[0]):
        for sl in range(surface.dof_start[j], surface.dof_start[j + 1]):
            l = surface.dofs[sl]
            for k in range(n_dofs):
                h[k, l] += (tw[l, 0] * cross[k, j, 0] + tw[l, 1] * cross[k, j, 1]
                            + tw[l, 2] * cross[k, j, 2] + tw[l, 3] * cross[k, j, 3]
                            + tw[l, 4] * cross[k, j, 4] + tw[l, 5] * cross[k, j, 5])
            b[l] += (tw[l, 0] * block_b[j, 0] + tw[l, 1] * block_b[j, 1] + tw[l, 2] * block_b[j, 2]
                     + tw[l, 3] * block_b[j, 3] + tw[l, 4] * block_b[j, 4]
                     + tw[l, 5] * block_b[j, 5])
            for a in range(6):
                s_tw[a] = 0.0
                for c in range(6):
                    s_tw[a] += blocks[j, a, c] * tw[l, c]
            i = j
            while i >= 0:
                stop = sl + 1 if i == j else surface.dof_start[i + 1]
                for sk in range(surface.dof_start[i], stop):
                    k = surface.dofs[sk]
                    h[k, l] += _dot6(tw, k, s_tw)
                i = rig.parents[i]


@nb.njit(cache=True)
def build(rig, surface, image, orient, prior, has_prior, lo, hi, wrap, terms, params, work,
          h, b, energies, rows=True):
    """Associate in pose ``params`` and build the normal equations there.

    Fills h f8[P,P] = JᵀWJ, b f8[P] = JᵀWr (W: each row's weight with its
    Geman–McClure reweighting) and energies f8[N_TERMS]; returns the total
    energy.  orient: :data:`common.kernels.energy.Orient` (weights: the
    relative weight of each axis, 0 = off); prior f8[P] the velocity-
    predicted pose the temporal term pulls towards (when ``has_prior``);
    lo/hi/wrap the parameter limits.  Without ``rows`` only the energies are
    right (h, b and the row log are left partial): the solve's last trial
    needs no equations.
    """
    pose_surface(rig, surface, params, work)
    twists(rig, surface, work)
    h[:] = 0.0
    b[:] = 0.0
    energies[:] = 0.0
    work.blocks[:] = 0.0
    work.block_b[:] = 0.0
    work.cross[:] = 0.0
    work.n_rows[0] = 0
    splat_visibility(surface.subset, work.verts, work.normals, image.fx, image.fy, image.cx,
                     image.cy, terms.visible_tol, work.zbuf, work.zid, work.facing, work.visible)
    _model_terms(surface, image, terms, work, energies, rows)
    _data_term(image, terms, surface.subset, work, energies, rows)
    if orient.joints.shape[0] > 0 and terms.orient > 0.0:
        energies[E_ORIENT] = _orient_term(rig, orient, terms, work, h, b)
    if rows:
        rows_into_equations(rig, surface, work, h, b)
        _spread_blocks(rig, surface, work, h, b)
    _prior_terms(params, prior, has_prior, lo, hi, wrap, terms, h, b, energies)
    _symmetrise(h)
    return energies.sum()


@nb.njit(cache=True)
def _model_terms(surface, image, terms, work, energies, rows):
    """Model -> data: each visible vertex of the subset against the observed surface
    at its pixel (point-to-plane, gated in depth), or, where the camera measured
    the background behind it, towards the nearest person pixel's ray
    (silhouette).  A pixel without a measurement or with something nearer is no
    evidence either way."""
    hh, ww = image.mask.shape
    verts, visible, subset = work.verts, work.visible, surface.subset
    mask, zimg, normals, seen = image.mask, image.z, image.normals, image.normal_seen
    frame, step, jump = image.frame, image.normal_step, image.normal_jump
    box, near_v, near_u = image.box, image.near_v, image.near_u
    log = work.row_vertex, work.row_g, work.row_rw, work.n_rows
    n_vis = 0
    for s in range(subset.shape[0]):
        n_vis += visible[subset[s]]
    if n_vis == 0:
        return
    w_model = terms.model / (n_vis * terms.sigma_model ** 2)
    w_sil = terms.silhouette / (n_vis * terms.sigma_sil ** 2)
    e_model = 0.0
    e_sil = 0.0
    fx, fy, cx, cy = image.fx, image.fy, image.cx, image.cy
    for s in range(subset.shape[0]):
        i = subset[s]
        if not visible[i]:
            continue
        x, y, z = verts[i, 0], verts[i, 1], verts[i, 2]
        u = int(math.floor(cx - fx * x / z + 0.5))
        v = int(math.floor(cy - fy * y / z + 0.5))
        inside = 0 <= u < ww and 0 <= v < hh
        if inside and mask[v, u]:
            pz = zimg[v, u]
            if abs(z - pz) > terms.gate_model:
                e_model += 1.0   # an occluder, or a part the data do not show here
                continue
            px, py = -(u - cx) / fx * pz, -(v - cy) / fy * pz
            if seen[v, u] != frame:
                normals[v, u, 0], normals[v, u, 1], normals[v, u, 2] = depth_normal(
                    zimg, mask, fx, fy, cx, cy, v, u, step, jump)
                seen[v, u] = frame
            g0, g1, g2 = normals[v, u, 0], normals[v, u, 1], normals[v, u, 2]
            r = g0 * (x - px) + g1 * (y - py) + g2 * (z - pz)
            rho, rw = _rho(r * r / terms.sigma_model ** 2)
            e_model += rho
            if rows:
                add_row(*log, i, g0, g1, g2, r, w_model * rw)
            continue
        if not inside:
            continue
        measured = zimg[v, u]
        if measured == 0.0 or measured < z - terms.gate_model:
            continue   # no measurement (shadow, dropout) or something nearer: no evidence
        if box[1] <= box[0]:
            continue
        bv = min(max(v, box[0]), box[1] - 1)
        bu = min(max(u, box[2]), box[3] - 1)
        nv = near_v[bv, bu]
        nu = near_u[bv, bu]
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
        if rows:
            add_row(*log, i, 1.0, 0.0, gu, ru, w_sil * rw)
            add_row(*log, i, 0.0, 1.0, gv, rv, w_sil * rw)
    energies[E_MODEL] = terms.model * e_model / n_vis
    energies[E_SIL] = terms.silhouette * e_sil / n_vis


@nb.njit(cache=True)
def _data_term(image, terms, subset, work, energies, rows):
    """Data -> model: each sample to the nearest seen vertex among the front-most
    splats around its pixel (a projective search, no spatial index), point-to-plane
    on the model's normal there, gated by the distance.  A sample no seen vertex
    explains pulls the nearest hidden vertex (facing the camera, behind another
    part of the model) towards it, point-to-point (:func:`_hidden_pull`)."""
    n_samples = image.samples.shape[0]
    if n_samples == 0 or terms.data == 0.0:
        return
    weight = terms.data / (n_samples * terms.sigma_data ** 2)
    verts, visible = work.verts, work.visible
    e = 0.0
    e_hidden = 0.0
    gate2 = terms.gate_data ** 2
    samples, normals = image.samples, work.normals
    acc_w, acc_r, merged = work.acc_w, work.acc_r, work.merged
    log = work.row_vertex, work.row_g, work.row_rw, work.n_rows
    n_hidden = _hidden_vertices(subset, work.facing, visible, verts, work.hidden_list,
                                work.hidden_height) if terms.hidden > 0.0 else 0
    w_hidden = terms.hidden / (n_samples * terms.sigma_hidden ** 2)
    n_merged = 0
    n_pulled = 0
    q = np.empty(3)
    for s in range(n_samples):
        q[0], q[1], q[2] = samples[s, 0], samples[s, 1], samples[s, 2]
        i = _nearest_in_window(work.zid, work.visible, verts, q, image.fx, image.fy, image.cx,
                               image.cy, terms.data_reach)
        dx = dy = dz = np.inf
        if i >= 0:
            dx, dy, dz = verts[i, 0] - q[0], verts[i, 1] - q[1], verts[i, 2] - q[2]
        if dx * dx + dy * dy + dz * dz > gate2:   # unexplained: the outlier's price
            e += 1.0
            if terms.hidden > 0.0:
                e_hidden, n_pulled = _hidden_pull(q, verts, work.hidden_list,
                                                  work.hidden_height, n_hidden, terms,
                                                  w_hidden, rows, work.hid_w, work.hid_r,
                                                  merged, n_merged + n_pulled, e_hidden,
                                                  n_pulled)
            continue
        r = normals[i, 0] * dx + normals[i, 1] * dy + normals[i, 2] * dz
        rho, rw = _rho(r * r / terms.sigma_data ** 2)
        e += rho
        if not rows:
            continue
        # Rows of one vertex share g (its normal): Σ w_s J r_s = J Σ w_s r_s and
        # Σ w_s J Jᵀ = (Σ w_s) J Jᵀ, so they enter as one row.
        if acc_w[i] == 0.0:
            merged[n_merged + n_pulled] = i
            n_merged += 1
        acc_w[i] += weight * rw
        acc_r[i] += weight * rw * r
    for k in range(n_merged + n_pulled):
        i = merged[k]
        if acc_w[i] > 0.0:
            add_row(*log, i, normals[i, 0], normals[i, 1], normals[i, 2], acc_r[i] / acc_w[i],
                    acc_w[i])
            acc_w[i] = 0.0
            acc_r[i] = 0.0
        if work.hid_w[i] > 0.0:   # point-to-point: one row per axis
            w = work.hid_w[i]
            add_row(*log, i, 1.0, 0.0, 0.0, work.hid_r[i, 0] / w, w)
            add_row(*log, i, 0.0, 1.0, 0.0, work.hid_r[i, 1] / w, w)
            add_row(*log, i, 0.0, 0.0, 1.0, work.hid_r[i, 2] / w, w)
            work.hid_w[i] = 0.0
            work.hid_r[i, 0] = work.hid_r[i, 1] = work.hid_r[i, 2] = 0.0
    energies[E_DATA] = terms.data * e / n_samples
    energies[E_HIDDEN] = terms.hidden * e_hidden / n_samples


@nb.njit(cache=True)
def _hidden_vertices(subset, facing, visible, verts, out, height):
    """The subset's vertices that face the camera but are hidden, into out sorted by
    height (verts[:, 1], into ``height``); their count."""
    n = 0
    for s in range(subset.shape[0]):
        i = subset[s]
        if facing[i] and not visible[i]:
            out[n] = i
            n += 1
    order = np.argsort(verts[out[:n], 1])
    out[:n] = out[:n][order]
    for k in range(n):
        height[k] = verts[out[k], 1]
    return n


@nb.njit(cache=True, inline="always")
def _hidden_pull(q, verts, hidden, height, n_hidden, terms, weight, rows, hid_w, hid_r, merged,
                 n_listed, e, n_pulled):
    """One unexplained sample q: ρ(|v - q|/σ_hidden) of the nearest hidden vertex v
    within gate_hidden (1 without one), its rows summed per vertex in hid_w/hid_r
    (the vertex listed in merged[n_listed] when new).  Returns (e, n_pulled).

    The search walks out from q's height through the hidden vertices sorted by
    height and stops on each side once the height difference alone exceeds the best."""
    best = -1
    best_d = terms.gate_hidden ** 2
    start = np.searchsorted(height[:n_hidden], q[1])
    for step in (-1, 1):
        k = start - 1 if step < 0 else start
        while 0 <= k < n_hidden and (height[k] - q[1]) ** 2 <= best_d:
            i = hidden[k]
            d = (verts[i, 0] - q[0]) ** 2 + (verts[i, 1] - q[1]) ** 2 + (verts[i, 2] - q[2]) ** 2
            if d <= best_d:
                best, best_d = i, d
            k += step
    if best < 0:
        return e + 1.0, n_pulled
    rho, rw = _rho(best_d / terms.sigma_hidden ** 2)
    if rows:
        if hid_w[best] == 0.0:
            merged[n_listed] = best
            n_pulled += 1
        w = weight * rw
        hid_w[best] += w
        hid_r[best, 0] += w * (verts[best, 0] - q[0])
        hid_r[best, 1] += w * (verts[best, 1] - q[1])
        hid_r[best, 2] += w * (verts[best, 2] - q[2])
    return e + rho, n_pulled


@nb.njit(cache=True, inline="always")
def _nearest_in_window(zid, visible, verts, q, fx, fy, cx, cy, reach):
    """The seen vertex nearest to q among the front-most splats of the z-buffer cells
    within ``reach`` metres of q's own (at q's depth: round(reach / cell) cells, 1 to
    MAX_WINDOW); -1 if there is none.

    Rings of growing radius; a vertex in ring r lies at least (r - 1) cells
    (at q's depth) beside q, so the search stops once that exceeds the best.
    """
    u, v = _cell(q[0], q[1], q[2], fx, fy, cx, cy, zid.shape)
    if u < 0:
        return -1
    h, w = zid.shape
    cell_m = (2.0 * cx + 1.0) / w * q[2] / fx
    radius = min(max(int(round(reach / cell_m)), 1), MAX_WINDOW)
    best = -1
    best_d = np.inf
    for r in range(radius + 1):
        if best >= 0 and ((r - 1) * cell_m) ** 2 > best_d:
            break
        for vv in range(v - r, v + r + 1):
            if vv < 0 or vv >= h:
                continue
            edge = vv == v - r or vv == v + r
            step = 1 if edge else 2 * r
            for uu in range(u - r, u + r + 1, max(step, 1)):
                if uu < 0 or uu >= w:
                    continue
                k = zid[vv, uu]
                if k >= 0 and visible[k]:
                    d = (verts[k, 0] - q[0]) ** 2 + (verts[k, 1] - q[1]) ** 2 \
                        + (verts[k, 2] - q[2]) ** 2
                    if d < best_d:
                        best, best_d = k, d
    return best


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


@nb.njit(cache=True, nogil=True)   # another thread may solve another start meanwhile
def solve(rig, surface, image, orient, prior, has_prior, lo, hi, wrap, terms, x, active,
          n_iter, damping0, tol, work, history):
    """Levenberg–Marquardt from x f8[P] (in/out) over the DOFs ``active`` int32[A].

    Every iteration associates again in the trial pose and builds its normal
    equations there; a trial with lower energy is kept and the damping cut,
    otherwise the damping grows and the step is taken again from the kept
    pose's equations; a kept step that lowers the energy by less than ``tol`` of
    it ends the solve.  The last iteration's trial is only scored: no step
    follows it.  history f8[n_iter+1]: the kept energy per iteration.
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
                trial[c] = limit_value(x[c] + step[c], lo[c], hi[c], wrap[c])
            e = build(rig, surface, image, orient, prior, has_prior, lo, hi, wrap, terms, trial,
                      work, work.h_try, work.b_try, work.terms_try, it < n_iter - 1)
            if e < energy:
                converged = energy - e < tol * energy
                energy = e
                x[:] = trial
                work.h[:] = work.h_try
                work.b[:] = work.b_try
                work.terms[:] = work.terms_try
                damping = max(damping * 0.3, 1e-4)
                if converged:
                    history[it + 1:] = energy
                    break
            else:
                damping *= 4.0
        else:
            damping *= 4.0
        history[it + 1] = energy
    return energy
