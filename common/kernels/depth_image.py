"""What the dense generative stage reads of a depth image: the surface normal
at a pixel and the nearest person pixel of every pixel (numba).

References: numpy central differences (normals) and
``scipy.ndimage.distance_transform_edt`` (feature transform), in
tests/test_dense.py.
"""
import math

import numba as nb
import numpy as np


@nb.njit(cache=True)
def depth_normal(z, mask, fx, fy, cx, cy, v, u, step, max_jump):
    """Unit surface normal (x, y, z) of the person's pixel (v, u), facing the camera.

    z f8[H,W] the depth in metres (0 = no measurement), mask bool[H,W] the
    person, fx fy cx cy the intrinsics (a pixel at depth d is
    d·(-(u-cx)/fx, -(v-cy)/fy, 1)).  Tangents are differences to the
    neighbours ``step`` pixels away on both sides (one side where the other
    is off the person or more than ``max_jump`` metres away in depth: an
    occlusion edge, not the surface); a pixel with no tangent along a row or
    a column gets the direction towards the camera.  Its cost is constant,
    so a caller asks only for the pixels it reads.
    """
    d = z[v, u]
    px, py, pz = _point(d, v, u, fx, fy, cx, cy)
    ok_u, ax, ay, az = _tangent(z, mask, fx, fy, cx, cy, v, u, 0, step, max_jump)
    ok_v, bx, by, bz = _tangent(z, mask, fx, fy, cx, cy, v, u, 1, step, max_jump)
    nx = ny = nz = 0.0
    if ok_u and ok_v:
        nx = ay * bz - az * by
        ny = az * bx - ax * bz
        nz = ax * by - ay * bx
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    if norm == 0.0:
        nx, ny, nz = -px, -py, -pz
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nx * px + ny * py + nz * pz > 0.0:
        norm = -norm
    return nx / norm, ny / norm, nz / norm


@nb.njit(cache=True, inline="always")
def _point(d, v, u, fx, fy, cx, cy):
    return -(u - cx) / fx * d, -(v - cy) / fy * d, d


@nb.njit(cache=True, inline="always")
def _on(z, mask, v, u, d, max_jump):
    h, w = mask.shape
    return 0 <= v < h and 0 <= u < w and mask[v, u] and abs(z[v, u] - d) <= max_jump


@nb.njit(cache=True, inline="always")
def _tangent(z, mask, fx, fy, cx, cy, v, u, axis, step, max_jump):
    """(ok, difference of the neighbours along ``axis``: 0 row, 1 column)."""
    d = z[v, u]
    du = step if axis == 0 else 0
    dv = step if axis == 1 else 0
    a_ok = _on(z, mask, v + dv, u + du, d, max_jump)
    b_ok = _on(z, mask, v - dv, u - du, d, max_jump)
    if not (a_ok or b_ok):
        return False, 0.0, 0.0, 0.0
    va, ua = (v + dv, u + du) if a_ok else (v, u)
    vb, ub = (v - dv, u - du) if b_ok else (v, u)
    ax, ay, az = _point(z[va, ua], va, ua, fx, fy, cx, cy)
    bx, by, bz = _point(z[vb, ub], vb, ub, fx, fy, cx, cy)
    return True, ax - bx, ay - by, az - bz


@nb.njit(cache=True)
def feature_transform(mask, box, near_v, near_u, col_v, scratch_v, scratch_z, scratch_f):
    """Nearest mask pixel (Euclidean) of every pixel of the window box int64[4]
    (rows v0..v1-1, columns u0..u1-1, holding every mask pixel): near_v, near_u
    int32[H,W] there (-1 when the mask is empty).  Mask pixels are their own
    nearest.

    Felzenszwalb & Huttenlocher's linear-time transform: per column the
    nearest mask row, then per row the lower envelope of the parabolas
    (u - u')² + (v - v*(u'))².  Scratch: col_v int32[H,W],
    scratch_v int32[max(H,W)], scratch_z f8[max(H,W)+1], scratch_f f8[max(H,W)].
    """
    v0, v1, u0, u1 = box[0], box[1], box[2], box[3]
    for u in range(u0, u1):
        last = -1
        for v in range(v0, v1):
            if mask[v, u]:
                last = v
            col_v[v, u] = last
        nxt = -1
        for v in range(v1 - 1, v0 - 1, -1):
            if mask[v, u]:
                nxt = v
            c = col_v[v, u]
            if nxt >= 0 and (c < 0 or nxt - v < v - c):
                col_v[v, u] = nxt
    f = scratch_f
    n = u1 - u0
    for v in range(v0, v1):
        for u in range(u0, u1):
            c = col_v[v, u]
            f[u - u0] = np.inf if c < 0 else float((v - c) * (v - c))
        k = _envelope(f, n, scratch_v, scratch_z)
        j = 0
        for q in range(n):
            if k < 0:
                near_v[v, u0 + q] = -1
                near_u[v, u0 + q] = -1
                continue
            while scratch_z[j + 1] < q:
                j += 1
            best = u0 + scratch_v[j]
            near_u[v, u0 + q] = best
            near_v[v, u0 + q] = col_v[v, best]


@nb.njit(cache=True, inline="always")
def _envelope(f, n, verts, z):
    """Lower envelope of the parabolas (q - p)² + f[p] over the finite f[p]: their
    apexes verts[0..k] with boundaries z[0..k+1].  Returns k (-1: none finite)."""
    k = -1
    for q in range(n):
        if f[q] == np.inf:
            continue
        if k < 0:
            k = 0
            verts[0] = q
            z[0] = -np.inf
            z[1] = np.inf
            continue
        while True:
            p = verts[k]
            s = ((f[q] + q * q) - (f[p] + p * p)) / (2.0 * (q - p))
            if s <= z[k]:
                k -= 1
                continue
            break
        k += 1
        verts[k] = q
        z[k] = s
        z[k + 1] = np.inf
    return k
