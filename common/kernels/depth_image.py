"""Per-frame images the dense generative stage reads: surface normals and the
nearest person pixel of every pixel (numba).

References: numpy central differences (normals) and
``scipy.ndimage.distance_transform_edt`` (feature transform), in
tests/test_dense.py.
"""
import math

import numba as nb
import numpy as np


@nb.njit(cache=True)
def depth_normals(points, mask, pixels, step, max_jump, out):
    """Unit surface normals of the person's points, facing the camera.

    points f8[H,W,3] camera-space points (any value outside ``mask``);
    mask bool[H,W] and its pixels int32[N] (flat indices).  Tangents are
    differences to the neighbours ``step`` pixels away on both sides (one
    side where the other is off the person or more than ``max_jump`` metres
    away in depth: an occlusion edge, not the surface); a pixel with no
    tangent along a row or a column gets the direction towards the camera.
    Writes out f8[H,W,3] at ``pixels`` only.
    """
    w = mask.shape[1]
    tu = np.empty(3)
    tv = np.empty(3)
    for k in range(pixels.shape[0]):
        v = pixels[k] // w
        u = pixels[k] - v * w
        ok_u = _tangent(points, mask, v, u, 0, step, max_jump, tu)
        ok_v = _tangent(points, mask, v, u, 1, step, max_jump, tv)
        px, py, pz = points[v, u, 0], points[v, u, 1], points[v, u, 2]
        nx = ny = nz = 0.0
        if ok_u and ok_v:
            nx = tu[1] * tv[2] - tu[2] * tv[1]
            ny = tu[2] * tv[0] - tu[0] * tv[2]
            nz = tu[0] * tv[1] - tu[1] * tv[0]
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if norm == 0.0:
            nx, ny, nz = -px, -py, -pz
            norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nx * px + ny * py + nz * pz > 0.0:
            norm = -norm
        out[v, u, 0] = nx / norm
        out[v, u, 1] = ny / norm
        out[v, u, 2] = nz / norm


@nb.njit(cache=True, inline="always")
def _on(points, mask, v, u, z, max_jump):
    h, w = mask.shape
    return 0 <= v < h and 0 <= u < w and mask[v, u] and abs(points[v, u, 2] - z) <= max_jump


@nb.njit(cache=True, inline="always")
def _tangent(points, mask, v, u, axis, step, max_jump, out):
    """Difference of the neighbours along ``axis`` (0: row, 1: column); False if none."""
    z = points[v, u, 2]
    du = step if axis == 0 else 0
    dv = step if axis == 1 else 0
    a_ok = _on(points, mask, v + dv, u + du, z, max_jump)
    b_ok = _on(points, mask, v - dv, u - du, z, max_jump)
    if not (a_ok or b_ok):
        return False
    va, ua = (v + dv, u + du) if a_ok else (v, u)
    vb, ub = (v - dv, u - du) if b_ok else (v, u)
    for k in range(3):
        out[k] = points[va, ua, k] - points[vb, ub, k]
    return True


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
