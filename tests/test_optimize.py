"""Local pose optimisation (paper Sect. 5) and late fusion (Sect. 7) on a simulated frame:
a mocap pose rendered through the Kinect model, segmented and reduced to extrema as
the pipeline does, recovered from perturbed starts."""
import dataclasses

import numpy as np
import pytest

from mocap_scene import posed_truth
from common.kernels.descent import limit_value
from common.render import render
from common.sim.depth_model import DEPTH_SCALE, DepthSensorModel
from common.skeleton import DOF_NAMES, EVAL_INDEX, LIMITS, N_PARAMS
from common.tracker.energy import EnergyError, Observation, PoseModel, energy, observe
from common.tracker.fusion import fuse
from common.tracker.geodesic import geodesic_extrema
from common.tracker.optimize import Solver, SolverParams
from common.tracker.segmentation import Segmenter
from common.tracker.visibility import VisibilityModel

ROTATIONS = np.arange(6, N_PARAMS)


@dataclasses.dataclass
class Scene:
    truth: np.ndarray
    pose: PoseModel
    vis: VisibilityModel
    solver: Solver
    obs: Observation


@pytest.fixture(scope="module")
def scene() -> Scene:
    rig, pose, truth = posed_truth("cmu_mb/07/07_01.bvh.gz")   # walking
    clean = render(pose.skin(truth), rig.body.tris, rig.intr).depth
    frame = DepthSensorModel().apply(clean, rig.intr, np.random.default_rng(1))
    seg = Segmenter(rig.intr).segment(frame, DEPTH_SCALE)
    ext = geodesic_extrema(seg.mask, seg.points, 50)
    return Scene(truth, pose, VisibilityModel(rig.body, rig.intr), Solver(pose),
                 observe(seg.points, ext.points))


def joint_error(scene, x) -> float:
    """Mean distance (m) of the 16 evaluation joints from the truth's."""
    a, b = scene.pose.joints(x)[0][EVAL_INDEX], scene.pose.joints(scene.truth)[0][EVAL_INDEX]
    return float(np.linalg.norm(a - b, axis=1).mean())


def perturbed(scene, seed, n_joints=6, deg=(10, 15), root_m=0.05):
    rng = np.random.default_rng(seed)
    x = scene.truth.copy()
    picks = rng.choice(ROTATIONS, n_joints, replace=False)
    x[picks] += rng.choice([-1, 1], n_joints) * np.radians(rng.uniform(*deg, n_joints))
    x[:3] += root_m * rng.normal(size=3) / np.sqrt(3)
    x[3:6] += np.radians(3.0) * rng.normal(size=3)
    return scene.solver.limit(x)


def solve(scene, x0, active=None):
    return scene.solver.solve(x0, scene.obs, scene.vis.evaluate(x0), active)


def test_recovers_perturbed_pose(scene):
    before, after = [], []
    for seed in range(4):
        x0 = perturbed(scene, seed)
        res = solve(scene, x0)
        before.append(joint_error(scene, x0))
        after.append(joint_error(scene, res.params))
        assert res.energy < res.start_energy
        assert res.energy == pytest.approx(res.history.min(), rel=0.2)
    before, after = np.array(before), np.array(after)
    assert np.all(after < 0.75 * before), (before, after)
    assert after.mean() < 0.5 * before.mean() and after.mean() < 0.04, (before, after)


def test_tracked_energy_close_to_exact(scene):
    """The solver's energy (walked Eq. 5 correspondences) is a local-minimum version of
    Eq. 3: never below the exact value, and close to it at the result."""
    x0 = perturbed(scene, 10)
    v = scene.vis.evaluate(x0)
    res = scene.solver.solve(x0, scene.obs, v)
    exact = energy(scene.pose, res.params, v.model_vertices, scene.obs, v.surface)
    assert exact.value <= res.energy + 1e-12
    assert res.energy - exact.value < 0.1 * exact.value


def test_stays_inside_limits(scene):
    x0 = perturbed(scene, 5)
    knee = DOF_NAMES.index("LeftLeg.hinge")
    x0[knee] = LIMITS[knee, 0] - 0.5                         # beyond the limit
    res = solve(scene, x0)
    assert np.all(res.params >= LIMITS[:, 0]) and np.all(res.params <= LIMITS[:, 1])
    assert res.params[knee] > LIMITS[knee, 0]                # and it came back inside


def test_full_circle_angles_wrap_others_clamp(scene):
    heading, knee = DOF_NAMES.index("Hips.ry"), DOF_NAMES.index("LeftLeg.hinge")
    x = scene.truth.copy()
    x[heading] = np.pi + 0.1
    x[knee] = LIMITS[knee, 1] + 0.3
    limited = scene.solver.limit(x)
    assert limited[heading] == pytest.approx(-np.pi + 0.1)
    assert limited[knee] == LIMITS[knee, 1]
    assert limit_value(np.pi + 0.1, -np.pi, np.pi, True) == pytest.approx(-np.pi + 0.1)
    assert limit_value(-np.pi - 0.1, -np.pi, np.pi, True) == pytest.approx(np.pi - 0.1)
    assert limit_value(2.0, -1.0, 1.0, False) == 1.0


def test_only_active_params_move(scene):
    x0 = perturbed(scene, 3)
    active = np.array([k for k, n in enumerate(DOF_NAMES) if n.startswith("Left")], np.int32)
    res = solve(scene, x0, active)
    still = np.setdiff1d(np.arange(N_PARAMS), active)
    np.testing.assert_array_equal(res.params[still], x0[still])
    assert np.any(res.params[active] != x0[active])


# ------------------------------------------------------------------ fusion

def test_fusion_picks_lower_energy(scene):
    good = perturbed(scene, 20, n_joints=2, deg=(2, 4), root_m=0.01)
    bad = perturbed(scene, 21, n_joints=10, deg=(25, 35), root_m=0.15)
    v = scene.vis.evaluate(bad)
    for x_db, x_last, winner in ((bad, good, "last"), (good, bad, "db")):
        out = fuse(x_db, x_last, scene.truth, scene.obs, v, scene.solver)
        assert out.which == winner
        assert out.energy == min(r.energy for r in out.results.values())
        np.testing.assert_array_equal(out.params, out.results[winner].params)
        assert set(out.timings) == {"db", "last", "total"}
    first = fuse(good, None, scene.truth, scene.obs, v, scene.solver)
    assert first.which == "db" and set(first.results) == {"db"}


def test_fusion_takes_inactive_params_from_inertial_pose(scene):
    v = scene.vis.evaluate(scene.truth)
    legs_and_body = ("lleg", "rleg", "body")
    hidden_arms = dataclasses.replace(v, visible_parts=legs_and_body,
                                      active=scene.vis.active_params(legs_and_body))
    x_s_db = perturbed(scene, 30, n_joints=20, deg=(5, 10))
    out = fuse(perturbed(scene, 31), perturbed(scene, 32), x_s_db, scene.obs, hidden_arms,
               scene.solver)
    inactive = np.setdiff1d(np.arange(N_PARAMS), hidden_arms.active)
    assert {DOF_NAMES[k] for k in inactive} >= {"LeftForeArm.hinge", "RightForeArm.hinge"}
    np.testing.assert_array_equal(out.params[inactive], x_s_db[inactive])
    for r in out.results.values():    # both hypotheses were scored with those values
        np.testing.assert_array_equal(r.params[inactive], out.params[inactive])

    nothing = dataclasses.replace(v, visible_parts=(), active=np.zeros(0, np.int32))
    out = fuse(scene.truth, scene.truth, x_s_db, scene.obs, nothing, scene.solver)
    assert out.which == "inertial" and np.isnan(out.energy) and not out.results
    np.testing.assert_array_equal(out.params, x_s_db)


def test_bad_settings_raise(scene):
    with pytest.raises(EnergyError, match="refind_every"):
        Solver(scene.pose, SolverParams(refind_every=0))
    with pytest.raises(EnergyError, match="first steps"):
        Solver(scene.pose, SolverParams(step_rot=1.0))
    with pytest.raises(EnergyError, match="active"):
        solve(scene, scene.truth, np.array([N_PARAMS], np.int32))
