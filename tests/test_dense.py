"""The dense generative stage (variant ``dense``): its image kernels against slow
references, its Jacobians against finite differences, its step against a dense numpy
solve, and a held-out real clip tracked end to end."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from common import config, quat
from common.kernels import dense as kernel
from common.kernels.depth_image import depth_normal, feature_transform
from common.render import new_result, render_into
from common.sensors import IMU_NAMES, virtual_sensors
from common.body import BodyModel
from common.skeleton import DOF_NAMES, EVAL_INDEX, JOINTS, N_PARAMS, Skeleton
from common.tracker.database import PoseDatabase
from common.tracker.dense import (TERM_NAMES, DenseImage, DenseParams, DenseSolver,
                                  DenseWeights)
from common.tracker.energy import NO_ORIENTATION, EnergyError, PoseModel, orientation_targets
from common.wire import schema
from common.wire.recording import RecordingReader
from common.tracker.pipeline import TrackerSettings
from mocap_scene import HIPS_Z_M, posed_truth
from stack import STACK_DB_CLIPS
from test_hdbi import recording, track  # noqa: F401 (recording: 13_09, drinking, 2 s)

ALL = np.arange(N_PARAMS, dtype=np.int32)
OFF = dict(model=0.0, silhouette=0.0, data=0.0, orient=0.0, temporal=0.0, limits=0.0,
           hidden=0.0)


# ------------------------------------------------------------------ image kernels

def ft(mask, box=None):
    h, w = mask.shape
    box = np.array([0, h, 0, w] if box is None else box, np.int64)
    near_v, near_u = np.full((h, w), -7, np.int32), np.full((h, w), -7, np.int32)
    n = max(h, w)
    feature_transform(mask, box, near_v, near_u, np.empty((h, w), np.int32),
                      np.empty(n, np.int32), np.empty(n + 1), np.empty(n))
    return near_v, near_u


def test_feature_transform_in_a_window_around_the_mask():
    rng = np.random.default_rng(9)
    mask = np.zeros((60, 90), bool)
    mask[20:35, 30:50] = rng.random((15, 20)) < 0.3
    near_v, near_u = ft(mask, [12, 44, 21, 63])
    v, u = np.mgrid[12:44, 21:63]
    dist = ndimage.distance_transform_edt(~mask)[12:44, 21:63]
    np.testing.assert_allclose(np.hypot(v - near_v[12:44, 21:63], u - near_u[12:44, 21:63]),
                               dist, atol=1e-12)
    outside = np.ones_like(mask)
    outside[12:44, 21:63] = False
    assert (near_v[outside] == -7).all()   # nothing written outside the window


@pytest.mark.parametrize("seed", range(4))
def test_feature_transform_matches_scipy(seed):
    rng = np.random.default_rng(seed)
    mask = ndimage.binary_dilation(rng.random((57, 83)) < 0.01, iterations=int(rng.integers(0, 4)))
    near_v, near_u = ft(mask)
    dist = ndimage.distance_transform_edt(~mask)
    v, u = np.mgrid[0:57, 0:83]
    assert mask[near_v, near_u].all()
    np.testing.assert_allclose(np.hypot(v - near_v, u - near_u), dist, atol=1e-12)


def test_feature_transform_of_an_empty_and_a_full_mask():
    near_v, near_u = ft(np.zeros((5, 7), bool))
    assert (near_v == -1).all() and (near_u == -1).all()
    near_v, near_u = ft(np.ones((5, 7), bool))
    v, u = np.mgrid[0:5, 0:7]
    assert (near_v == v).all() and (near_u == u).all()


def normals_of(z, mask, intr, step, jump):
    """depth_normal at every pixel of ``mask``."""
    out = np.zeros(mask.shape + (3,))
    for v, u in zip(*np.nonzero(mask)):
        out[v, u] = depth_normal(z, mask, float(intr.fx), float(intr.fy), float(intr.cx),
                                 float(intr.cy), int(v), int(u), step, jump)
    return out


def normals_reference(points, mask, step, jump):
    """The same rule, one pixel at a time in numpy."""
    h, w = mask.shape
    out = np.zeros((h, w, 3))
    for v, u in zip(*np.nonzero(mask)):
        p = points[v, u]

        def tangent(dv, du):
            ok = [0 <= v + s * dv < h and 0 <= u + s * du < w and mask[v + s * dv, u + s * du]
                  and abs(points[v + s * dv, u + s * du, 2] - p[2]) <= jump
                  for s in (step, -step)]
            if not any(ok):
                return None
            a = points[v + step * dv, u + step * du] if ok[0] else p
            b = points[v - step * dv, u - step * du] if ok[1] else p
            return a - b
        tu, tv = tangent(0, 1), tangent(1, 0)
        n = np.cross(tu, tv) if tu is not None and tv is not None else np.zeros(3)
        if np.linalg.norm(n) == 0:
            n = -p
        n = n / np.linalg.norm(n)
        out[v, u] = -n if n @ p > 0 else n
    return out


def test_depth_normals_match_the_reference_and_a_plane():
    rig, pose, truth = posed_truth("cmu_daz/13/13_18.bvh.gz")
    image, mask, depth = rendered(rig, pose, truth)
    np.testing.assert_allclose(normals_of(depth, mask, rig.intr, 2, 0.05),
                               normals_reference(image, mask, 2, 0.05), atol=1e-9)
    # A plane tilted 30° about the vertical: every normal is the plane's.
    intr = rig.intr
    n = np.array([np.sin(np.radians(30)), 0.0, -np.cos(np.radians(30))])
    rays = intr.back_project(np.ones((intr.height, intr.width)))
    plane = rays * ((2.5 * n[2]) / (rays @ n))[..., None]   # through (0, 0, 2.5 m)
    full = np.ones(plane.shape[:2], bool)
    got = normals_of(np.ascontiguousarray(plane[..., 2]), full, intr, 2, 0.05)
    np.testing.assert_allclose(got.reshape(-1, 3), np.broadcast_to(n, (plane[..., 0].size, 3)),
                               atol=1e-9)


# ------------------------------------------------------------------ Jacobians and the step

def rendered(rig, pose, params):
    """The tracker mesh in pose ``params`` as the camera sees it: points (H, W, 3), mask."""
    out = render_into(new_result(rig.intr), pose.skin(params), rig.body.model.tris.astype(np.int32),
                      rig.intr)
    mask = out.depth > 0
    return np.ascontiguousarray(rig.intr.back_project(out.depth)), mask, out.depth


@dataclasses.dataclass
class Scene:
    rig: object
    pose: object
    truth: np.ndarray
    image: kernel.Image
    start: np.ndarray


@pytest.fixture(scope="module")
def scene():
    rig, pose, truth = posed_truth("cmu_daz/13/13_18.bvh.gz")   # boxing
    points, mask, depth_m = rendered(rig, pose, truth)
    dense = DenseImage(rig.intr)
    pixels = np.flatnonzero(mask.reshape(-1)).astype(np.int32)
    # A wall 1.5 m behind the hips: the silhouette's evidence is background measured.
    depth = np.where(mask, np.round(depth_m * 1e3), (HIPS_Z_M + 1.5) * 1e3).astype(np.uint16)
    image = dense.observe(mask, points.reshape(-1, 3)[pixels], pixels, depth, 1e-3)
    rng = np.random.default_rng(5)
    start = truth.copy()
    start[:3] += [0.03, -0.02, 0.04]
    start[6:] += rng.normal(0, 0.08, N_PARAMS - 6)
    return Scene(rig, pose, truth, image, start)


def solver_with(scene, **weights):
    return DenseSolver(scene.pose, scene.rig.intr,
                       DenseParams(weights=DenseWeights(**{**OFF, **weights})))


def built(solver, x, image, orient=None, prior=None):
    s, w = solver, solver.work
    orient = orient if orient is not None else NO_ORIENTATION
    has_prior = prior is not None
    energy = kernel.build(s.model.rig, s.surface, image, orient,
                          prior if has_prior else np.zeros(N_PARAMS), has_prior, s._lo, s._hi,
                          s._wrap, s.terms, s.limit(x), w, w.h, w.b, w.terms)
    return energy, w.h.copy(), w.b.copy()


def fd_vertex(pose, x, eps=1e-6):
    """∂v/∂θ of every vertex by central differences: (P, V, 3)."""
    out = np.empty((N_PARAMS, pose.n_vertices, 3))
    for c in range(N_PARAMS):
        d = np.zeros(N_PARAMS)
        d[c] = eps
        out[c] = (pose.skin(x + d) - pose.skin(x - d)) / (2 * eps)
    return out


def assert_equations_match_finite_differences(scene, solver, x, image):
    """The build's normal equations against its logged rows, differentiated numerically."""
    _, h, b = built(solver, x, image)
    w = solver.work
    n = int(w.n_rows[0])
    assert 50 < n <= len(w.row_vertex)
    dv = fd_vertex(scene.pose, x)
    rows = np.einsum("pri,ri->rp", dv[:, w.row_vertex[:n]], w.row_g[:n])   # (R, P)
    r, wt = w.row_rw[:n, 0], w.row_rw[:n, 1]
    np.testing.assert_allclose(h, rows.T @ (wt[:, None] * rows), rtol=1e-5,
                               atol=1e-6 * np.abs(h).max())
    np.testing.assert_allclose(b, rows.T @ (wt * r), rtol=1e-5, atol=1e-6 * np.abs(b).max())


@pytest.mark.parametrize("terms", [dict(model=1.0), dict(silhouette=1.0), dict(data=1.0),
                                   dict(model=1.0, silhouette=0.5, data=2.0)])
def test_normal_equations_match_finite_differences(scene, terms):
    solver = solver_with(scene, **terms)
    assert_equations_match_finite_differences(scene, solver, solver.limit(scene.start),
                                              scene.image)


def nearest_by_brute_force(work, q, fx, fy, cx, cy, reach):
    """The seen vertex nearest to q among the front-most splats of every z-buffer cell
    within round(reach / cell) cells of q's own (1 to MAX_WINDOW); -1 if none."""
    h, w = work.zid.shape
    scale = w / (2 * cx + 1)
    u = int(np.floor((cx - fx * q[0] / q[2] + 0.5) * scale))
    v = int(np.floor((cy - fy * q[1] / q[2] + 0.5) * scale))
    if not (0 <= u < w and 0 <= v < h):
        return -1, 0
    r = int(np.clip(round(reach / ((2 * cx + 1) / w * q[2] / fx)), 1, kernel.MAX_WINDOW))
    ids = work.zid[max(v - r, 0):v + r + 1, max(u - r, 0):u + r + 1].ravel()
    ids = ids[ids >= 0]
    ids = ids[work.visible[ids]]
    if not len(ids):
        return -1, r
    return int(ids[np.argmin(((work.verts[ids] - q) ** 2).sum(axis=1))]), r


def test_data_association_matches_a_brute_force_search(scene):
    """Each sample's vertex (the projective ring search with its early stop) is the nearest
    seen vertex of the window a brute-force search over the z-buffer's cells finds, at
    the person's depth and nearer the camera, where the window spans more cells."""
    solver = solver_with(scene, data=1.0)
    built(solver, solver.limit(scene.start), scene.image)
    w, im, reach = solver.work, scene.image, solver.params.data_reach
    rng = np.random.default_rng(11)
    pts = im.samples[rng.choice(len(im.samples), 300, replace=False)]
    pts = np.concatenate([pts, pts[:100] * 0.5, pts[:100] * 0.25])
    windows = set()
    for q in np.ascontiguousarray(pts):
        got = kernel._nearest_in_window(w.zid, w.visible, w.verts, q, im.fx, im.fy, im.cx,
                                        im.cy, reach)
        want, r = nearest_by_brute_force(w, q, im.fx, im.fy, im.cx, im.cy, reach)
        windows.add(r)
        assert got == want
    assert len(windows) >= 3   # the window follows the depth


def unexplained_samples(scene, solver, x, n=150):
    """Points at least 0.2 m from every vertex seen in pose x and within 0.5 m of a
    hidden one (facing the camera, behind another part): samples no seen vertex
    explains.  Returns them and the hidden vertices' positions."""
    built(solver, x, scene.image)
    w, sub = solver.work, solver.surface.subset
    seen = w.verts[sub[w.visible[sub]]]
    hidden = w.verts[sub[w.facing[sub] & ~w.visible[sub]]]
    assert len(hidden) > 10
    rng = np.random.default_rng(3)
    cand = hidden[rng.integers(len(hidden), size=20 * n)] + rng.normal(0, 0.25, (20 * n, 3))
    far = cKDTree(seen).query(cand)[0] > 0.2
    near = cKDTree(hidden).query(cand)[0] < 0.5
    pts = cand[far & near & (cand[:, 2] > 0.5)][:n]
    assert len(pts) == n
    return np.ascontiguousarray(pts), hidden


def test_hidden_pull_matches_a_kd_tree_reference(scene):
    """Samples no seen vertex explains: the data term's outlier price each, and the hidden
    term ρ(d/σ_hidden) of the distance d to the nearest hidden vertex (1 beyond the gate)."""
    solver = solver_with(scene, data=1.0, hidden=2.0)
    x = solver.limit(scene.start)
    pts, hidden = unexplained_samples(scene, solver, x)
    built(solver, x, scene.image._replace(samples=pts))
    wts = solver.params.weights
    d = cKDTree(hidden).query(pts)[0]
    s2 = (d / wts.sigma_hidden) ** 2
    rho = np.where(d <= wts.gate_hidden, s2 / (1 + s2), 1.0)
    terms = dict(zip(TERM_NAMES, solver.work.terms))
    assert terms["data"] == pytest.approx(1.0)
    assert terms["hidden"] == pytest.approx(wts.hidden * rho.mean(), rel=1e-12)
    off = solver_with(scene, data=1.0)
    built(off, x, scene.image._replace(samples=pts))
    assert off.work.terms[TERM_NAMES.index("hidden")] == 0.0


def test_hidden_pull_rows_match_finite_differences(scene):
    solver = solver_with(scene, data=1.0, hidden=1.0)
    x = solver.limit(scene.start)
    pts, _ = unexplained_samples(scene, solver, x)
    image = scene.image._replace(samples=np.concatenate([scene.image.samples, pts]))
    assert_equations_match_finite_differences(scene, solver, x, image)
    w = solver.work
    pulled = ~w.visible[w.row_vertex[:int(w.n_rows[0])]]
    assert pulled.sum() >= 3   # three rows (one per axis) for each pulled vertex


def test_scoring_without_rows_gives_the_same_energies(scene):
    """The solve's last trial is scored without building equations."""
    solver = solver_with(scene, model=1.0, silhouette=0.5, data=2.0, temporal=0.1, limits=1.0)
    s, w = solver, solver.work
    x = solver.limit(scene.start)
    full, _, _ = built(solver, x, scene.image, prior=scene.truth)
    terms = w.terms.copy()
    scored = kernel.build(s.model.rig, s.surface, scene.image, NO_ORIENTATION, scene.truth, True,
                          s._lo, s._hi, s._wrap, s.terms, x, w, w.h, w.b, w.terms, False)
    assert scored == full
    np.testing.assert_array_equal(w.terms, terms)


def test_orientation_rows_match_finite_differences(scene):
    solver = solver_with(scene, orient=1.0)
    readings = virtual_sensors(scene.pose.joints(scene.truth)[1][None])[0]
    orient = orientation_targets(readings, np.ones(len(IMU_NAMES)), np.ones(len(IMU_NAMES), bool))
    x = solver.limit(scene.start)

    def residuals(p):
        rot = scene.pose.joints(p)[1]
        return (quat.rotate(rot[orient.joints], orient.local) - orient.targets).reshape(-1)
    eps = 1e-6
    jac = np.stack([(residuals(x + eps * e) - residuals(x - eps * e)) / (2 * eps)
                    for e in np.eye(N_PARAMS)], axis=1)
    energy, h, b = built(solver, x, scene.image, orient)
    scale = 1.0 / (len(orient.joints) * solver.params.weights.sigma_orient ** 2)
    np.testing.assert_allclose(h, scale * jac.T @ jac, atol=1e-7 * np.abs(h).max())
    np.testing.assert_allclose(b, scale * jac.T @ residuals(x), atol=1e-7 * np.abs(b).max())
    assert energy == pytest.approx(scale * residuals(x) @ residuals(x))


def test_damped_step_matches_numpy():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(N_PARAMS, 60))
    h = a @ a.T
    b = rng.normal(size=N_PARAMS)
    active = np.sort(rng.choice(N_PARAMS, 30, replace=False)).astype(np.int32)
    step = np.empty(N_PARAMS)
    assert kernel.damped_step(h, b, active, 0.1, step)
    sub = h[np.ix_(active, active)]
    damped = sub + np.diag(0.1 * np.diag(sub) + 1e-9 * np.diag(sub).max() + 1e-12)
    expected = np.zeros(N_PARAMS)
    expected[active] = -np.linalg.solve(damped, b[active])
    np.testing.assert_allclose(step, expected, rtol=1e-9, atol=1e-12)
    assert not kernel.damped_step(-h, b, active, 0.0, step)


def test_solve_lowers_the_energy_and_approaches_the_truth(scene):
    solver = DenseSolver(scene.pose, scene.rig.intr)
    out = solver.solve(scene.start, scene.image, ALL)
    assert out.energy < out.start_energy
    assert np.all(np.diff(out.history) <= 0)

    def error(x):
        return np.linalg.norm(scene.pose.joints(x)[0][EVAL_INDEX]
                              - scene.pose.joints(scene.truth)[0][EVAL_INDEX], axis=1).mean()
    assert error(out.params) < 0.5 * error(scene.start)


def test_more_iterations_than_the_settings_fit_the_history(scene):
    """Regression: a solve asked for more iterations than its settings' (the mounting
    estimate's re-fit asks 6 of a 3-iteration solver) wrote past the history buffer
    and aborted the process."""
    solver = DenseSolver(scene.pose, scene.rig.intr)
    long = solver.solve(scene.start, scene.image, ALL, n_iter=solver.params.n_iter + 5)
    assert len(long.history) == solver.params.n_iter + 6
    assert np.all(np.diff(long.history) <= 0)
    short = solver.solve(scene.start, scene.image, ALL)
    assert len(short.history) == solver.params.n_iter + 1 and long.energy <= short.energy


def test_every_weight_zero_leaves_the_start(scene):
    """With every weight zero the dense stage is the lookups alone: the fused pose is the
    start the tie rule picks (X^DB), as documented in docs/tracker_stages.md."""
    solver = solver_with(scene)
    out = solver.solve(scene.start, scene.image, ALL)
    assert out.energy == 0.0
    np.testing.assert_array_equal(out.params, solver.limit(scene.start))


def test_late_fusion_takes_the_inertial_hit_as_a_third_start_when_asked(scene):
    """Before t0 the dense fusion solves X^DB (the optical hit), X^last and X_S^DB (the
    inertial hit) and keeps the lowest energy; without ``inertial_start`` X_S^DB only
    fills the inactive parameters."""
    from common.tracker.fusion import fuse_dense
    solver = DenseSolver(scene.pose, scene.rig.intr)
    far = scene.start.copy()
    far[6:] += 0.4
    two = fuse_dense(far, far, scene.start, scene.image, ALL, solver)
    assert set(two.results) == {"db", "last"}
    three = fuse_dense(far, far, scene.start, scene.image, ALL, solver, inertial_start=True)
    assert set(three.results) == {"db", "last", "inertial"} and three.which == "inertial"
    assert three.energy == min(r.energy for r in three.results.values()) < two.energy
    np.testing.assert_array_equal(three.params, three.results["inertial"].params)


def _arm_columns(side):
    from common.tracker.fusion import ARMS
    return next(cols for name, cols, _ in ARMS if name == f"last+{side}")


def test_an_arm_start_is_the_last_pose_with_one_arm_of_the_database_pose(scene):
    """Per arm whose elbow or hand the swap moves past the gate, X^last with that
    arm's parameters (upper arm down) from X^DB; nearer swaps are left out."""
    from common.tracker.fusion import arm_starts
    joints = lambda x: scene.pose.joints(x)[0]
    larm, rarm = _arm_columns("larm"), _arm_columns("rarm")
    assert {DOF_NAMES[c].split(".")[0] for c in larm} == {"LeftArm", "LeftForeArm"}
    db = scene.truth.copy()
    db[larm] += 0.8                      # the left arm far off, the right one a little
    db[rarm] += 0.02
    out = arm_starts(scene.truth, db, joints, 0.15)
    assert list(out) == ["last+larm"]
    expected = scene.truth.copy()
    expected[larm] = db[larm]
    np.testing.assert_array_equal(out["last+larm"], expected)
    assert list(arm_starts(scene.truth, db, joints, 0.0)) == ["last+larm", "last+rarm"]
    assert arm_starts(scene.truth, scene.truth, joints, 0.0) == {}


def _arm_swap_scene(scene):
    """X^last with its left arm far off, X^DB with that arm right and the body off,
    and the arm starts of the two."""
    from common.tracker.fusion import arm_starts
    larm = _arm_columns("larm")
    last = scene.truth.copy()
    last[larm] += 1.0
    db = scene.truth.copy()
    body = np.setdiff1d(np.arange(6, N_PARAMS), larm)
    db[body] += np.random.default_rng(3).normal(0, 0.3, len(body))
    return last, db, arm_starts(last, db, lambda x: scene.pose.joints(x)[0], 0.15)


def test_late_fusion_takes_an_arm_of_the_database_pose(scene):
    """X^last with its left arm far off, X^DB with that arm right and the body off:
    neither whole start fits, the arm start does, and late fusion keeps it."""
    from common.tracker.fusion import fuse_dense
    solver = DenseSolver(scene.pose, scene.rig.intr)
    last, db, arms = _arm_swap_scene(scene)
    assert "last+larm" in arms
    plain = fuse_dense(db, last, db, scene.image, ALL, solver)
    fused = fuse_dense(db, last, db, scene.image, ALL, solver, extra=arms)
    assert fused.which == "last+larm" and fused.energy < plain.energy

    def error(x):
        return np.linalg.norm(scene.pose.joints(x)[0][EVAL_INDEX]
                              - scene.pose.joints(scene.truth)[0][EVAL_INDEX], axis=1).mean()
    assert error(fused.params) < 0.5 * error(plain.params)


def test_a_screened_start_goes_on_only_when_it_is_ahead_of_the_last_pose(scene):
    """Screened, an extra start that fits better than X^last after ``screen``
    iterations is solved in full and wins as it does unscreened; one that fits worse
    is dropped after them (absent from the results), whatever it might have reached."""
    from common.tracker.fusion import fuse_dense
    solver = DenseSolver(scene.pose, scene.rig.intr)
    last, db, good = _arm_swap_scene(scene)
    for k in (0, 1):
        fused = fuse_dense(db, last, db, scene.image, ALL, solver, extra=good, screen=k)
        assert fused.which == "last+larm"
        assert len(fused.results["last+larm"].history) - 1 == solver.params.n_iter - k
    worse = scene.truth.copy()
    worse[_arm_columns("larm")] += 1.5
    near = fuse_dense(db, scene.truth, db, scene.image, ALL, solver,
                      extra={"last+larm": worse}, screen=1)
    assert set(near.results) == {"db", "last"} and near.which == "last"
    # Without X^last nothing is screened against: the start is solved like any other.
    alone = fuse_dense(db, None, db, scene.image, ALL, solver, extra={"x": worse}, screen=1)
    assert set(alone.results) == {"db", "x"}


def test_the_choice_reads_the_temporal_term_robust(scene):
    """Late fusion's choice energy is the solve's energy with its quadratic temporal
    term (the kernel's, at the result) replaced by λ_t/P Σ ρ(d_k/σ_k), parameter by
    parameter (a slow loop here); a start far from the prediction pays at most λ_t."""
    solver = DenseSolver(scene.pose, scene.rig.intr)
    w = solver.params.weights
    prior = scene.truth.copy()
    far = scene.truth.copy()
    far[_arm_columns("larm")] += 1.5
    for x0 in (scene.start, far):
        r = solver.solve(x0, scene.image, ALL, prior=prior)
        robust = quadratic = 0.0
        for k in range(N_PARAMS):
            turn = np.isfinite(solver._lo[k])
            d = r.params[k] - prior[k]
            d = (d + np.pi) % (2 * np.pi) - np.pi if turn else d
            s2 = (d / (w.sigma_rot if turn else w.sigma_trans)) ** 2
            robust += w.temporal / N_PARAMS * s2 / (1 + s2)
            quadratic += w.temporal / N_PARAMS * s2
        assert r.terms["temporal"] == pytest.approx(quadratic, rel=1e-9)
        choice = solver.choice_energy(r, prior)
        assert choice == pytest.approx(r.energy - quadratic + robust, rel=1e-9)
        assert choice - (r.energy - r.terms["temporal"]) <= w.temporal
    assert solver.choice_energy(r, None) == r.energy
    # The starts of one frame are chosen by it: X^last far off the prediction's arm
    # (the prediction followed it) loses to a start with the right arm, whose
    # quadratic temporal term alone would have kept it out.
    from common.tracker.fusion import fuse_dense
    fused = fuse_dense(far, far, far, scene.image, ALL, solver, prior=far,
                       extra={"last+larm": scene.truth})
    good, bad = fused.results["last+larm"], fused.results["last"]
    assert good.energy > bad.energy   # the quadratic term would keep X^last
    assert fused.which == "last+larm"
    assert solver.choice_energy(good, far) < solver.choice_energy(bad, far)


def test_threaded_solves_equal_the_sequential_ones(scene):
    """Starts solved at once on threads (each with its own buffers and normal cache)
    give the poses and energies of solving them one after another, bit for bit."""
    from common.tracker.dense import ThreadedSolver
    rng = np.random.default_rng(8)
    starts = [scene.start + np.r_[np.zeros(6), rng.normal(0, 0.05, N_PARAMS - 6)]
              for _ in range(3)]
    alone = DenseSolver(scene.pose, scene.rig.intr).solve_each(starts, scene.image, ALL)
    threaded = ThreadedSolver(DenseSolver(scene.pose, scene.rig.intr), 2)
    for _ in range(2):   # the second round reads the normals the first one cached
        together = threaded.solve_each(starts, scene.image, ALL)
        for a, b in zip(alone, together):
            np.testing.assert_array_equal(a.params, b.params)
            assert a.energy == b.energy and a.terms == b.terms
    with pytest.raises(EnergyError, match="2 threads"):
        ThreadedSolver(DenseSolver(scene.pose, scene.rig.intr), 1)


# ------------------------------------------------------------------ end to end

def test_a_held_out_clip_tracks_end_to_end(recording):
    """13_09 (drinking) is in none of the database's clips."""
    db = PoseDatabase.build(config.data_dir(), clips=STACK_DB_CLIPS, progress=False)
    params, states = track(recording, db, "dense")
    assert states.count("tracking") > 40
    truth = [schema.decode(p) for _, _, p in RecordingReader(recording)]
    truth = [m for m in truth if getattr(m, "type", None) == "truth"]
    reader = RecordingReader(recording)
    pose = PoseModel(BodyModel.load("tracker").fit(Skeleton.from_meta(reader.meta["actor"])))
    assert len(truth) == len(params) and truth[0].joints == JOINTS
    err = np.array([np.linalg.norm(pose.joints(p)[0][EVAL_INDEX] - t.position[EVAL_INDEX],
                                   axis=1).mean() for p, t in zip(params, truth)])
    tracking = np.array(states) == "tracking"
    # 44 mm here with this small database of dance clips (7 mm in the benchmark's)
    assert err[tracking].mean() < 0.06


def test_the_tracker_solves_arm_starts_only_when_asked(recording):
    """``DenseParams.arm_starts`` reaches late fusion after t0: "all" (and no gate)
    fuses frames from "last+larm" / "last+rarm" starts too, "off" never, "screened"
    (the default) in the frames where one is below X^last after an iteration."""
    from common.tracker.factory import tracker_factory
    from common.tracker.session import TrackingSession
    db = PoseDatabase.build(config.data_dir(), clips=STACK_DB_CLIPS, progress=False)
    reader = RecordingReader(recording)
    actor = Skeleton.from_meta(reader.meta["actor"])

    def starts(params):
        make = tracker_factory(actor, db, "dense", config.data_dir(),
                               TrackerSettings(dense=params))
        session, seen = None, []
        for _, _, payload in reader:
            msg = schema.decode(payload)
            if isinstance(msg, schema.ImuBundle) and session is not None:
                session.on_imu(msg)
            elif isinstance(msg, schema.DepthFrame):
                session = session or TrackingSession(make(msg.intrinsics()), "test")
                _, result = session.on_depth(msg)
                fusion = result.trace.fusion
                seen.append((result.state, set(fusion.results) if fusion else set()))
        return seen

    arms = {"last+larm", "last+rarm"}
    cones = {"last+larm-cone", "last+rarm-cone"}   # the forearm cone's proposals
    on = starts(DenseParams(arm_starts="all", arm_gate=0.0))
    assert any(arms <= s for state, s in on if state == "tracking")
    assert any(cones & s for state, s in on if state == "tracking")
    assert not any((arms | cones) & s for state, s in on if state != "tracking")   # after t0
    assert not any((arms | cones) & s for _, s in starts(DenseParams(arm_starts="off")))
    assert not any(cones & s for _, s in starts(DenseParams(arm_starts="all",
                                                              arm_search=False)))
    # Screened: some frames keep an arm start, most let them go.
    kept = [len(arms & s) for state, s in starts(DenseParams(arm_gate=0.0))
            if state == "tracking"]
    assert 0 < sum(kept) < len(arms) * len(kept) / 2


def test_dense_settings_are_checked(scene):
    with pytest.raises(EnergyError, match="sigma_model"):
        DenseSolver(scene.pose, scene.rig.intr,
                    DenseParams(weights=DenseWeights(sigma_model=0.0)))
    with pytest.raises(EnergyError, match="n_iter"):
        DenseSolver(scene.pose, scene.rig.intr, DenseParams(n_iter=-1))
    with pytest.raises(EnergyError, match="arm_gate"):
        DenseSolver(scene.pose, scene.rig.intr, DenseParams(arm_gate=-0.1))
    with pytest.raises(EnergyError, match="arm_starts in"):
        DenseSolver(scene.pose, scene.rig.intr, DenseParams(arm_starts=True))
    with pytest.raises(EnergyError, match="arm_search"):
        DenseSolver(scene.pose, scene.rig.intr, DenseParams(arm_search="on"))
    with pytest.raises(EnergyError, match="screen_iter"):
        DenseSolver(scene.pose, scene.rig.intr, DenseParams(screen_iter=4))
    assert TrackerSettings().dense == DenseParams()
