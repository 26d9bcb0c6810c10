"""Person segmentation kernels: background test, plane hypotheses, largest component.

A pixel (row v, column u) with depth z has the camera-space point
z·(rx[u], ry[v], 1) (DESIGN §3).  A plane is (nx, ny, nz, d) with
n·p + d = 0, |n| = 1 and d > 0 (the camera on the positive side); along a
pixel's ray r it lies at depth -d / (n·r) when n·r < 0.

Tolerances are depth residuals, tol(z) = tol_a + tol_b·z², because a depth
camera's error is along the ray and grows with z² (disparity quantisation).

References: ``tests/test_segmentation.py`` (numpy / scipy).
"""
import numba as nb
import numpy as np

@nb.njit(cache=True)
def foreground(depth, scale, bg, tol_a, tol_b, z_min, z_max, z_out, fg_out):
    """Depth in metres of pixels clearly in front of the background, 0 elsewhere.

    depth uint16[H,W] (0 = no measurement), bg f8[H,W] background depth
    (inf = none) -> z_out f8[H,W], fg_out int32[H·W] the flat indices of the
    foreground pixels (row-major).  The image border is never foreground, so
    neighbour lookups need no bounds checks.  Returns (n_fg, n_on,
    n_behind): n_on / n_behind count valid pixels within tol of the
    background / more than tol behind it, for checking the cached
    background cheaply.
    """
    h, w = depth.shape
    n_fg = 0
    n_on = 0
    n_behind = 0
    for v in range(h):
        inner_row = 0 < v < h - 1
        for u in range(w):
            z_out[v, u] = 0.0
            d = depth[v, u]
            if d == 0:
                continue
            z = d * scale
            if z < z_min or z > z_max:
                continue
            b = bg[v, u]
            tol = tol_a + tol_b * z * z
            if z < b - tol:
                if inner_row and 0 < u < w - 1:
                    z_out[v, u] = z
                    fg_out[n_fg] = v * w + u
                    n_fg += 1
            elif z <= b + tol:
                n_on += 1
            else:
                n_behind += 1
    return n_fg, n_on, n_behind


@nb.njit(cache=True)
def plane_hypotheses(z, rx, ry, triples, tol_a, tol_b, planes_out, counts_out):
    """Planes through point triples and their inlier counts (RANSAC scoring).

    z, rx, ry f8[n]: points z·(rx, ry, 1); triples int32[K,3] indices into
    them -> planes_out f8[K,4] (normalised, d > 0), counts_out int64[K]:
    points within tol(z) in depth of the plane.  Degenerate triples (collinear,
    or a plane through the camera) get count -1.
    """
    for k in range(triples.shape[0]):
        i0, i1, i2 = triples[k, 0], triples[k, 1], triples[k, 2]
        p0x, p0y, p0z = z[i0] * rx[i0], z[i0] * ry[i0], z[i0]
        ax, ay, az = z[i1] * rx[i1] - p0x, z[i1] * ry[i1] - p0y, z[i1] - p0z
        bx, by, bz = z[i2] * rx[i2] - p0x, z[i2] * ry[i2] - p0y, z[i2] - p0z
        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        counts_out[k] = -1
        if norm < 1e-12:
            continue
        nx, ny, nz = nx / norm, ny / norm, nz / norm
        d = -(nx * p0x + ny * p0y + nz * p0z)
        if abs(d) < 1e-6:
            continue
        if d < 0.0:
            nx, ny, nz, d = -nx, -ny, -nz, -d
        planes_out[k, 0], planes_out[k, 1], planes_out[k, 2], planes_out[k, 3] = nx, ny, nz, d
        count = 0
        for i in range(z.shape[0]):
            s = nx * rx[i] + ny * ry[i] + nz
            if s >= 0.0:
                continue
            zi = z[i]
            if abs(zi + d / s) < tol_a + tol_b * zi * zi:
                count += 1
        counts_out[k] = count


@nb.njit(cache=True)
def attached_component(z, w, fg, person, visited, members):
    """The pixels person int32[m] and every foreground pixel 8-connected to them,
    whatever the depth step: members int32[>= n] gets them (person first);
    returns n.  z, fg, visited as for :func:`largest_component`.
    """
    for p in fg:
        visited[p] = False
    offsets = (-w - 1, -w, -w + 1, -1, 1, w - 1, w, w + 1)
    end = 0
    for p in person:
        visited[p] = True
        members[end] = p
        end += 1
    head = 0
    while head < end:
        p = members[head]
        head += 1
        for off in offsets:
            q = p + off
            if z[q] > 0.0 and not visited[q]:
                visited[q] = True
                members[end] = q
                end += 1
    return end


@nb.njit(cache=True)
def largest_component(z, w, fg, max_jump, members, visited):
    """Largest 8-connected component of foreground pixels, neighbours joined when |Δz| < max_jump.

    z f8[H·W] flat depth, 0 = background, with a background border (as
    ``foreground`` leaves it); fg int32[n] the foreground pixels in
    row-major order; scratch members int32[n], visited bool[H·W] (only its
    foreground entries are read, and cleared here).  Every component's
    pixels are stored one after the other in ``members``; returns (start,
    size) of the largest one's run ((0, 0) when there is none); ties go to
    the component found first in row-major order.
    """
    for p in fg:
        visited[p] = False
    offsets = (-w - 1, -w, -w + 1, -1, 1, w - 1, w, w + 1)
    best_start, best_size, end = 0, 0, 0
    for seed in fg:
        if visited[seed]:
            continue
        # Breadth-first: the queue itself is the component's member list.
        start = end
        visited[seed] = True
        members[end] = seed
        end += 1
        head = start
        while head < end:
            p = members[head]
            head += 1
            zp = z[p]
            for off in offsets:
                q = p + off
                zq = z[q]
                if zq > 0.0 and not visited[q] and abs(zq - zp) < max_jump:
                    visited[q] = True
                    members[end] = q
                    end += 1
        if end - start > best_size:
            best_start, best_size = start, end - start
    return best_start, best_size


@nb.njit(cache=True)
def gather_component(z, members, rx, ry, mask_out, points_out, pixels_out):
    """Mask, camera-space points and flat pixel indices (row-major) of one component.

    members int32[size] its pixels in any order -> mask_out bool[H,W]
    (cleared here), points_out f8[size,3], pixels_out int32[size].  Returns
    the sum of the points (for the centroid).
    """
    h, w = z.shape
    mask_out[:, :] = False
    total = np.zeros(3)
    if members.shape[0] == 0:
        return total
    v0, v1, u0, u1 = h, 0, w, 0
    for p in members:
        v, u = divmod(p, w)
        mask_out[v, u] = True
        v0, v1, u0, u1 = min(v0, v), max(v1, v), min(u0, u), max(u1, u)
    # Re-read in row-major order within the bounding box.
    n = 0
    for v in range(v0, v1 + 1):
        for u in range(u0, u1 + 1):
            if not mask_out[v, u]:
                continue
            zz = z[v, u]
            points_out[n, 0] = zz * rx[u]
            points_out[n, 1] = zz * ry[v]
            points_out[n, 2] = zz
            pixels_out[n] = v * w + u
            total[0] += points_out[n, 0]
            total[1] += points_out[n, 1]
            total[2] += zz
            n += 1
    return total
