"""Geodesic extrema on a depth-pixel graph (Baak et al., ICCV 2011).

Graph: one vertex per segmented pixel on a grid of spacing ``step``; an edge
joins 8-neighbours on that grid whose 3-D distance is below ``max_edge``,
weighted by that distance.  Adjacency is a fixed-width table
``nbr[i, k]`` / ``wgt[i, k]`` (k < 8, -1 = no edge), so no Python objects
and no CSR building are needed.

Dijkstra uses an indexed 4-ary min-heap over flat arrays (``heap`` vertex
ids, ``hkey`` their keys in heap order, ``pos`` each vertex's slot or -1);
4-ary because it measured ~30 % faster than binary here (shallower pops).

``dijkstra_into`` lowers an array of exact shortest distances to include one
more zero-cost source and touches only the vertices whose distance
decreases: a vertex nearer to the new source than to every old one has its
whole shortest path from the new source nearer too, so the pass reaches it,
and it reaches nothing else.

References: ``scipy.sparse.csgraph.dijkstra`` in ``tests/test_geodesic.py``.
"""
import numba as nb
import numpy as np

_DV = np.array([-1, -1, -1, 0, 0, 1, 1, 1], dtype=np.int64)
_DU = np.array([-1, 0, 1, -1, 1, -1, 0, 1], dtype=np.int64)
_D = 4            # heap arity
_BLOCK = 64       # vertices per block of the farthest-vertex search


@nb.njit(cache=True)
def grid_rows(mask, step, rows):
    """Rows of the True pixels of mask bool[H,W] (numbered in row-major order) whose
    row and column are multiples of step.

    -> rows int32[N] (the first ones written, ascending); returns their count.
    Walks the image rather than dividing each pixel's flat index: no division
    per pixel, and it measured 5× faster on a 37 k-pixel person.
    """
    h, w = mask.shape
    n = 0
    i = 0
    for v in range(h):
        on_row = v % step == 0
        c = 0
        for u in range(w):
            if mask[v, u]:
                if on_row and c == 0:
                    rows[n] = i
                    n += 1
                i += 1
            c += 1
            if c == step:
                c = 0
    return n


@nb.njit(cache=True)
def build_grid_graph(vid, pixels, points, step, max_edge, nbr, wgt):
    """Edges between grid 8-neighbours closer than ``max_edge`` in 3-D.

    vid int32[H,W] vertex id per pixel (-1 = none), pixels int32[N] flat pixel
    of each vertex, points f8[N,3] -> nbr int32[N,8], wgt f8[N,8] (-1 / inf
    where there is no edge); slot k points along (_DV[k], _DU[k]).  Returns
    the number of undirected edges.
    """
    h, w = vid.shape
    limit = max_edge * max_edge
    nbr[:, :] = -1
    wgt[:, :] = np.inf
    n_edges = 0
    for i in range(pixels.shape[0]):
        v, u = pixels[i] // w, pixels[i] % w
        # Slots 0-3 point up or left; slot 7-k is the reverse of slot k, so
        # each edge is measured once and stored at both ends.
        for k in range(4):
            qv, qu = v + step * _DV[k], u + step * _DU[k]
            if qv < 0 or qu < 0 or qu >= w:
                continue
            j = vid[qv, qu]
            if j < 0:
                continue
            dx = points[j, 0] - points[i, 0]
            dy = points[j, 1] - points[i, 1]
            dz = points[j, 2] - points[i, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < limit:
                d = np.sqrt(d2)
                nbr[i, k] = j
                wgt[i, k] = d
                nbr[j, 7 - k] = i
                wgt[j, 7 - k] = d
                n_edges += 1
    return n_edges


@nb.njit(cache=True, inline="always")
def _sift_up(heap, hkey, pos, i, x, kx):
    """Place vertex x with key kx at slot i or above."""
    while i > 0:
        parent = (i - 1) // _D
        if hkey[parent] <= kx:
            break
        y = heap[parent]
        heap[i] = y
        hkey[i] = hkey[parent]
        pos[y] = i
        i = parent
    heap[i] = x
    hkey[i] = kx
    pos[x] = i


@nb.njit(cache=True, inline="always")
def _sift_down(heap, hkey, pos, i, n, x, kx):
    """Place vertex x with key kx at slot i or below in a heap of n entries."""
    while True:
        first = _D * i + 1
        if first >= n:
            break
        c, kc = first, hkey[first]
        for j in range(first + 1, min(first + _D, n)):
            if hkey[j] < kc:
                c, kc = j, hkey[j]
        if kc >= kx:
            break
        y = heap[c]
        heap[i] = y
        hkey[i] = kc
        pos[y] = i
        i = c
    heap[i] = x
    hkey[i] = kx
    pos[x] = i


@nb.njit(cache=True)
def dijkstra_into(nbr, wgt, dist, heap, hkey, pos, source, settled):
    """Add ``source`` (distance 0) to the sources that ``dist`` holds exact distances from.

    dist f8[N] (inf = unreached) is lowered in place.  Scratch: heap int32[N],
    hkey f8[N], pos int32[N] all -1 (left so).  Writes the vertices whose
    distance changed into ``settled`` int32[N] in the order they were
    settled; returns their count.
    """
    dist[source] = 0.0
    heap[0] = source
    hkey[0] = 0.0
    pos[source] = 0
    n = 1
    n_settled = 0
    while n > 0:
        u = heap[0]
        du = hkey[0]
        pos[u] = -1
        n -= 1
        if n > 0:
            _sift_down(heap, hkey, pos, 0, n, heap[n], hkey[n])
        settled[n_settled] = u
        n_settled += 1
        for k in range(8):
            v = nbr[u, k]
            if v < 0:
                continue
            nd = du + wgt[u, k]
            if nd < dist[v]:
                dist[v] = nd
                i = pos[v]
                if i < 0:
                    i = n
                    n += 1
                _sift_up(heap, hkey, pos, i, v, nd)
    return n_settled


@nb.njit(cache=True)
def geodesic_extrema(nbr, wgt, source, n_extrema, dist_first, dist, extrema):
    """First ``n_extrema`` geodesic extrema of the component of ``source``.

    Extremum k is the vertex farthest (geodesically) from the source and the
    extrema before it; ties go to the lowest vertex id.
    -> dist_first f8[N]: distances from ``source`` alone (inf outside its
    component); dist f8[N]: distances from source and all extrema (-1
    outside the component); extrema int32[n_extrema].  Returns how many were
    found (fewer when every vertex of the component is a source).
    """
    n = nbr.shape[0]
    heap = np.empty(n, dtype=np.int32)
    hkey = np.empty(n, dtype=np.float64)
    pos = np.full(n, -1, dtype=np.int32)
    settled = np.empty(n, dtype=np.int32)
    dist[:] = np.inf
    dijkstra_into(nbr, wgt, dist, heap, hkey, pos, source, settled)
    dist_first[:] = dist
    # No edge leads outside the component, so these never take part in a
    # relaxation again; -1 keeps them out of the farthest-vertex search.
    for i in range(n):
        if dist[i] == np.inf:
            dist[i] = -1.0
    # Farthest-vertex search by blocks: a block's maximum can only change
    # when its arg-max vertex moved closer, so after each pass only those
    # blocks are scanned again.
    n_blocks = (n + _BLOCK - 1) // _BLOCK
    bmax = np.empty(n_blocks)
    barg = np.empty(n_blocks, dtype=np.int32)
    for b in range(n_blocks):
        _block_max(dist, b, bmax, barg)
    found = 0
    while found < n_extrema:
        b = 0
        for c in range(1, n_blocks):
            if bmax[c] > bmax[b]:
                b = c
        if bmax[b] <= 0.0:
            break
        best = barg[b]
        extrema[found] = best
        found += 1
        n_settled = dijkstra_into(nbr, wgt, dist, heap, hkey, pos, best, settled)
        for i in range(n_settled):
            c = settled[i] // _BLOCK
            if barg[c] == settled[i]:
                _block_max(dist, c, bmax, barg)
    return found


@nb.njit(cache=True, inline="always")
def _block_max(dist, b, bmax, barg):
    """Largest distance of block b and its first vertex."""
    start = b * _BLOCK
    best, best_d = start, dist[start]
    for i in range(start + 1, min(start + _BLOCK, dist.shape[0])):
        if dist[i] > best_d:
            best, best_d = i, dist[i]
    bmax[b] = best_d
    barg[b] = best


@nb.njit(cache=True)
def mean_point(points):
    """Mean of points f8[N,3] (N > 0)."""
    c = np.zeros(3)
    for i in range(points.shape[0]):
        for k in range(3):
            c[k] += points[i, k]
    return c / points.shape[0]


@nb.njit(cache=True)
def nearest_point(points, centre):
    """Row of points f8[N,3] nearest to ``centre`` f8[3]; ties go to the first."""
    best, best_d = 0, np.inf
    for i in range(points.shape[0]):
        d = ((points[i, 0] - centre[0]) ** 2 + (points[i, 1] - centre[1]) ** 2
             + (points[i, 2] - centre[2]) ** 2)
        if d < best_d:
            best, best_d = i, d
    return best
