"""Stage 2 (geodesic extrema): kernels against scipy's Dijkstra, and extrema on a stick figure."""
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

import stick_scene
from common.camera import kinect_v1
from common.kernels import geodesic as kernel
from common.sim.depth_model import DepthSensorModel
from common.tracker.geodesic import PIXEL_BUDGET, GeodesicError, extrema_from_depth, geodesic_extrema
from common.tracker.segmentation import Segmenter, segment_rendered

INTR = kinect_v1()
OFFSETS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def segmented_figure(intr, caps):
    """The stick figure through the Kinect model: (capsules, clean depth, Segmentation)."""
    clean = stick_scene.depth(caps, intr)
    seg = Segmenter(intr)
    seg.segment(DepthSensorModel().apply(clean, intr, np.random.default_rng(0)), 0.001)
    return caps, clean, seg.segment(DepthSensorModel().apply(clean, intr, np.random.default_rng(1)), 0.001)


@pytest.fixture(scope="module")
def figure():
    return segmented_figure(INTR, stick_scene.place())


def random_blobs(seed):
    """Mask and points of a noisy patch with holes, depth jumps and several components."""
    rng = np.random.default_rng(seed)
    mask = np.zeros((INTR.height, INTR.width), bool)
    mask[100:140, 100:150] = rng.random((40, 50)) < 0.85
    mask[:, 124:126] = False  # splits it into (at least) two components
    z = 2.5 + 0.01 * rng.standard_normal(mask.shape) + np.where(rng.random(mask.shape) < 0.05, 0.2, 0.0)
    z[:, 135:] += 0.3  # a step no edge crosses
    return mask, INTR.back_project(z)[mask]


def reference_graph(mask, points, max_edge, step=1):
    """scipy CSR graph of the grid pixels (rows/cols multiple of step) with the same edge rule."""
    h, w = mask.shape
    pix = np.flatnonzero(mask)
    v, u = np.divmod(pix, w)
    keep = (v % step == 0) & (u % step == 0)
    pix, pts = pix[keep], points[keep]
    node = np.full(h * w, -1)
    node[pix] = np.arange(len(pix))
    rows, cols, vals = [], [], []
    v, u = np.divmod(pix, w)
    for dv, du in OFFSETS:
        qv, qu = v + step * dv, u + step * du
        inside = (qv >= 0) & (qv < h) & (qu >= 0) & (qu < w)
        j = np.where(inside, node[np.where(inside, qv * w + qu, 0)], -1)
        has = j >= 0
        dist = np.linalg.norm(pts[j[has]] - pts[has], axis=1)
        near = dist < max_edge
        rows.append(np.flatnonzero(has)[near])
        cols.append(j[has][near])
        vals.append(dist[near])
    graph = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(len(pix), len(pix))).tocsr()
    return graph, np.flatnonzero(keep)


def kernel_graph(mask, points, max_edge, step=1):
    pix = np.flatnonzero(mask).astype(np.int32)
    v, u = np.divmod(pix, mask.shape[1])
    rows = np.flatnonzero((v % step == 0) & (u % step == 0))
    vid = np.full(mask.shape, -1, np.int32)
    vid.reshape(-1)[pix[rows]] = np.arange(len(rows), dtype=np.int32)
    nbr, wgt = np.empty((len(rows), 8), np.int32), np.empty((len(rows), 8))
    kernel.build_grid_graph(vid, pix[rows], np.ascontiguousarray(points[rows]), step, max_edge, nbr, wgt)
    return nbr, wgt


@pytest.mark.parametrize("seed", [0, 1])
def test_grid_rows_equal_divmod_reference(seed):
    mask, _ = random_blobs(seed)
    mask[0, :7] = mask[:5, 0] = True  # pixels on row 0 / column 0 of every grid
    v, u = np.divmod(np.flatnonzero(mask), mask.shape[1])
    rows = np.empty(len(v), np.int32)
    for step in range(1, 7):
        n = kernel.grid_rows(mask, step, rows)
        np.testing.assert_array_equal(rows[:n], np.flatnonzero((v % step == 0) & (u % step == 0)))


@pytest.mark.parametrize("seed", [0, 1])
def test_incremental_distances_equal_fresh_multisource_dijkstra(seed):
    mask, points = random_blobs(seed)
    graph, _ = reference_graph(mask, points, 0.06)
    nbr, wgt = kernel_graph(mask, points, 0.06)
    n = len(points)
    heap, hkey, pos, settled = (np.empty(n, np.int32), np.empty(n), np.full(n, -1, np.int32),
                                np.empty(n, np.int32))
    dist = np.full(n, np.inf)
    sources = [int(np.argmin(np.linalg.norm(points - points.mean(0), axis=1)))]
    for k in range(30):
        before = dist.copy()
        count = kernel.dijkstra_into(nbr, wgt, dist, heap, hkey, pos, sources[-1], settled)
        want = dijkstra(graph, indices=sources, min_only=True)
        np.testing.assert_allclose(dist, want, rtol=0, atol=1e-12)
        # Only vertices whose distance went down (plus the new source) were touched.
        assert set(settled[:count]) == set(np.flatnonzero(dist < before)) | {sources[-1]}
        assert (pos == -1).all()
        reached = np.isfinite(dist)
        if k == 0:
            assert 0 < reached.sum() < n  # the source's component only
        sources.append(int(np.flatnonzero(reached)[np.argmax(dist[reached])]))


# (step asked for, pixel budget, step the graph must get): the figure has ~6 k pixels.
@pytest.mark.parametrize("step, max_pixels, grid", [(1, None, 1), (2, None, 2), (1, 1000, 3),
                                                    (2, 4000, 3)])
def test_extrema_match_scipy(figure, step, max_pixels, grid):
    _, _, seg = figure
    ext = geodesic_extrema(seg.mask, seg.points, n_extrema=50, step=step, max_pixels=max_pixels)
    assert ext.step == grid
    graph, rows = reference_graph(seg.mask, seg.points, 0.06, grid)
    node = {r: i for i, r in enumerate(rows)}
    sources = [node[ext.source]]
    first = dijkstra(graph, indices=sources[0])
    np.testing.assert_allclose(ext.dist_first_pass[rows], first, rtol=0, atol=1e-12)
    assert np.isinf(np.delete(ext.dist_first_pass, rows)).all()
    np.testing.assert_allclose(ext.eps, first[[node[i] for i in ext.indices[:5]]], rtol=0, atol=1e-12)
    assert ext.m == 50
    for i in ext.indices:
        dist = dijkstra(graph, indices=sources, min_only=True)
        dist[~np.isfinite(first)] = -1.0
        assert dist[node[i]] == pytest.approx(dist.max(), abs=1e-12)  # extremum = farthest vertex
        sources.append(node[i])
    np.testing.assert_allclose(ext.points, seg.points[ext.indices])
    np.testing.assert_array_equal(ext.pixels, seg.pixels[ext.indices])


@pytest.mark.parametrize("step", [1, 2])
def test_first_five_extrema_are_head_hands_feet(figure, step):
    caps, _, seg = figure
    ext = geodesic_extrema(seg.mask, seg.points, step=step)
    gap = np.linalg.norm(ext.points[:5, None] - stick_scene.tips(caps)[None], axis=2)
    assert sorted(gap.argmin(axis=1)) == [0, 1, 2, 3, 4]
    assert gap.min(axis=1).max() < 0.1
    assert ext.eps[0] == ext.dist_first_pass[np.isfinite(ext.dist_first_pass)].max()
    # Head to centroid is shorter than hand or foot to centroid, along the body.
    head = gap[:, 0].argmin()
    assert ext.eps[head] < np.delete(ext.eps, head).min()


@pytest.mark.parametrize("step", [1, 2])
def test_below_the_budget_the_graph_is_todays(figure, step):
    _, _, seg = figure
    assert seg.n < PIXEL_BUDGET
    full = geodesic_extrema(seg.mask, seg.points, step=step, max_pixels=None)
    for budget in (PIXEL_BUDGET, seg.n):  # the default, and a person of exactly the budget
        ext = geodesic_extrema(seg.mask, seg.points, step=step, max_pixels=budget)
        assert ext.step == full.step == step and ext.source == full.source
        for name in ("indices", "points", "pixels", "eps", "dist_first_pass"):
            np.testing.assert_array_equal(getattr(ext, name), getattr(full, name))
    assert geodesic_extrema(seg.mask, seg.points, step=step, max_pixels=seg.n // 2).step > step


@pytest.fixture(scope="module")
def large_figure():
    """The figure lying across the view 1.8 m away (the camera rolled 90°): a person of
    ~15 k pixels with all five ends in view, as a person standing that near never is."""
    caps = stick_scene.place(distance=1.8)
    x, y = caps[:, [0, 3]].copy(), caps[:, [1, 4]] + 0.08  # about the figure's middle
    caps[:, [0, 3]], caps[:, [1, 4]] = -y, x
    return segmented_figure(INTR, caps)


def test_bounded_graph_finds_the_full_graphs_tips(large_figure):
    caps, _, seg = large_figure
    assert seg.n > PIXEL_BUDGET
    full = geodesic_extrema(seg.mask, seg.points, max_pixels=None)
    ext = geodesic_extrema(seg.mask, seg.points)
    on_graph = np.isfinite(ext.dist_first_pass)
    assert ext.step == 2 and on_graph.sum() <= PIXEL_BUDGET
    # Connected like the full graph: the centroid's component holds as much of the body.
    v, u = np.divmod(seg.pixels, seg.mask.shape[1])
    grid = (v % ext.step == 0) & (u % ext.step == 0)
    assert on_graph[grid].mean() > np.isfinite(full.dist_first_pass).mean() - 0.005
    tips = stick_scene.tips(caps)
    for e in (full, ext):
        gap = np.linalg.norm(e.points[:5, None] - tips[None], axis=2)
        assert sorted(gap.argmin(axis=1)) == [0, 1, 2, 3, 4] and gap.min(axis=1).max() < 0.08
    # Each bounded extremum lies near the full graph's at the same end, and as far from
    # the centroid along the full graph (within a few cm).
    gap = np.linalg.norm(ext.points[:5, None] - full.points[None, :5], axis=2)
    same_end = gap.argmin(axis=1)
    assert sorted(same_end) == [0, 1, 2, 3, 4] and gap.min(axis=1).max() < 0.08
    np.testing.assert_allclose(full.dist_first_pass[ext.indices[:5]], full.eps[same_end],
                               rtol=0, atol=0.05)
    # Geodesic distances over the whole body, ε_i too: edges twice as long cross less
    # zig-zag of the noise, so they come out a few per cent shorter, never by much.
    both = on_graph & (full.dist_first_pass > 0.2)
    ratio = ext.dist_first_pass[both] / full.dist_first_pass[both]
    assert 0.9 < np.median(ratio) < 1.0 and np.percentile(ratio, 2) > 0.8
    np.testing.assert_allclose(np.sort(ext.eps), np.sort(full.eps), rtol=0.1)


def test_bounded_graph_of_a_large_virtual_depth_image(large_figure):
    caps, clean, _ = large_figure
    ext = extrema_from_depth(clean, INTR, n_extrema=5, step=2)
    assert ext.step > 2 and np.isfinite(ext.dist_first_pass).sum() <= PIXEL_BUDGET / 4
    gap = np.linalg.norm(ext.points[:, None] - stick_scene.tips(caps)[None], axis=2)
    assert sorted(gap.argmin(axis=1)) == [0, 1, 2, 3, 4] and gap.min(axis=1).max() < 0.08


def test_rendered_depth_extrema(figure):
    caps, clean, _ = figure
    ext = extrema_from_depth(clean, INTR, n_extrema=5)
    gap = np.linalg.norm(ext.points[:, None] - stick_scene.tips(caps)[None], axis=2)
    assert sorted(gap.argmin(axis=1)) == [0, 1, 2, 3, 4] and gap.min(axis=1).max() < 0.06
    seg = segment_rendered(clean, INTR)
    np.testing.assert_array_equal(ext.pixels, seg.pixels[ext.indices])


def test_small_and_empty_graphs():
    mask = np.zeros((10, 10), bool)
    mask[4, 4:7] = True
    points = INTR.back_project(np.full((240, 320), 2.0))[:10, :10][mask]
    ext = geodesic_extrema(mask, points, n_extrema=50)
    assert ext.m == 2 and sorted(ext.indices) == [0, 2] and ext.source == 1
    assert np.isnan(ext.eps[2:]).all() and np.isfinite(ext.eps[:2]).all()
    empty = geodesic_extrema(np.zeros((10, 10), bool), np.zeros((0, 3)))
    assert empty.m == 0 and empty.source == -1 and np.isnan(empty.eps).all()


def test_bad_input_raises(figure):
    _, _, seg = figure
    with pytest.raises(GeodesicError, match="N ="):
        geodesic_extrema(seg.mask, seg.points[:-1])
    with pytest.raises(GeodesicError, match="bool"):
        geodesic_extrema(seg.mask.astype(np.uint8), seg.points)
    with pytest.raises(GeodesicError, match="n_extrema"):
        geodesic_extrema(seg.mask, seg.points, n_extrema=0)
    with pytest.raises(GeodesicError, match="max_edge"):
        geodesic_extrema(seg.mask, seg.points, max_edge=-1.0)
    with pytest.raises(GeodesicError, match="finite"):
        geodesic_extrema(seg.mask, np.full_like(seg.points, np.nan))
    for bad in (0, 2.5):
        with pytest.raises(GeodesicError, match="max_pixels"):
            geodesic_extrema(seg.mask, seg.points, max_pixels=bad)
