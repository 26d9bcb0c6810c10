"""The IMU mounting estimate (common.tracker.mounting) on readings made by the
synthetic IMU model's own formula, and the tracker reading through it."""
from __future__ import annotations

import numpy as np
import pytest

from common import quat
from common.sensors import BONE_AXIS, IMU_NAMES, MOUNTS
from common.sim.imu_model import W_CAMERA_TO_IMU
from common.tracker.mounting import (MountingError, angle_deg, bone_axis_deg,
                                     estimate_mounts)
from common.tracker.orientation import RootOrientation

UP = np.array([0.0, 1.0, 0.0])   # the floor's normal of an upright camera
Z = np.array([0.0, 0.0, 1.0])


def _random_quats(n, max_deg, rng):
    axes = rng.standard_normal((n, 3))
    return quat.from_axis_angle(axes, np.radians(max_deg) * rng.uniform(0.0, 1.0, n))


def _scene(rng, frames=12, mount_deg=90.0, heading=1.234):
    """Bones turned up to 60° from the T-pose, mounts up to ``mount_deg`` off, and
    their readings q = H ∘ W ∘ G ∘ M ∘ E as common.sim.imu_model makes them."""
    bones = _random_quats(frames * 6, 60.0, rng).reshape(frames, 6, 4)
    mounts = _random_quats(6, mount_deg, rng)
    c = quat.mul(quat.from_axis_angle(Z, heading), W_CAMERA_TO_IMU)
    readings = quat.mul(c, quat.mul(bones, quat.mul(MOUNTS, mounts)))
    return bones, mounts, readings, c


def test_exact_readings_give_the_mounts_and_the_alignment():
    rng = np.random.default_rng(3)
    bones, mounts, readings, c = _scene(rng)
    est = estimate_mounts(bones, readings, np.ones((12, 6), bool), UP)
    assert angle_deg(est.mounts, mounts).max() < 0.01
    assert angle_deg(est.alignment, quat.conj(c)) < 0.01
    assert est.residual_deg.max() < 0.01 and (est.frames == 12).all()
    # Corrected readings are the nominal mounts' and A takes them to camera space.
    seen = quat.mul(est.alignment, est.correct(readings))
    assert angle_deg(seen, quat.mul(bones, MOUNTS)).max() < 0.01


def test_noisy_fits_and_wrong_frames():
    """Fits 2° off everywhere and, in two frames, a bone in another minimum (70° off):
    the robust means stay within a degree."""
    rng = np.random.default_rng(4)
    bones, mounts, readings, _ = _scene(rng)
    fitted = quat.mul(bones, quat.from_rotvec(np.radians(2.0 / np.sqrt(3))
                                              * rng.standard_normal((12, 6, 3))))
    fitted[3, 1] = quat.mul(fitted[3, 1], quat.from_axis_angle(np.array([0, 1.0, 0]),
                                                                np.radians(70)))
    fitted[7, 4] = quat.mul(fitted[7, 4], quat.from_axis_angle(np.array([1.0, 0, 0]),
                                                                np.radians(-70)))
    est = estimate_mounts(fitted, readings, np.ones((12, 6), bool), UP)
    err = angle_deg(est.mounts, mounts)
    print(f"\n[mounting] 2° fits, two 70° outliers: errors {np.round(err, 2)} deg")
    assert err.max() < 1.5
    assert est.residual_deg.max() < 5.0


def test_a_sensor_never_there_keeps_its_nominal_mount():
    rng = np.random.default_rng(5)
    bones, mounts, readings, _ = _scene(rng)
    ok = np.ones((12, 6), bool)
    ok[:, IMU_NAMES.index("head")] = False
    ok[2, IMU_NAMES.index("larm")] = False
    readings[:, IMU_NAMES.index("head")] = np.nan     # what a dead sensor may send
    readings[5, IMU_NAMES.index("rleg")] = 0.0        # ... or a reading reported ok
    est = estimate_mounts(bones, readings, ok, UP)
    head = IMU_NAMES.index("head")
    assert np.allclose(est.mounts[head], quat.IDENTITY) and np.isnan(est.residual_deg[head])
    others = [k for k in range(6) if k != head]
    assert angle_deg(est.mounts[others], mounts[others]).max() < 0.01
    assert est.frames[IMU_NAMES.index("larm")] == 11
    assert est.frames[IMU_NAMES.index("rleg")] == 11
    info = est.to_info()
    assert info["mount_residual_deg"]["head"] is None and info["mount_deg"]["head"] == 0.0


def test_bone_axis_leaves_the_twist_out():
    twist = quat.from_axis_angle(BONE_AXIS[1], np.radians(40))   # about larm's bone axis
    tilt = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(15))
    assert bone_axis_deg(twist, quat.IDENTITY, BONE_AXIS[1]) == pytest.approx(0.0, abs=1e-6)
    assert bone_axis_deg(tilt, quat.IDENTITY, BONE_AXIS[1]) == pytest.approx(15.0, abs=1e-6)
    assert angle_deg(twist, quat.IDENTITY) == pytest.approx(40.0, abs=1e-6)


def test_bad_input_is_refused():
    rng = np.random.default_rng(6)
    bones, _, readings, _ = _scene(rng, frames=3)
    ok = np.ones((3, 6), bool)
    for args in ((bones[:, :5], readings, ok, UP), (bones, readings, ok[:, :2], UP),
                 (bones[:0], readings[:0], ok[:0], UP), (bones, readings, ok, np.zeros(3)),
                 (bones, readings, ok, np.array([0.0, np.nan, 1.0]))):
        with pytest.raises(MountingError):
            estimate_mounts(*args)


def test_alignment_taken_from_the_estimate():
    o = RootOrientation()
    a = quat.from_axis_angle(np.array([1.0, 2.0, 3.0]), 0.8)
    o.align(a)
    assert o.calibrated
    hips = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), 2.0)
    reading = quat.mul(quat.conj(a), quat.mul(hips, MOUNTS[0]))
    assert angle_deg(o.hips_rotation(reading), hips) < 1e-6
