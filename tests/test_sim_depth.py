"""Kinect v1 depth sensor model: geometry, quantisation, noise, shadow, edges, kernels."""
import json
import math

import numpy as np
import pytest

from common.camera import kinect_v1
from common.kernels import depth_noise as dn
from common.sensors import SensorModelError
from common.sim.depth_model import DEPTH_SCALE, DepthSensorModel, KinectParams, Scene

INTR = kinect_v1(320, 240)
# every effect except the one under test switched off
QUIET = dict(disparity_sigma=0.0, edge_dropout=0.0, flying_prob=0.0, grazing_dropout=0.0)


def _box(z: float, rows=(80, 160), cols=(140, 180)) -> np.ndarray:
    person = np.zeros((INTR.height, INTR.width))
    person[rows[0]:rows[1], cols[0]:cols[1]] = z
    return person


def _cluttered(scene: Scene) -> np.ndarray:
    """Background plus a box, a thin bar, a curved disk and a hole."""
    z = scene.render(INTR)
    v, u = np.mgrid[0:INTR.height, 0:INTR.width]
    z[(abs(u - 100) < 20) & (abs(v - 120) < 60)] = 1.5
    z[(abs(u - 200) < 3) & (abs(v - 100) < 50)] = 2.2
    disk = (u - 250) ** 2 + (v - 150) ** 2 < 400
    z[disk] = (0.8 + 0.001 * ((u - 250) ** 2 + (v - 150) ** 2))[disk]
    z[10:20, 10:30] = 0.0
    return z


def test_scene_points_lie_on_floor_or_wall():
    scene = Scene(camera_height=0.95, wall_distance=4.2, wall_yaw_deg=12.0)
    z = scene.render(INTR)
    assert np.all(z > 0.0)
    p = INTR.back_project(z)
    yaw = math.radians(12.0)
    on_floor = np.abs(p[..., 1] + 0.95) < 1e-9
    on_wall = np.abs(p[..., 0] * math.sin(yaw) + p[..., 2] * math.cos(yaw) - 4.2 * math.cos(yaw)) < 1e-9
    assert np.all(on_floor | on_wall)
    v = np.arange(INTR.height)
    assert not on_floor[v < INTR.cy].any()             # no floor above the horizon
    assert on_floor[-1].all() and on_wall[0].all()
    # floor depth of a level camera depends on the row only: z = h·fy / (v - cy)
    rows = np.flatnonzero(on_floor.all(axis=1))
    np.testing.assert_allclose(z[rows], (0.95 * INTR.fy / (rows - INTR.cy))[:, None] * np.ones(INTR.width))


def test_measured_floor_and_wall_within_half_a_step():
    model = DepthSensorModel(KinectParams(**QUIET), Scene(wall_yaw_deg=8.0))
    clean = model.background(INTR)
    mm = model.apply(np.zeros_like(clean), INTR, np.random.default_rng(0))
    assert mm.dtype == np.uint16 and DEPTH_SCALE == 0.001
    inside = (clean > 0.55) & (clean < 4.4)
    assert inside.mean() > 0.8
    err = np.abs(mm[inside] * DEPTH_SCALE - clean[inside])
    assert np.all(err <= model.params.depth_step(clean[inside], INTR) / 2 + 0.0005 + 1e-9)
    assert np.all(mm[clean > 4.6] == 0)                # beyond the range: no measurement


@pytest.mark.parametrize("z0", [1.0, 2.0, 3.0, 4.0])
def test_quantisation_steps_on_a_tilted_plane(z0):
    params = KinectParams(**QUIET)
    # gentle enough that neighbouring pixels differ by less than one step: no level is skipped
    model = DepthSensorModel(params, Scene(camera_height=None, wall_distance=z0, wall_yaw_deg=25.0))
    mm = model.apply(np.zeros((INTR.height, INTR.width)), INTR, np.random.default_rng(1))
    levels = np.unique(mm[mm > 0]) * DEPTH_SCALE
    a8 = params.native_disparity_scale(INTR) * params.subpixel
    # every reported depth is a whole number of 1/8-pixel disparity steps (up to mm rounding)
    code = a8 / levels
    assert np.all(np.abs(code - np.round(code)) <= a8 / levels ** 2 * 0.0006)
    near = levels[np.abs(levels - z0) < 0.03 * z0]
    step = (near[-1] - near[0]) / (len(near) - 1)
    assert step == pytest.approx(z0 ** 2 / a8, rel=0.08)


def test_noise_sigma_grows_with_z_squared():
    sigma_px = 0.1
    params = KinectParams(**{**QUIET, "disparity_sigma": sigma_px})
    a = params.native_disparity_scale(INTR)
    zs = np.array([1.0, 2.0, 3.0, 4.0])
    stds = []
    for z0 in zs:
        model = DepthSensorModel(params, Scene(camera_height=None, wall_distance=z0))
        mm = model.apply(np.zeros((INTR.height, INTR.width)), INTR, np.random.default_rng(2))
        stds.append(np.std(mm[40:200, 40:280] * DEPTH_SCALE))
    stds = np.array(stds)
    slope = np.polyfit(np.log(zs), np.log(stds), 1)[0]
    assert 1.85 < slope < 2.15
    # Gaussian plus quantisation (Sheppard): σ_z ≈ z²/a · sqrt(σ² + step²/12)
    predicted = zs ** 2 / a * math.sqrt(sigma_px ** 2 + (1 / params.subpixel) ** 2 / 12)
    np.testing.assert_allclose(stds, predicted, rtol=0.1)


@pytest.mark.parametrize("z_fg", [1.5, 2.5])
def test_projector_shadow_band_side_and_width(z_fg):
    scene = Scene(camera_height=None, wall_distance=4.2)
    expected = INTR.fx * 0.075 * (1 / z_fg - 1 / 4.2)   # baseline·f·(1/z_fg − 1/z_bg)
    for projector_x, side in [(-0.075, "left"), (0.075, "right")]:
        model = DepthSensorModel(KinectParams(**QUIET, projector_x=projector_x), scene)
        mm = model.apply(_box(z_fg), INTR, np.random.default_rng(3))
        hole = mm == 0
        assert not hole[:80].any() and not hole[160:].any()   # rows without the box
        widths_left = [_run(hole[v, :140][::-1]) for v in range(80, 160)]
        widths_right = [_run(hole[v, 180:]) for v in range(80, 160)]
        band, other = (widths_left, widths_right) if side == "left" else (widths_right, widths_left)
        assert max(other) == 0
        assert all(abs(w - expected) <= 1.0 for w in band), (band, expected)
        assert hole.sum() == sum(band)


def _run(flags: np.ndarray) -> int:
    """Length of the leading run of True."""
    return int(np.argmin(flags)) if not flags.all() else len(flags)


def test_flying_pixels_and_edge_dropout_only_at_discontinuities():
    scene = Scene()
    clean = _cluttered(scene)
    params = KinectParams(**QUIET)

    def measure(**kw):
        model = DepthSensorModel(KinectParams(**{**QUIET, **kw}), scene)
        return model.measure(clean, INTR, np.random.default_rng(4))

    base = measure()
    lit = base > 0                       # nothing but shadow and holes removes pixels here
    e = np.where(lit, params.native_disparity_scale(INTR) / np.where(lit, clean, 1.0), 0.0)
    at_jump, at_unlit = _neighbours(e, lit, params.edge_jump_px)

    flying = measure(flying_prob=1.0)
    changed = flying != base
    assert np.all(at_jump[changed])
    assert changed.sum() > 0.5 * at_jump.sum() > 100
    # in between the pixel's own depth and its neighbours' (up to one quantisation step)
    lo, hi = _lit_range(clean, lit)
    tol = params.depth_step(hi, INTR) / 2 + 0.001
    got = flying[changed] * DEPTH_SCALE
    assert np.all((got >= lo[changed] - tol[changed]) & (got <= hi[changed] + tol[changed]))

    dropped = measure(edge_dropout=1.0)
    assert np.array_equal(lit & (dropped == 0), at_jump | at_unlit)
    assert np.array_equal(dropped[dropped > 0], base[dropped > 0])


def _shifted(img: np.ndarray, fill):
    """The 4-neighbours of every pixel (left, right, up, down), ``fill`` outside the image."""
    p = np.pad(img, 1, constant_values=fill)
    h, w = img.shape
    return [p[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] for dy, dx in [(0, -1), (0, 1), (-1, 0), (1, 0)]]


def _neighbours(e: np.ndarray, lit: np.ndarray, jump_px: float):
    """Lit pixels with a lit neighbour across a disparity jump / with an unlit neighbour in the image."""
    inside = _shifted(np.ones(e.shape, bool), False)
    nb_lit = _shifted(lit, False)
    nb_e = _shifted(e, 0.0)
    at_jump = np.zeros(e.shape, bool)
    at_unlit = np.zeros(e.shape, bool)
    for i, l, n in zip(inside, nb_lit, nb_e):
        at_jump |= lit & l & (np.abs(n - e) > jump_px)
        at_unlit |= lit & i & ~l
    return at_jump, at_unlit


def _lit_range(clean: np.ndarray, lit: np.ndarray):
    """Per lit pixel, min and max clean depth over itself and its lit 4-neighbours."""
    lo, hi = clean.copy(), clean.copy()
    for l, n in zip(_shifted(lit, False), _shifted(clean, 0.0)):
        lo = np.where(l, np.minimum(lo, n), lo)
        hi = np.where(l, np.maximum(hi, n), hi)
    return lo, hi


def test_grazing_dropout_follows_incidence_on_the_floor():
    scene = Scene(camera_height=0.95, wall_distance=None)
    empty = np.zeros((INTR.height, INTR.width))
    params = KinectParams(**{**QUIET, "grazing_deg": 60.0, "grazing_dropout": 1.0})
    mm = DepthSensorModel(params, scene).apply(empty, INTR, np.random.default_rng(5))
    cols = slice(60, 260)
    uu = np.arange(INTR.width, dtype=np.float64)[cols]
    fractions = []
    for z_row in (2.5, 3.0, 4.0):    # the level camera sees the floor from 2.3 m on
        v = int(round(INTR.cy + 0.95 * INTR.fy / z_row))
        ray = np.stack([-(uu - INTR.cx) / INTR.fx, np.full_like(uu, -(v - INTR.cy) / INTR.fy),
                        np.ones_like(uu)], -1)
        cos_t = np.abs(ray[:, 1]) / np.linalg.norm(ray, axis=-1)   # the floor's normal is +y
        expected = np.clip(1 - cos_t / math.cos(math.radians(60.0)), 0, 1).mean()
        fractions.append((mm[v, cols] == 0).mean())
        assert fractions[-1] == pytest.approx(expected, abs=0.06)
    assert fractions[0] < fractions[1] < fractions[2]
    steep = KinectParams(**{**QUIET, "grazing_deg": 80.0, "grazing_dropout": 1.0})
    mm = DepthSensorModel(steep, scene).apply(empty, INTR, np.random.default_rng(5))
    floor = (scene.render(INTR) > 0) & (scene.render(INTR) < 4.4)
    assert np.all(mm[floor] > 0)     # the floor within range is seen at less than 80°


def test_person_composited_by_minimum():
    model = DepthSensorModel(KinectParams(**QUIET))
    near = model.apply(_box(2.0), INTR, np.random.default_rng(6))
    behind = model.apply(_box(6.0), INTR, np.random.default_rng(6))
    empty = model.apply(np.zeros((INTR.height, INTR.width)), INTR, np.random.default_rng(6))
    assert abs(int(near[120, 160]) - 2000) <= 8
    assert np.array_equal(behind, empty)        # behind the wall: hidden


def test_nearest_surface_kernel_matches_reference():
    rng = np.random.default_rng(11)
    front = np.where(rng.random((60, 80)) < 0.4, 0.0, rng.uniform(0.3, 6.0, (60, 80)))
    back = np.where(rng.random((60, 80)) < 0.2, 0.0, rng.uniform(0.3, 6.0, (60, 80)))
    got = dn.nearest_surface(front, back, np.full_like(front, 7.0))
    np.testing.assert_array_equal(got, dn.nearest_surface_reference(front, back))
    assert np.any(got == front) and np.any((got == back) & (front > 0)) and np.any(got == 0)


def test_same_seed_same_frame():
    model = DepthSensorModel()
    person = _box(2.2)
    a = model.apply(person, INTR, np.random.default_rng(7))
    b = model.apply(person, INTR, np.random.default_rng(7))
    c = model.apply(person, INTR, np.random.default_rng(8))
    assert np.array_equal(a, b)
    assert (a != c).mean() > 0.1


@pytest.mark.parametrize("shift_sign,link,tol", [(-1, 0.5, 0.25), (1, 0.5, 0.25), (-1, 0.2, 0.0)])
def test_projector_shadow_kernel_matches_reference(shift_sign, link, tol):
    z = _cluttered(Scene(wall_yaw_deg=-10.0))
    shift = shift_sign * INTR.fx * 0.075
    got = dn.projector_shadow(z, shift, link, tol, np.full(z.shape, 7, np.uint8))
    assert got.sum() > 1000
    assert np.array_equal(got, dn.projector_shadow_reference(z, shift, link, tol))


@pytest.mark.parametrize("args", [(1.0, 0.2, 0.2, 70.0, 1.0), (1.0, 0.0, 1.0, 60.0, 0.5),
                                  (0.3, 0.5, 0.5, 10.0, 0.0)])
def test_edge_effects_kernel_matches_reference(args):
    z = _cluttered(Scene())
    shadow = dn.projector_shadow(z, -INTR.fx * 0.075, 0.5, 0.25, np.empty(z.shape, np.uint8))
    bits = np.random.default_rng(9).bit_generator.random_raw(z.size).reshape(z.shape)
    jump, p_drop, p_fly, graze_deg, p_graze = args
    call = (z, shadow, bits, INTR.fx, INTR.fy, INTR.cx, INTR.cy, 43.125, jump, p_drop, p_fly,
            math.radians(graze_deg), p_graze)
    work = np.full((z.shape[0] + 2, z.shape[1] + 2), 7.0)     # outputs are fully overwritten
    got = dn.edge_effects(*call, work, np.full(z.shape, 7.0))
    ref = dn.edge_effects_reference(*call)
    assert (got == 0).sum() > (z == 0).sum() + shadow.sum()
    assert np.array_equal(got, ref)


def test_random_bits_decoding_and_measure_kernel_match_reference():
    rng = np.random.default_rng(10)
    table = dn.normal_table()
    bits = rng.bit_generator.random_raw(1 << 20).reshape(1024, 1024)
    normal = dn.normals_from_bits(bits, table, np.full(bits.shape, np.nan))
    u1, u2, ref_normal = dn.split_bits_reference(bits, table)
    np.testing.assert_array_equal(normal, ref_normal)
    assert abs(normal.mean()) < 0.005 and abs(normal.std() - 1.0) < 0.005
    assert np.mean(np.abs(normal) > 2.0) == pytest.approx(0.0455, abs=0.001)
    assert np.mean(np.abs(normal) > 3.0) == pytest.approx(0.0027, abs=0.0003)
    for u in (u1, u2):
        assert u.min() >= 0.0 and u.max() < 1.0 and abs(u.mean() - 0.5) < 0.002
    assert abs(np.corrcoef(u1.ravel(), u2.ravel())[0, 1]) < 0.005
    z = _cluttered(Scene())
    z[5, 5], z[6, 6] = 0.3, 7.0     # below and beyond the range
    noise = normal[:z.shape[0], :z.shape[1]]
    for sigma in (0.0, 0.06, 0.5):
        got = dn.measure_mm(z, noise, 43.125, sigma, 8.0, 0.5, 4.5)
        assert np.array_equal(got, dn.measure_mm_reference(z, noise, 43.125, sigma, 8.0, 0.5, 4.5))
    assert got[5, 5] == 0 and got[6, 6] == 0


def test_meta_round_trip_through_json():
    model = DepthSensorModel(KinectParams(disparity_sigma=0.08, shadow=False),
                             Scene(camera_height=1.0, wall_distance=None, wall_yaw_deg=3.0))
    meta = json.loads(json.dumps(model.to_meta()))
    again = DepthSensorModel.from_meta(meta)
    assert again.params == model.params and again.scene == model.scene
    with pytest.raises(SensorModelError, match="no parameter"):
        KinectParams.from_meta({"disparity_sigma": 0.1, "speckle": 3})


@pytest.mark.parametrize("kwargs", [dict(disparity_sigma=-1.0), dict(min_depth=5.0),
                                    dict(projector_x=0.0), dict(subpixel=0), dict(shadow="yes"),
                                    dict(edge_dropout=0.7, flying_prob=0.5), dict(grazing_deg=95.0)])
def test_bad_parameters_are_rejected(kwargs):
    with pytest.raises(SensorModelError):
        KinectParams(**kwargs)


def test_bad_inputs_are_rejected():
    model = DepthSensorModel()
    rng = np.random.default_rng(0)
    good = np.zeros((INTR.height, INTR.width))
    with pytest.raises(SensorModelError, match="shape"):
        model.apply(np.zeros((10, 10)), INTR, rng)
    with pytest.raises(SensorModelError, match="finite"):
        model.apply(np.full_like(good, np.nan), INTR, rng)
    with pytest.raises(SensorModelError, match="float"):
        model.apply(good.astype(np.uint16), INTR, rng)
    with pytest.raises(SensorModelError, match="Generator"):
        model.apply(good, INTR, 42)
    with pytest.raises(SensorModelError):
        Scene(camera_height=-1.0)
    with pytest.raises(SensorModelError, match="Intrinsics"):
        model.apply(good, (320, 240), rng)
