"""The arm proposals from a forearm IMU's cone (common.tracker.arm_search)."""
from __future__ import annotations

import numpy as np
import pytest

from common.skeleton import INDEX, N_PARAMS
from common.tracker import arm_search
from common.tracker.arm_search import ALONG, ARMS, BENDS, ROLLS, SLACK
from mocap_scene import posed_truth
from test_dense import rendered

LEFT = ARMS[0]


@pytest.fixture(scope="module")
def boxer():
    """Boxing at 1.5 s: the rig, its pose model, the truth and its depth and mask."""
    rig, pose, truth = posed_truth("cmu_daz/13/13_18.bvh.gz")
    _, mask, depth_m = rendered(rig, pose, truth)
    return rig, pose, truth, depth_m, mask


def _forearm_direction(pose, x, arm=LEFT):
    p = pose.joints(x)[0]
    d = p[arm.hand] - p[arm.elbow]
    return d / np.linalg.norm(d)


def test_aim_puts_the_upper_arm_and_the_forearm_where_asked(boxer):
    """For directions across the arm's range, ``aim`` points the upper arm along u
    and the forearm along d (the hinge's angle solved for their bend), and leaves the
    rest of X as it was."""
    rig, pose, truth, _, _ = boxer
    offsets = rig.body.actor.offsets
    rng = np.random.default_rng(4)
    for _ in range(20):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        bend = rng.uniform(0.2, 2.4)
        side = np.cross(d, rng.normal(size=3))
        side /= np.linalg.norm(side)
        u = np.cos(bend) * d + np.sin(bend) * side
        for arm in ARMS:
            x = arm_search.aim(truth, arm, u, d, lambda p: pose.joints(p)[1], offsets)
            p = pose.joints(x)[0]
            up = (p[arm.elbow] - p[arm.arm]) / np.linalg.norm(p[arm.elbow] - p[arm.arm])
            np.testing.assert_allclose(up, u, atol=1e-6)
            np.testing.assert_allclose(_forearm_direction(pose, x, arm), d, atol=0.02)
            kept = np.setdiff1d(np.arange(N_PARAMS), [*arm.cols, arm.hinge])
            np.testing.assert_array_equal(x[kept], truth[kept])


def test_the_cone_keeps_the_forearm_and_samples_every_bend_and_roll():
    shoulder = np.array([0.1, 0.3, 2.5])
    d = np.array([0.0, -0.6, -0.8])
    u, points = arm_search.cone_points(shoulder, d, 0.28, 0.25, np.array([1.0, 0.0, 0.0]))
    assert u.shape == (len(BENDS) * len(ROLLS), 3)
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0)
    np.testing.assert_allclose(np.sort(np.unique(np.round(np.arccos(u @ d), 9))),
                               BENDS, atol=1e-9)
    elbow, hand = points[:, list(ALONG).index(1.0)], points[:, -1]
    np.testing.assert_allclose(elbow, shoulder + 0.28 * u)
    np.testing.assert_allclose(hand, elbow + 0.25 * d)
    # A seed along d still gives a cone.
    u2, _ = arm_search.cone_points(shoulder, d, 0.28, 0.25, d)
    np.testing.assert_allclose(np.arccos(np.clip(u2 @ d, -1, 1)).reshape(len(BENDS), -1),
                               np.repeat(BENDS[:, None], len(ROLLS), axis=1), atol=1e-9)


def _support_reference(points, z, mask, intr):
    out = []
    for cand in points.reshape(-1, points.shape[-2], 3):
        score = 0
        for p in cand:
            if p[2] <= 0:
                score -= 2
                continue
            u, v = np.rint(intr.project(p)).astype(int)
            if not (0 <= u < intr.width and 0 <= v < intr.height):
                score -= 2
            elif z[v, u] > 0 and p[2] < z[v, u] - SLACK:
                score -= 2
            elif mask[v, u] and abs(p[2] - z[v, u]) <= SLACK:
                score += 1
        out.append(score)
    return np.array(out).reshape(points.shape[:-2])


def test_support_equals_a_point_by_point_reference(boxer):
    rig, _, _, depth_m, mask = boxer
    z = depth_m.copy()
    z[~mask] = 4.0      # background behind the person
    z[:40] = 0.0        # and a band without measurements
    rng = np.random.default_rng(9)
    points = np.column_stack([rng.uniform(-1.2, 1.2, 400), rng.uniform(-1.0, 1.2, 400),
                              rng.uniform(1.5, 4.5, 400)]).reshape(100, 4, 3)
    points[::7, 0, 2] = -0.5   # behind the camera
    points[::9, 1, 2] = 0.0    # at its centre
    np.testing.assert_array_equal(arm_search.support(points, z, mask, rig.intr),
                                  _support_reference(points, z, mask, rig.intr))


def test_a_wrong_arm_gets_a_proposal_near_the_truth(boxer):
    """X^last with the left arm held straight along the forearm's true direction
    (the sensor agrees, the elbow and hand are far off): the proposal, read off the
    rendered truth with the true forearm rotations as the IMUs' readings, bends the
    arm back near the truth's; X^last's right arm, already where the data put it,
    gets none."""
    rig, pose, truth, depth_m, mask = boxer
    offsets = rig.body.actor.offsets
    rot = lambda p: pose.joints(p)[1]   # noqa: E731
    d = _forearm_direction(pose, truth)
    last = arm_search.aim(truth, LEFT, d, d, rot, offsets)     # straight
    forearms = rot(truth)[[a.elbow for a in ARMS]]
    got = arm_search.propose(last, forearms, lambda p: pose.joints(p)[0], rot, offsets,
                             np.where(mask, depth_m, 4.0), mask, rig.intr)
    assert set(got) == {LEFT.name}
    tru, bad, new = (pose.joints(x)[0] for x in (truth, last, got[LEFT.name]))
    hand = INDEX["LeftHand"]
    assert np.linalg.norm(new[hand] - tru[hand]) < 0.5 * np.linalg.norm(bad[hand] - tru[hand])
    assert np.linalg.norm(new[LEFT.elbow] - tru[LEFT.elbow]) < 0.12
    # No reading for an arm: no proposal for it.
    forearms[0] = np.nan
    assert arm_search.propose(last, forearms, lambda p: pose.joints(p)[0], rot, offsets,
                              np.where(mask, depth_m, 4.0), mask, rig.intr) == {}
