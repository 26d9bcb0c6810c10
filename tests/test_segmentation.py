"""Stage 1 (person segmentation): kernels against numpy/scipy, and behaviour on simulated frames."""
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

import stick_scene
from common.camera import kinect_v1
from common.kernels.segment import plane_hypotheses
from common.sim.depth_model import DepthSensorModel, KinectParams, Scene
from common.tracker.segmentation import (SegmentationError, SegmentParams, Segmenter,
                                         background_depth, rays, segment_rendered)

INTR = kinect_v1()
SCALE = 0.001
OFFSETS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def sim_frame(clean, seed=0, scene=Scene(), **sensor):
    return DepthSensorModel(KinectParams(**sensor), scene).apply(clean, INTR, np.random.default_rng(seed))


@pytest.fixture(scope="module")
def figure():
    caps = stick_scene.place()
    return caps, stick_scene.depth(caps, INTR)


def reference_segment(depth, scale, planes, p: SegmentParams):
    """Plain numpy/scipy version of Segmenter's per-frame pass for given planes: person mask."""
    rx, ry = rays(INTR)
    bg = background_depth(planes, rx, ry)
    z = depth.astype(np.float64) * scale
    tol = p.tol_a + p.tol_b * z ** 2
    fg = (depth > 0) & (z >= p.z_min) & (z <= p.z_max) & (z < bg - tol)
    fg[[0, -1], :] = False
    fg[:, [0, -1]] = False
    h, w = fg.shape
    idx = np.flatnonzero(fg)
    node = np.full(h * w, -1)
    node[idx] = np.arange(len(idx))
    rows, cols = [], []
    v, u = np.divmod(idx, w)
    for dv, du in OFFSETS:
        qv, qu = v + dv, u + du
        inside = (qv >= 0) & (qv < h) & (qu >= 0) & (qu < w)
        q = np.where(inside, qv * w + qu, 0)
        ok = inside & fg.reshape(-1)[q] & (np.abs(z.reshape(-1)[q] - z.reshape(-1)[idx]) < p.max_jump)
        rows.append(node[idx[ok]])
        cols.append(node[q[ok]])
    graph = coo_matrix((np.ones(sum(map(len, rows))), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(len(idx), len(idx)))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    mask = np.zeros(h * w, bool)
    if len(sizes) and sizes.max() >= p.min_person_px:
        mask[idx[labels == np.argmax(sizes)]] = True
    return mask.reshape(h, w)


def test_segmenter_matches_numpy_reference(figure):
    _, clean = figure
    seg = Segmenter(INTR)
    for seed in range(3):
        frame = sim_frame(clean, seed, flying_prob=0.6)
        out = seg.segment(frame, SCALE)
        want = reference_segment(frame, SCALE, seg.planes, seg.params)
        np.testing.assert_array_equal(out.mask, want)
        pix = np.flatnonzero(want)
        np.testing.assert_array_equal(out.pixels, pix)
        v, u = np.divmod(pix, INTR.width)
        z = frame.reshape(-1)[pix] * SCALE
        expect = np.stack([-(u - INTR.cx) * z / INTR.fx, -(v - INTR.cy) * z / INTR.fy, z], axis=1)
        np.testing.assert_allclose(out.points, expect, rtol=0, atol=1e-12)
        np.testing.assert_allclose(out.centroid, expect.mean(axis=0), rtol=0, atol=1e-9)


def test_plane_hypotheses_match_numpy():
    rng = np.random.default_rng(3)
    n = 500
    z = rng.uniform(1.0, 4.0, n)
    rx, ry = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.4, 0.4, n)
    z[:200] = 3.0 / (1.0 - 0.2 * rx[:200] - 0.1 * ry[:200])  # on a tilted plane
    triples = rng.integers(0, n, (64, 3)).astype(np.int32)
    triples[0] = (5, 5, 7)  # degenerate
    triples[1] = (0, 1, 2)  # on the plane
    planes, counts = np.zeros((64, 4)), np.zeros(64, np.int64)
    plane_hypotheses(z, rx, ry, triples, 0.02, 0.005, planes, counts)
    pts = z[:, None] * np.stack([rx, ry, np.ones(n)], axis=1)
    for k, (i, j, m) in enumerate(triples):
        normal = np.cross(pts[j] - pts[i], pts[m] - pts[i])
        if np.linalg.norm(normal) < 1e-12:
            assert counts[k] == -1
            continue
        normal /= np.linalg.norm(normal)
        d = -normal @ pts[i]
        normal, d = (normal, d) if d > 0 else (-normal, -d)
        np.testing.assert_allclose(planes[k], np.append(normal, d), atol=1e-12)
        s = np.stack([rx, ry, np.ones(n)], axis=1) @ normal
        with np.errstate(divide="ignore"):
            resid = np.where(s < 0, z + d / s, np.inf)
        assert counts[k] == np.sum(np.abs(resid) < 0.02 + 0.005 * z ** 2)
    assert counts.max() >= 200  # some hypothesis found the plane


def test_floor_and_wall_removed_person_kept(figure):
    caps, clean = figure
    seg = Segmenter(INTR)
    out = seg.segment(sim_frame(clean), SCALE)
    floor = [p for p in seg.planes if p[1] > 0.99]
    wall = [p for p in seg.planes if p[2] < -0.99]
    assert len(seg.planes) == 2 and len(floor) == 1 and len(wall) == 1
    assert abs(floor[0][3] - stick_scene.CAMERA_HEIGHT) < 0.02 and abs(wall[0][3] - 4.2) < 0.03
    frame = sim_frame(clean, seed=1)
    out = seg.segment(frame, SCALE)
    person = clean > 0
    measured = person & (frame > 0)
    assert (out.mask & measured).sum() >= 0.97 * measured.sum()
    assert (out.mask & ~person).sum() <= 0.01 * out.n  # a few flying pixels at the outline
    near = np.abs(out.centroid - caps[0, :3]) < np.array([0.05, 0.15, 0.2])
    assert near.all(), out.centroid


def test_flying_pixels_do_not_join_person_and_wall(figure):
    _, clean = figure
    frame = sim_frame(clean, flying_prob=0.2, edge_dropout=0.0, disparity_sigma=0.0)
    person = clean > 0
    z = frame.astype(np.float64) * SCALE
    # A two-pixel ramp of in-between depths all around the person (worst case).
    ring1 = _dilate(person) & ~person
    ring2 = _dilate(ring1 | person) & ~(ring1 | person)
    z_person = np.median(clean[person])
    for ring, share in ((ring1, 1 / 3), (ring2, 2 / 3)):
        z[ring] = z_person + share * (4.2 - z_person)
    frame = np.round(z / SCALE).astype(np.uint16)
    out = Segmenter(INTR).segment(frame, SCALE)
    assert not (out.mask & (ring1 | ring2)).any()
    assert (out.mask & person).sum() >= 0.97 * (person & (frame > 0)).sum()
    # Without the room model the wall is the largest component; it must not reach the person.
    no_room = Segmenter(INTR, SegmentParams(max_planes=0)).segment(frame, SCALE)
    assert no_room.n > 20000 and not (no_room.mask & person).any()


def test_background_refit_when_room_changes(figure):
    _, clean = figure
    seg = Segmenter(INTR)
    seg.segment(sim_frame(clean), SCALE)
    first = seg.planes
    seg.segment(sim_frame(clean, seed=1), SCALE)
    np.testing.assert_array_equal(seg.planes, first)  # verified, not refitted
    out = seg.segment(sim_frame(clean, seed=2, scene=Scene(wall_distance=3.6)), SCALE)
    wall = [p for p in seg.planes if p[2] < -0.99]
    assert len(wall) == 1 and abs(wall[0][3] - 3.6) < 0.03
    assert (out.mask & (clean > 0)).sum() >= 0.95 * (clean > 0).sum()


def test_empty_frame_gives_empty_segmentation():
    out = Segmenter(INTR).segment(np.zeros((INTR.height, INTR.width), np.uint16), SCALE)
    assert out.n == 0 and not out.mask.any() and np.isnan(out.centroid).all()


def test_segment_rendered_back_projects(figure):
    _, clean = figure
    out = segment_rendered(clean, INTR)
    pts = INTR.back_project(clean)[clean > 0]
    np.testing.assert_allclose(out.points, pts, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out.mask, clean > 0)
    half = clean > 0
    half[:, : INTR.width // 2] = False
    assert segment_rendered(clean, INTR, half).n == half.sum()


@pytest.mark.parametrize("depth, scale, match", [
    (np.zeros((240, 320), np.float32), 0.001, "uint16"),
    (np.zeros((480, 640), np.uint16), 0.001, "shape"),
    (np.zeros((240, 320), np.uint16), 0.0, "scale"),
    (np.zeros((240, 320), np.uint16), float("nan"), "scale"),
])
def test_bad_frames_raise(depth, scale, match):
    with pytest.raises(SegmentationError, match=match):
        Segmenter(INTR).segment(depth, scale)


def test_bad_inputs_raise():
    with pytest.raises(SegmentationError, match="max_jump"):
        Segmenter(INTR, SegmentParams(max_jump=0.0))
    with pytest.raises(SegmentationError, match="positive"):
        segment_rendered(np.full((240, 320), -1.0), INTR, np.ones((240, 320), bool))


def _dilate(mask):
    out = mask.copy()
    for dv, du in OFFSETS:
        out |= np.roll(mask, (dv, du), axis=(0, 1))
    return out


def test_with_attached_adds_a_forearm_held_in_front_of_the_torso():
    """A patch 30 cm in front of the torso is a component of its own (the step exceeds
    max_jump), so the person leaves it out; with_attached takes it back, and nothing
    that does not touch the person."""
    intr = kinect_v1()
    depth = np.full((intr.height, intr.width), 4000, np.uint16)     # a wall at 4 m
    depth[60:200, 130:190] = 2500                                   # the torso
    depth[100:120, 150:170] = 2200                                  # a forearm in front
    depth[20:40, 20:40] = 2500                                      # something apart
    seg = Segmenter(intr, SegmentParams(max_planes=1))
    person = seg.segment(depth, 1e-3)
    whole = seg.with_attached(person)
    forearm = np.zeros_like(person.mask)
    forearm[100:120, 150:170] = True
    assert not person.mask[forearm].any() and person.n == 140 * 60 - 400
    assert whole.mask[forearm].all() and whole.n == 140 * 60
    assert not whole.mask[20:40, 20:40].any()
    np.testing.assert_allclose(whole.points[:, 2].max(), 2.5)


@pytest.mark.parametrize("seed", range(3))
def test_with_attached_matches_scipy_labels(figure, seed):
    """The person plus every foreground component touching it (8-connected), as
    scipy.ndimage.label finds them on the foreground mask."""
    from scipy import ndimage
    intr = kinect_v1()
    seg = Segmenter(intr)
    depth = sim_frame(figure[1], seed=seed)
    rng = np.random.default_rng(seed)
    v, u = rng.integers(20, 220), rng.integers(20, 300)
    depth[v:v + 15, u:u + 15] = 1000     # a box 1 m from the camera, somewhere
    person = seg.segment(depth, 1e-3)
    whole = seg.with_attached(person)
    fg = seg._z > 0
    labels, _ = ndimage.label(fg, structure=np.ones((3, 3), bool))
    touching = np.unique(labels[ndimage.binary_dilation(person.mask, structure=np.ones((3, 3)))])
    expected = np.isin(labels, touching[touching > 0])
    np.testing.assert_array_equal(whole.mask, expected)
    assert (np.diff(whole.pixels) > 0).all() and whole.mask[person.mask].all()
