"""Pose prediction: the velocities the tracker sends and the client's extrapolation."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from clients.api import Pose
from common import quat
from common.prediction import MAX_GAP_S, extrapolate, joint_velocities, smoothed
from common.skeleton import JOINTS, PARENTS
from common.wire import schema

rng = np.random.default_rng(8)


def test_a_constant_motion_is_predicted_exactly():
    p0 = rng.normal(size=(5, 3))
    q0 = quat.normalize(rng.normal(size=(5, 4)))
    v = rng.normal(size=(5, 3))
    w = rng.normal(0, 2.0, size=(5, 3))
    dt = 1 / 30
    p1, q1 = extrapolate(p0, q0, v, w, dt)
    got_v, got_w = joint_velocities(p0, q0, 0.0, p1, q1, dt)
    np.testing.assert_allclose(got_v, v, atol=1e-9)
    np.testing.assert_allclose(got_w, w, atol=1e-9)
    # ... and 20 ms later it is where the motion goes: against scipy's rotations
    p2, q2 = extrapolate(p1, q1, got_v, got_w, 0.02)
    np.testing.assert_allclose(p2, p0 + v * (dt + 0.02), atol=1e-9)
    expected = Rotation.from_rotvec(w * (dt + 0.02)) * Rotation.from_quat(q0[:, [1, 2, 3, 0]])
    np.testing.assert_allclose(np.abs(np.sum(q2 * expected.as_quat()[:, [3, 0, 1, 2]], axis=1)),
                               1.0, atol=1e-9)


def test_no_velocity_across_a_gap_or_a_repeated_stamp():
    p, q = np.zeros((2, 3)), np.tile(quat.IDENTITY, (2, 1))
    assert joint_velocities(p, q, 1.0, p, q, 1.0) is None
    assert joint_velocities(p, q, 1.0, p, q, 1.0 + MAX_GAP_S + 0.01) is None
    before = (np.ones((2, 3)), np.zeros((2, 3)))
    now = (np.full((2, 3), 3.0), np.ones((2, 3)))
    v, w = smoothed(before, now, 0.5)
    np.testing.assert_allclose(v, 2.0)
    np.testing.assert_allclose(w, 0.5)
    assert smoothed(None, now) is now and smoothed(before, None) is None


def _pose(t, velocity=None, angular=None, seq=0):
    n = len(JOINTS)
    return schema.PoseMessage(type="pose", source="trk", seq=seq, t=t, t_pub=t,
                              joints=JOINTS, parents=PARENTS, position=np.zeros((n, 3)),
                              rotation=np.tile(quat.IDENTITY, (n, 1)), state="tracking",
                              lookup="optical", velocity=velocity, angular_velocity=angular)


def test_velocities_survive_the_wire_and_older_senders_have_none():
    n = len(JOINTS)
    v, w = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    back = schema.decode_pose(schema.encode(_pose(5.0, v, w)))
    np.testing.assert_allclose(back.velocity, v)
    np.testing.assert_allclose(back.angular_velocity, w)
    old = schema.decode_pose(schema.encode(_pose(5.0)))
    assert old.velocity is None and old.angular_velocity is None
    with pytest.raises(schema.SchemaError):
        _pose(5.0, np.full((n, 3), np.nan), w)


def test_the_client_predicts_at_a_display_time():
    n = len(JOINTS)
    v = np.tile([0.5, 0.0, -1.0], (n, 1))
    w = np.tile([0.0, np.pi, 0.0], (n, 1))           # half a turn a second about +y
    pose = Pose(_pose(10.0, v, w), 10.01)
    p, q = pose.predicted_at(10.02)
    np.testing.assert_allclose(p, v * 0.02)
    assert quat.angle_between(q[0], quat.from_axis_angle([0, 1, 0], np.pi * 0.02)) < 1e-9
    still = Pose(_pose(10.0), 10.01)                  # a sender without velocities
    np.testing.assert_array_equal(still.predict(0.04)[0], still.positions)


def test_the_tracking_session_sends_velocities_from_its_poses():
    from common.tracker.session import TrackingSession

    class Result:
        def __init__(self, x, state="tracking"):
            self.positions = np.tile([x, 0.0, 2.0], (len(JOINTS), 1))
            self.rotations = np.tile(quat.IDENTITY, (len(JOINTS), 1))
            self.state, self.lookup, self.visibility = state, "optical", {}
            self.energy, self.imu_missing = None, ()

    session = TrackingSession(tracker=None, source="trk", clock=lambda: 0.0)
    first = session.message(Result(0.0), 1.0)
    second = session.message(Result(0.1), 1.1)        # 1 m/s along x
    lost = session.message(Result(0.1, "lost"), 1.2)
    after = session.message(Result(0.5), 1.3)         # no velocity across a lost pose
    assert first.velocity is None and lost.velocity is None and after.velocity is None
    np.testing.assert_allclose(second.velocity, np.tile([1.0, 0.0, 0.0], (len(JOINTS), 1)))
