"""Features and lookup: inertial feature invariance, labelling, own-pose lookups, Eq. 6-8,
ε̄ calibration, pose_in_camera, and an optical lookup on a rendered, simulated depth frame."""
import numpy as np
import pytest

from common import quat
from common.body import BodyModel
from common.camera import kinect_v1
from common.config import data_dir
from common.motion import load_motion
from common.render import render
from common.sensors import virtual_sensors
from common.sim.depth_model import DEPTH_SCALE, DepthSensorModel
from common.skeleton import EVAL_INDEX, fk, local_to_params, params_to_local
from common.tracker import lookup as lk
from common.tracker.database import PoseDatabase, clip_files
from common.tracker.features import (BodySurface, FeatureError, heading_of, heading_quat,
                                     inertial_feature, to_normalised)
from common.tracker.geodesic import geodesic_extrema
from common.tracker.segmentation import Segmenter

DB_CLIPS = ["13_07", "14_37", "07_01", "13_31"]  # drinking while standing, a walk, exercises
Z = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def body():
    return BodyModel.load("tracker")


@pytest.fixture(scope="module")
def held_out():
    return load_motion(clip_files(data_dir())["13_09"])  # held out: drink soda


@pytest.fixture(scope="module")
def adb(body, held_out):
    return PoseDatabase.build(progress=False, clips=DB_CLIPS, body=body).for_actor(held_out.skeleton, body)


def random_quats(rng, n):
    return quat.normalize(rng.standard_normal((n, 4)))


def test_heading_is_the_outer_yzx_euler_angle():
    rng = np.random.default_rng(3)
    q = random_quats(rng, 500) * rng.uniform(0.5, 2.0, (500, 1))   # not unit: normalised
    np.testing.assert_array_equal(heading_of(q), quat.to_euler(q, "YZX")[:, 0])
    # A turn about the vertical adds to the heading alone (R = Ry(ψ) Rz Rx).
    psi = rng.uniform(-3.1, 3.1, 50)
    turned = heading_of(quat.mul(heading_quat(psi), q[0]))
    np.testing.assert_allclose(np.angle(np.exp(1j * (turned - heading_of(q[0])))), psi,
                               atol=1e-9)


def test_inertial_feature_ignores_a_common_rotation_about_vertical():
    rng = np.random.default_rng(0)
    q = random_quats(rng, 6)
    turn = quat.from_axis_angle(Z, 1.3)  # IMU frames are z-up
    np.testing.assert_allclose(inertial_feature(quat.mul(turn, q)), inertial_feature(q), atol=1e-12)
    # ...but not a rotation of one sensor.
    q2 = q.copy()
    q2[2] = quat.mul(turn, q[2])
    assert np.abs(inertial_feature(q2) - inertial_feature(q)).max() > 0.1


def test_bad_readings_are_refused():
    with pytest.raises(FeatureError):
        inertial_feature(np.ones((5, 4)))
    with pytest.raises(lk.QueryError):
        lk.inertial_lookup(None, np.full((6, 4), 2.0))


def test_label_extrema_of_a_star_pose():
    # Normalised frame: facing +z, left at +x.  Rows shuffled.
    head, lh, rh, lf, rf = [0, 0.65, 0], [0.7, 0.3, 0], [-0.7, 0.3, 0], [0.15, -0.9, 0], [-0.15, -0.9, 0]
    order = [3, 0, 4, 1, 2]
    pts = np.array([head, lh, rh, lf, rf])[order]
    labels = lk.label_extrema(pts)
    np.testing.assert_array_equal(np.array(order)[labels], [0, 1, 2, 3, 4])
    # Hands raised above the head, far from the vertical axis: the head is still the head.
    raised = np.array([head, [0.4, 0.9, 0], [-0.4, 0.9, 0], lf, rf])
    np.testing.assert_array_equal(lk.label_extrema(raised), [0, 1, 2, 3, 4])
    assert len(lk.labellings(raised)) == 12


def test_optical_lookup_of_own_feature_returns_that_pose(adb):
    rng = np.random.default_rng(1)
    for i in rng.choice(len(adb), 5, replace=False):
        rel = adb.optical[i].reshape(5, 3)
        heading, centroid = rng.uniform(-np.pi, np.pi), np.array([0.3, -0.1, 2.7])
        cam = centroid + quat.rotate(heading_quat(heading), rel)
        shuffled = rng.permutation(5)
        hit = lk.optical_lookup(adb, np.vstack([cam[shuffled], [[9.0, 9.0, 9.0]]]), centroid, heading)
        assert hit.distance < 1e-9
        np.testing.assert_allclose(adb.optical[hit.index], adb.optical[i], atol=1e-9)
        np.testing.assert_array_equal(shuffled[list(hit.labelling)], np.arange(5))


def test_inertial_lookup_and_delta_of_own_sensors(adb):
    rng = np.random.default_rng(2)
    _, rot = fk(adb.skeleton, *params_to_local(adb.params))
    readings = virtual_sensors(rot)
    for i in rng.choice(len(adb), 5, replace=False):
        turned = quat.mul(quat.from_axis_angle(Z, rng.uniform(-3, 3)), readings[i])
        hit = lk.inertial_lookup(adb, turned)
        assert hit.distance < 1e-9
        assert lk.delta(adb, i, turned) < 1e-6
    # δ is half the rotation angle: one sensor turned by 1 rad in its own frame gives 0.5.
    moved = readings[0].copy()
    moved[1] = quat.mul(moved[1], quat.from_axis_angle(Z, 1.0))
    assert lk.delta(adb, 0, moved) == pytest.approx(0.5, abs=1e-6)


def test_too_few_extrema_are_refused(adb):
    with pytest.raises(lk.QueryError, match="at least 5"):
        lk.optical_lookup(adb, np.zeros((4, 3)), np.zeros(3), 0.0)
    with pytest.raises(lk.QueryError, match="heading"):
        lk.optical_lookup(adb, np.zeros((5, 3)), np.zeros(3), float("nan"))


def test_epsilon_select_and_eps_bar():
    bar = np.array([1.0, 0.9, 0.8, 0.7, 0.5])
    assert lk.epsilon([0.5, 0.7, 0.8, 0.9, 1.0], bar) == pytest.approx(0.0)
    assert lk.epsilon([1.2, 0.9, 0.8, 0.7, 0.5], bar) == pytest.approx(0.2)
    assert lk.epsilon([np.nan, 0.9, 0.8, 0.7, 0.5], bar) == np.inf
    assert lk.select(1.0, 3.9) == "optical"
    assert lk.select(1.2, 3.9) == "inertial" and lk.select(1.0, 4.1) == "inertial"
    cal = lk.EpsBar(frames=3)
    assert not cal.offer([1, 1, 1, 1, np.nan], True) and not cal.offer(bar, False)
    assert cal.value is None
    for scale in (1.0, 1.1, 1.2):
        assert cal.offer(bar[::-1] * scale, True)
    assert cal.ready and not cal.offer(bar, True)
    np.testing.assert_allclose(cal.value, bar * 1.1)


def test_pose_in_camera_puts_the_visible_centroid_on_the_point_cloud_centroid(adb, body):
    i, heading, centroid = 7, 2.5, np.array([-0.2, 0.1, 2.8])
    params = lk.pose_in_camera(adb, i, heading, centroid)
    pos, rot = fk(adb.skeleton, *params_to_local(params[None]))
    assert heading_of(rot[0, 0]) == pytest.approx(heading)
    offset = quat.rotate(heading_quat(heading), adb.centre_offset[i])
    np.testing.assert_allclose(pos[0, 0] + offset, centroid, atol=1e-12)
    np.testing.assert_allclose(to_normalised(pos[0], pos[0, 0], heading),
                               adb.positions[i] - adb.positions[i, 0], atol=1e-9)
    surface = BodySurface.of(body.fit(adb.skeleton))
    seen = surface.centre(pos, rot, quat.rotate(heading_quat(heading), [0.0, 0.0, 1.0]))
    np.testing.assert_allclose(seen[0], centroid, atol=1e-9)


def _frame(motion, body, t, seed):
    """Depth frame of the held-out actor facing the camera at 2.7 m (tracker mesh, Kinect model)."""
    root, local = motion.sample([t])
    params = local_to_params(root, local, motion.skeleton)
    params[:, [0, 2, 3]] = (0.1, 2.7, np.pi)
    params[:, 1] -= 0.95  # camera 0.95 m above the floor
    pos, rot = fk(motion.skeleton, *params_to_local(params))
    fitted = body.fit(motion.skeleton)
    clean = render(fitted.skin_fk(pos[0], rot[0]), fitted.tris, kinect_v1()).depth
    return DepthSensorModel().apply(clean, kinect_v1(), np.random.default_rng(seed)), pos[0], rot[0]


def test_optical_hit_on_a_simulated_depth_frame_is_near_the_truth(adb, body, held_out):
    seg = Segmenter(kinect_v1())
    errors = []
    for k, t in enumerate(np.linspace(held_out.times[0] + 1.0, held_out.times[-1] - 1.0, 4)):
        depth, pos, rot = _frame(held_out, body, t, k)
        s = seg.segment(depth, DEPTH_SCALE)
        e = geodesic_extrema(s.mask, s.points)
        hit = lk.optical_lookup(adb, e.points, s.centroid, heading_of(rot[0]))
        truth = to_normalised(pos, pos[0], heading_of(rot[0]))
        found = adb.positions[hit.index] - adb.positions[hit.index, 0]
        every = adb.positions - adb.positions[:, :1]
        all_err = np.linalg.norm(every - truth, axis=2)[:, EVAL_INDEX].mean(1)
        errors.append((np.linalg.norm(found - truth, axis=1)[EVAL_INDEX].mean(), all_err.min(),
                       np.median(all_err)))
        # The pose put back into the camera lands near the truth too.
        cam = lk.pose_in_camera(adb, hit.index, heading_of(rot[0]), s.centroid)
        cpos, _ = fk(adb.skeleton, *params_to_local(cam[None]))
        assert np.linalg.norm(cpos[0, 0] - pos[0]) < 0.10
    hit, best, typical = np.mean(errors, axis=0)
    # Near the best the database holds, far better than a typical database pose.
    assert hit < best + 0.02 and hit < 0.7 * typical, errors


def test_lookup_stage_learns_eps_bar_on_the_full_graph_only_then_chooses_by_eq8(adb):
    """The stage's decision on a database pose's own features: both hits agree, so ε̄
    learns from every frame on the full-resolution graph (not from a coarser grid's,
    whose distances are shorter), and once ready Eq. 8 picks the optical hit."""
    from types import SimpleNamespace
    from common.tracker.variants import variant
    _, rot = fk(adb.skeleton, *params_to_local(adb.params))
    i = 7
    readings = virtual_sensors(rot)[i]
    centroid, heading = np.array([0.0, 0.0, 2.7]), 0.4
    tips = centroid + quat.rotate(heading_quat(heading), adb.optical[i].reshape(5, 3))
    eps = np.array([0.9, 0.8, 0.8, 0.7, 0.6])
    stage = lk.LookupStage(adb, variant("hdb"))
    coarse = SimpleNamespace(points=tips, eps=eps * 0.96, step=2)
    fine = SimpleNamespace(points=tips, eps=eps, step=1)
    for _ in range(lk.EPS_BAR_FRAMES):
        got = stage(coarse, centroid, heading, readings)
        assert got.kind == "inertial" and got.eps is None    # ε̄ still learning
    assert stage.eps_bar.count == 0
    for _ in range(lk.EPS_BAR_FRAMES):
        stage(fine, centroid, heading, readings)
    np.testing.assert_allclose(stage.eps_bar.value, eps)
    got = stage(fine, centroid, heading, readings)
    assert got.kind == "optical" and got.eps == pytest.approx(0.0) and got.delta < 1e-6
    assert got.chosen is got.optical and got.optical.index == got.inertial.index == i
    # The variant's record decides which lookups run: idb looks up optically only
    # while there is no inertial hit, odb never inertially.
    idb = lk.LookupStage(adb, variant("idb"))(fine, centroid, heading, readings)
    assert idb.optical is None and idb.kind == "inertial"
    odb = lk.LookupStage(adb, variant("odb"))(fine, centroid, heading, readings)
    assert odb.inertial is None and odb.kind == "optical"


def test_before_t0_the_inertial_hit_is_found_beside_the_optical_one(adb):
    """The inertial feature is each sensor relative to the root sensor, so the
    camera alignment cancels from it: readings in an IMU frame turned anyhow find the
    pose before t0.  X^DB stays the optical hit there (no Eq. 8, whose ε̄ and Δ are
    for aligned readings), and dense, which needs no extrema after t0, reads them."""
    from types import SimpleNamespace
    from common.tracker.variants import variant
    _, rot = fk(adb.skeleton, *params_to_local(adb.params))
    i = 11
    turned = quat.mul(random_quats(np.random.default_rng(5), 1)[0], virtual_sensors(rot)[i])
    centroid, heading = np.array([0.1, 0.0, 2.9]), -0.3
    tips = centroid + quat.rotate(heading_quat(heading), adb.optical[i].reshape(5, 3))
    ext = SimpleNamespace(points=tips, eps=np.array([0.9, 0.8, 0.8, 0.7, 0.6]), step=1)
    stage = lk.LookupStage(adb, variant("dense"))
    assert stage.reads_extrema(aligned=False) and not stage.reads_extrema(aligned=True)
    got = stage(ext, centroid, heading, turned, aligned=False)
    assert got.kind == "optical" and got.chosen is got.optical and got.eps is None
    assert got.inertial.index == got.optical.index == i and got.inertial.distance < 1e-9
    assert stage.eps_bar.count == 0
    after = stage(None, centroid, heading, turned, aligned=True)
    assert after.kind == "inertial" and after.optical is None


def test_a_variant_refuses_lookups_it_cannot_use():
    from common.tracker.variants import Variant
    with pytest.raises(ValueError, match="dense stage"):
        Variant("x", "sparse, inertial before t0", inertial_before_t0=True)
    with pytest.raises(ValueError, match="dense stage"):
        Variant("x", "no inertial lookup", inertial_lookup=False, inertial_before_t0=True,
                generative="dense")
    with pytest.raises(ValueError, match="without IMUs"):
        Variant("x", "no IMUs", imu=False)
    assert Variant("x", "fine", inertial_before_t0=True, generative="dense").inertial_before_t0


def test_inertial_lookup_and_delta_without_one_sensor(adb):
    """A missing sensor's reading (here: garbage in its place) is left out of the
    inertial lookup and of Eq. 7; the others still find the pose."""
    rng = np.random.default_rng(4)
    _, rot = fk(adb.skeleton, *params_to_local(adb.params))
    readings = virtual_sensors(rot)
    for i in rng.choice(len(adb), 3, replace=False):
        for k in range(1, 6):            # each of the five besides the root
            bad = readings[i].copy()
            bad[k] = random_quats(rng, 1)[0]
            ok = np.ones(6, bool)
            ok[k] = False
            hit = lk.inertial_lookup(adb, bad, ok)
            kept = [c for c in range(15) if c // 3 != k - 1]   # the other sensors' columns
            assert hit.distance < 1e-9
            np.testing.assert_allclose(adb.inertial[hit.index, kept], adb.inertial[i, kept],
                                       atol=1e-9)
            assert lk.delta(adb, i, bad, ok) < 1e-6 < lk.delta(adb, i, bad)
    with pytest.raises(lk.QueryError, match="besides the root"):
        lk.inertial_lookup(adb, readings[0], [True, False, False, False, False, False])
