"""The hdbi variant: the IMU orientation term of the energy, its gradient, and that it
leaves hdb exactly as it was."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common import config, quat
from common.wire import schema
from mocap_scene import posed_truth
from common.kernels import energy as kernel
from common.sensors import BONE_AXIS, IMU_NAMES, virtual_sensors
from common.sim.synthesis import synthesize
from common.skeleton import DOF_NAMES, DOF_TRANSLATION, JOINTS, N_PARAMS, Skeleton
from common.tracker.database import PoseDatabase
from common.tracker.energy import (EnergyError, PoseModel, bone_axes, correspond, energy,
                                   energy_fixed, observe, orientation_targets)
from common.tracker.factory import tracker_factory
from common.tracker.optimize import Solver
from common.tracker.pipeline import Tracker, TrackerSettings
from common.tracker.session import TrackingSession
from common.tracker.visibility import VisibilityModel
from common.wire.recording import RecordingReader

DB_CLIPS = ["13_09", "13_18", "13_26", "07_01"]
ARMS = ("larm", "rarm")


@dataclasses.dataclass
class Scene:
    truth: np.ndarray
    pose: PoseModel
    vis: VisibilityModel
    solver: Solver


@pytest.fixture(scope="module")
def scene() -> Scene:
    rig, pose, truth = posed_truth("cmu_daz/13/13_18.bvh.gz")   # boxing
    return Scene(truth, pose, VisibilityModel(rig.body, rig.intr), Solver(pose))


def measured(model, params) -> np.ndarray:
    """The virtual sensors of ``params``: what ideal IMUs would read in camera space."""
    return virtual_sensors(model.joints(params)[1][None])[0]


def bone_directions(model, params) -> np.ndarray:
    return quat.rotate(measured(model, params), BONE_AXIS)


def sensor_axes(q) -> tuple[np.ndarray, np.ndarray]:
    """Each sensor's bone axis and an axis across it (x -> y, y -> z), rotated by q."""
    return quat.rotate(q, BONE_AXIS), quat.rotate(q, np.roll(BONE_AXIS, 1, axis=1))


def weights(lam, names=IMU_NAMES):
    return lam * np.array([n in names for n in IMU_NAMES], dtype=np.float64)


def random_readings(seed):
    return Rotation.random(len(IMU_NAMES), random_state=seed).as_quat(scalar_first=True)


def random_pose(rng, scene):
    x = scene.truth.copy()
    x[6:] += rng.normal(0, 0.3, N_PARAMS - 6)
    return scene.solver.limit(x)


def scene_obs(scene, x, rng):
    verts = scene.pose.skin(x)
    return observe(verts[rng.choice(len(verts), 3000, replace=False)],
                   verts[rng.choice(len(verts), 20, replace=False)])


# ------------------------------------------------------------------ value and gradient

@pytest.mark.parametrize("seed", range(2))
def test_term_matches_virtual_sensor_axes(scene, seed):
    rng = np.random.default_rng(seed)
    x = random_pose(rng, scene)
    q = random_readings(seed)
    w = weights(0.3) * rng.uniform(0.5, 1.5, len(IMU_NAMES))
    w[2] = 0.0  # a sensor left out
    whole = np.array([True, False, True, True, False, True])  # rarm: whole but left out
    obs = scene_obs(scene, x, rng)
    verts = rng.choice(scene.pose.n_vertices, 30, replace=False)
    e = energy(scene.pose, x, verts, obs, orient=orientation_targets(q, w, whole))
    plain = energy(scene.pose, x, verts, obs)
    (along_x, across_x), (along_q, across_q) = sensor_axes(measured(scene.pose, x)), sensor_axes(q)
    ref = (w * np.sum((along_x - along_q) ** 2, axis=1)).sum() \
        + (w * whole * np.sum((across_x - across_q) ** 2, axis=1)).sum()
    assert e.d_orient == pytest.approx(ref, rel=1e-12)
    assert e.value == pytest.approx(plain.value + ref, rel=1e-12)
    assert (e.d_model, e.d_image) == (plain.d_model, plain.d_image)


@pytest.mark.parametrize("seed", range(3))
def test_gradient_matches_finite_differences(scene, seed):
    """Eq. 3 plus the orientation term, every parameter, correspondences held fixed."""
    rng = np.random.default_rng(10 + seed)
    x = random_pose(rng, scene)
    obs = scene_obs(scene, random_pose(rng, scene), rng)
    orient = orientation_targets(random_readings(20 + seed), weights(0.5),
                                 np.arange(len(IMU_NAMES)) % 2 == seed % 2)
    corr = correspond(scene.pose, x, rng.choice(scene.pose.n_vertices, 30, replace=False), obs)
    grad = energy_fixed(scene.pose, x, corr, obs, orient)[3]
    plain = energy_fixed(scene.pose, x, corr, obs)[3]
    h = 1e-6
    numeric = np.empty(N_PARAMS)
    for k in range(N_PARAMS):
        step = np.zeros(N_PARAMS)
        step[k] = h
        numeric[k] = (energy_fixed(scene.pose, x + step, corr, obs, orient)[0]
                      - energy_fixed(scene.pose, x - step, corr, obs, orient)[0]) / (2 * h)
    bad = [DOF_NAMES[k] for k in np.flatnonzero(~np.isclose(grad, numeric, rtol=1e-5, atol=1e-7))]
    assert not bad, f"gradient differs from finite differences for {bad}"
    extra = grad - plain
    assert np.abs(extra[DOF_NAMES.index("LeftForeArm.hinge")]) > 1e-2  # the term is there
    assert np.all(extra[DOF_TRANSLATION] == 0.0)  # directions ignore translation


def test_only_the_term_alone_matches_finite_differences(scene):
    """No correspondences at all: the gradient is the term's alone; joints no IMU bone
    hangs below (hands, toes, the feet) get exactly zero."""
    rng = np.random.default_rng(5)
    x = random_pose(rng, scene)
    obs = observe(rng.random((100, 3)), np.zeros((0, 3)))
    corr = correspond(scene.pose, x, np.zeros(0, np.int32), obs)
    orient = orientation_targets(random_readings(6), weights(1.0))
    d, d_model, d_image, grad = energy_fixed(scene.pose, x, corr, obs, orient)
    assert d_model == d_image == 0.0 and d > 0.0
    feet = [k for k, n in enumerate(DOF_NAMES) if "Foot" in n]
    assert feet and np.all(grad[feet] == 0.0)
    for k in (DOF_NAMES.index("RightForeArm.hinge"), 3, 4, 5):
        step = np.zeros(N_PARAMS)
        step[k] = 1e-6
        num = (energy_fixed(scene.pose, x + step, corr, obs, orient)[0]
               - energy_fixed(scene.pose, x - step, corr, obs, orient)[0]) / 2e-6
        assert grad[k] == pytest.approx(num, rel=1e-5, abs=1e-8)


def test_whole_orientation_holds_the_twist_about_the_bone(scene):
    """A reading turned 40° about its own bone keeps the bone's direction: the term
    sees it only for a sensor it compares whole, through the cross axis
    (chord² = 2 - 2 cos 40°)."""
    x = scene.truth
    q = measured(scene.pose, x)
    twisted = q.copy()
    larm = IMU_NAMES.index("larm")
    axis = quat.rotate(q[larm], BONE_AXIS[larm])
    twisted[larm] = quat.mul(quat.from_axis_angle(axis, math.radians(40)), q[larm])
    obs = observe(np.zeros((1, 3)), np.zeros((0, 3)))
    none = np.zeros(0, np.int32)
    w, whole = weights(0.3), np.ones(len(IMU_NAMES), bool)

    def term(readings, which):
        return energy(scene.pose, x, none, obs, orient=orientation_targets(readings, w, which))

    assert term(q, whole).d_orient == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(quat.rotate(twisted, BONE_AXIS)[larm], axis, atol=1e-12)
    assert term(twisted, None).d_orient == pytest.approx(0.0, abs=1e-12)
    assert term(twisted, whole).d_orient == \
        pytest.approx(0.3 * (2 - 2 * math.cos(math.radians(40))), rel=1e-9)


def test_a_direction_is_the_bone_s_so_its_roll_is_not_seen(scene):
    """Regression (d2_boxing): a forearm rolled about its own bone points the same
    way.  CMU's hand offsets lie off the sensors' X axis, so the axis compared
    must be the actor's bone (``bone_axes``): along the nominal sensor axis the
    roll of 180° the model's hinge needs on the other branch of the upper arm
    looked 2β off, β the offset's angle to the axis."""
    x = scene.truth
    offsets = scene.pose.fitted.actor.offsets
    axes = bone_axes(offsets)
    larm, head = IMU_NAMES.index("larm"), IMU_NAMES.index("head")
    hand = offsets[JOINTS.index("LeftHand")]
    np.testing.assert_allclose(axes[larm], hand / np.linalg.norm(hand), atol=1e-12)
    np.testing.assert_allclose(axes[head], BONE_AXIS[head], atol=1e-12)  # no child: nominal
    beta = math.acos(axes[larm] @ BONE_AXIS[larm])
    assert beta > math.radians(5)
    q = measured(scene.pose, x)
    bone = quat.rotate(q[larm], axes[larm])
    rolled = q.copy()
    rolled[larm] = quat.mul(quat.from_axis_angle(bone, math.pi), q[larm])
    obs = observe(np.zeros((1, 3)), np.zeros((0, 3)))
    w = weights(0.3, ("larm",))

    def term(readings, along):
        return energy(scene.pose, x, np.zeros(0, np.int32), obs,
                      orient=orientation_targets(readings, w, None, along)).d_orient

    assert term(q, axes) == pytest.approx(0.0, abs=1e-12)
    assert term(rolled, axes) == pytest.approx(0.0, abs=1e-12)
    assert term(rolled, None) == pytest.approx(0.3 * (2 - 2 * math.cos(2 * beta)), rel=1e-9)


def test_bad_targets_raise():
    with pytest.raises(EnergyError, match="sensor orientations"):
        orientation_targets(np.zeros((5, 4)), weights(1.0))
    with pytest.raises(EnergyError, match="weights"):
        orientation_targets(random_readings(1), -weights(1.0))
    with pytest.raises(EnergyError, match="whole"):
        orientation_targets(random_readings(1), weights(1.0), [True, False])
    with pytest.raises(EnergyError, match="bone axes"):
        orientation_targets(random_readings(1), weights(1.0), None, np.ones((6, 2)))
    with pytest.raises(EnergyError, match="offsets"):
        bone_axes(np.ones((3, 3)))
    with pytest.raises(ValueError, match="orientation sensors"):
        Tracker(None, None, None, "hdbi",
                TrackerSettings(orient_sensors=("elbow",)))
    with pytest.raises(ValueError, match="orientation sensors"):
        Tracker(None, None, None, "hdbi", TrackerSettings(orient_whole=("knee",)))


# ------------------------------------------------------------------ the solver

def test_zero_weight_or_no_bones_is_bit_identical(scene):
    """Eq. 3 alone, an empty term and a term of zero weights give the same bits."""
    rng = np.random.default_rng(7)
    obs = scene_obs(scene, scene.truth, rng)
    x0 = random_pose(np.random.default_rng(8), scene)
    vis = scene.vis.evaluate(x0)
    some = orientation_targets(random_readings(9), weights(1.0))
    zero = kernel.Orient(*some[:3], np.zeros(len(some.joints)))
    runs = [scene.solver.solve(x0, obs, vis, orient=o)
            for o in (None, orientation_targets(random_readings(9), weights(0.0)), zero)]
    for r in runs[1:]:
        np.testing.assert_array_equal(r.params, runs[0].params)
        np.testing.assert_array_equal(r.history, runs[0].history)
        assert r.energy == runs[0].energy and r.d_orient == 0.0


def test_term_pulls_forearms_towards_the_imus(scene):
    """Forearms bent 35° off, the depth showing the truth: the term brings their
    directions much closer to the measured ones than Eq. 3 alone does in 12 steps."""
    rng = np.random.default_rng(11)
    obs = scene_obs(scene, scene.truth, rng)
    x0 = scene.truth.copy()
    for name in ("LeftForeArm.hinge", "RightForeArm.hinge"):
        x0[DOF_NAMES.index(name)] -= math.radians(35)
    x0 = scene.solver.limit(x0)
    vis = scene.vis.evaluate(x0)
    orient = orientation_targets(measured(scene.pose, scene.truth), weights(0.25))
    arms = [IMU_NAMES.index(n) for n in ARMS]

    def arm_error_deg(x):
        a, b = bone_directions(scene.pose, x)[arms], bone_directions(scene.pose, scene.truth)[arms]
        return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1, 1))).mean()

    plain = scene.solver.solve(x0, obs, vis)
    with_imu = scene.solver.solve(x0, obs, vis, orient=orient)
    assert arm_error_deg(x0) > 20.0
    assert arm_error_deg(with_imu.params) < 0.5 * arm_error_deg(plain.params)
    assert with_imu.d_orient > 0.0


# ------------------------------------------------------------------ the tracker

@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    data = config.data_dir()
    out = tmp_path_factory.mktemp("rec") / "drink.rec"
    synthesize(data / "mocap/cmu_daz/13/13_09.bvh.gz", out, data=data, seed=3, start=1.0,
               seconds=2.0, show_progress=False)
    return out


def track(path, db, variant, settings=TrackerSettings()):
    reader = RecordingReader(path)
    make = tracker_factory(Skeleton.from_meta(reader.meta["actor"]), db, variant,
                           config.data_dir(), settings)
    session, params, states = None, [], []
    for _, _, payload in reader:
        msg = schema.decode(payload)
        if isinstance(msg, schema.ImuBundle) and session is not None:
            session.on_imu(msg)
        elif isinstance(msg, schema.DepthFrame):
            if session is None:
                session = TrackingSession(make(msg.intrinsics()), "test")
            _, result = session.on_depth(msg)
            params.append(result.params.copy())
            states.append(result.state)
    return np.array(params), states


def test_hdbi_without_weight_is_hdb_and_with_weight_differs(recording):
    db = PoseDatabase.build(config.data_dir(), progress=False, clips=DB_CLIPS)
    hdb, states = track(recording, db, "hdb")
    off, _ = track(recording, db, "hdbi", TrackerSettings(orient_weight=0.0))
    on, _ = track(recording, db, "hdbi")
    assert states.count("tracking") > 10   # the alignment was made: the term was in use
    np.testing.assert_array_equal(off, hdb)
    tracking = np.array([s == "tracking" for s in states])
    assert np.array_equal(on[~tracking], hdb[~tracking])  # before t0 no IMU term
    assert not np.array_equal(on[tracking], hdb[tracking])
