"""Virtual sensors and the IMU model: mounts, reading equation, clock, noise, invariance."""
import json
import math

import numpy as np
import pytest

from common import quat
from common.sensors import (BONE_AXIS, IMU_BONES, IMU_NAMES, MOUNTS, SensorModelError,
                            virtual_sensors)
from common.sim.imu_model import W_CAMERA_TO_IMU, ImuParams, ImuSensorModel, simulate
from common.skeleton import INDEX, JOINTS

QUIET = dict(jitter_deg=0.0, drift_deg_per_min=0.0, walk_deg_per_sqrt_s=0.0)


def motion(t: np.ndarray) -> np.ndarray:
    """Smooth camera-space global rotations (N, 23, 4): every joint turns differently."""
    t = np.asarray(t, dtype=np.float64)[:, None, None]
    j = np.arange(len(JOINTS), dtype=np.float64)[None, :, None]
    freq = np.array([0.7, 1.1, 0.4])
    rv = 0.8 * np.sin(freq * t * (1 + 0.05 * j) + j)
    return quat.from_rotvec(rv)


def _rz(angle):
    return quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), angle)


def _same_rotation(q1, q2, atol=1e-12):
    return np.all(np.abs(np.abs(np.sum(q1 * q2, axis=-1)) - 1.0) < atol)


def test_mount_table_points_sensor_axes_along_bones_at_rest():
    assert IMU_NAMES == ("root", "larm", "rarm", "lleg", "rleg", "head")
    assert IMU_BONES == ("Hips", "LeftForeArm", "RightForeArm", "LeftLeg", "RightLeg", "Head")
    rest = np.tile(quat.IDENTITY, (1, len(JOINTS), 1))
    q = virtual_sensors(rest)[0]
    np.testing.assert_allclose(q, MOUNTS)
    along = quat.rotate(q, BONE_AXIS)
    expected = [[0, 1, 0], [1, 0, 0], [-1, 0, 0], [0, -1, 0], [0, -1, 0], [0, 1, 0]]
    np.testing.assert_allclose(along, expected, atol=1e-15)
    np.testing.assert_allclose(BONE_AXIS[5], [0, 1, 0])      # head: local Y along the bone
    np.testing.assert_allclose(np.linalg.norm(MOUNTS, axis=1), 1.0)


def test_virtual_sensors_follow_their_bones():
    g = motion(np.linspace(0.0, 3.0, 7))
    q = virtual_sensors(g)
    for b, bone in enumerate(IMU_BONES):
        m = quat.to_matrix(g[:, INDEX[bone]]) @ quat.to_matrix(MOUNTS[b])
        np.testing.assert_allclose(quat.to_matrix(q[:, b]), m, atol=1e-12)
    with pytest.raises(SensorModelError, match="shape"):
        virtual_sensors(g[:, :10])


def test_quiet_readings_equal_heading_world_bone_mount_mounterror():
    params = ImuParams(**QUIET, heading_offset=0.9)
    readings, model = simulate(params, motion, 5.0, 7.0, np.random.default_rng(1))
    g = motion(readings.t_true)
    # rebuilt with matrices: H · W · G_b · M_b · E_b
    h = quat.to_matrix(_rz(0.9))
    w = quat.to_matrix(W_CAMERA_TO_IMU)
    for b, bone in enumerate(IMU_BONES):
        expected = (h @ w @ quat.to_matrix(g[:, INDEX[bone]]) @ quat.to_matrix(MOUNTS[b])
                    @ quat.to_matrix(model.mount_errors[b]))
        np.testing.assert_allclose(quat.to_matrix(readings.quat[:, b]), expected, atol=1e-12)
    assert model.heading_offset == 0.9
    # W maps camera up (+y) to the IMU frame's up (+z), camera forward (+z) to -y
    np.testing.assert_allclose(quat.rotate(W_CAMERA_TO_IMU, [0, 1, 0]), [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(quat.rotate(W_CAMERA_TO_IMU, [0, 0, 1]), [0, -1, 0], atol=1e-15)


def test_mount_errors_have_random_axes_and_bounded_angles():
    angles = []
    axes = []
    for seed in range(40):
        model = ImuSensorModel(ImuParams(mount_error_deg=4.0), np.random.default_rng(seed), 0.0)
        rv = quat.to_rotvec(model.mount_errors)
        angles.append(np.degrees(np.linalg.norm(rv, axis=1)))
        axes.append(rv / np.linalg.norm(rv, axis=1, keepdims=True))
    angles, axes = np.concatenate(angles), np.concatenate(axes)
    assert angles.max() <= 4.0 and angles.mean() == pytest.approx(2.0, abs=0.3)
    assert np.all(np.abs(axes.mean(axis=0)) < 0.15)


def test_unit_norm_and_clock():
    params = ImuParams(rate_hz=100.0, clock_ppm=200.0, dropout=0.02)
    readings, model = simulate(params, motion, 1000.0, 1030.0, np.random.default_rng(2))
    np.testing.assert_allclose(np.linalg.norm(readings.quat, axis=-1), 1.0, atol=1e-12)
    assert readings.quat.shape == (len(readings.t), 6, 4) and readings.ok.shape == (len(readings.t), 6)
    assert 1000.0 <= readings.t_true[0] < 1000.0 + 1 / 100.0
    assert readings.t_true[-1] < 1030.0 <= readings.t_true[-1] + 1 / 99.9
    np.testing.assert_allclose(np.diff(readings.t), 1 / 100.0, rtol=1e-9)   # counted at the nominal rate
    true_rate = 1.0 / np.mean(np.diff(readings.t_true))
    assert true_rate >= 60.0
    assert abs(true_rate / 100.0 - 1.0) <= 200e-6 * 1.0001
    assert true_rate / 100.0 - 1.0 == pytest.approx(model.rate_error, abs=1e-9)
    # the stamps walk away from the true times by the rate error
    drift = (readings.t - readings.t_true)[-1]
    assert drift == pytest.approx(30.0 * model.rate_error, rel=0.01, abs=1e-6)
    with pytest.raises(SensorModelError, match="60"):
        ImuParams(rate_hz=50.0)


def test_random_phase_of_first_reading():
    firsts = [simulate(ImuParams(), motion, 0.0, 0.1, np.random.default_rng(s))[0].t_true[0]
              for s in range(200)]
    assert min(firsts) >= 0.0 and max(firsts) < 0.01
    assert np.mean(firsts) == pytest.approx(0.005, abs=0.0007)


def test_jitter_statistics():
    seed = 3
    noisy, _ = simulate(ImuParams(**{**QUIET, "jitter_deg": 0.8}, heading_offset=0.2), motion,
                        0.0, 60.0, np.random.default_rng(seed))
    clean, _ = simulate(ImuParams(**QUIET, heading_offset=0.2), motion, 0.0, 60.0,
                        np.random.default_rng(seed))
    # J_b is applied in the sensor frame: q_noisy = q_clean ∘ J
    rv = quat.to_rotvec(quat.mul(quat.conj(clean.quat), noisy.quat))
    angle = np.degrees(np.linalg.norm(rv, axis=-1))
    assert math.sqrt(np.mean(angle ** 2)) == pytest.approx(0.8, rel=0.03)
    assert np.all(np.abs(rv.mean(axis=(0, 1))) < np.radians(0.02))
    lag1 = np.corrcoef(rv[1:, :, 0].ravel(), rv[:-1, :, 0].ravel())[0, 1]
    assert abs(lag1) < 0.03        # white


def test_heading_drift_is_about_z_with_configured_walk():
    seed = 4
    params = ImuParams(jitter_deg=0.0, drift_deg_per_min=3.0, walk_deg_per_sqrt_s=0.1,
                       heading_offset=0.0)
    drifting, model = simulate(params, motion, 0.0, 120.0, np.random.default_rng(seed))
    clean, _ = simulate(ImuParams(**QUIET, heading_offset=0.0), motion, 0.0, 120.0,
                        np.random.default_rng(seed))
    h = quat.mul(drifting.quat, quat.conj(clean.quat))             # H_b(t)
    rv = quat.to_rotvec(h)
    assert np.all(np.abs(rv[..., :2]) < 1e-9)                      # a pure heading rotation
    psi = rv[..., 2]
    t = drifting.t_true
    residual = psi - model.drift_rates * t[:, None]
    steps = np.diff(residual, axis=0)
    assert np.std(steps) == pytest.approx(np.radians(0.1) * math.sqrt(np.mean(np.diff(t))), rel=0.03)
    assert np.all(np.abs(np.degrees(model.drift_rates) * 60.0) < 5 * 3.0)
    assert np.ptp(np.degrees(psi[-1])) > 0.5                       # sensors drift apart


def test_relative_orientation_is_heading_invariant():
    out = []
    for offset in (0.0, 1.3, -2.9):
        readings, _ = simulate(ImuParams(jitter_deg=0.7, drift_deg_per_min=0.0,
                                         walk_deg_per_sqrt_s=0.0, heading_offset=offset),
                               motion, 0.0, 3.0, np.random.default_rng(5))
        out.append(readings.quat)
    assert not _same_rotation(out[0], out[1], atol=1e-3)
    for q in out:
        rel = quat.mul(quat.conj(q[:, :1]), q[:, 1:])               # q_root^-1 ∘ q_b
        ref = quat.mul(quat.conj(out[0][:, :1]), out[0][:, 1:])
        assert _same_rotation(rel, ref, atol=1e-12)


def test_same_seed_same_stream_also_in_chunks():
    params = ImuParams(dropout=0.05)
    whole, _ = simulate(params, motion, 10.0, 14.0, np.random.default_rng(6))
    again, _ = simulate(params, motion, 10.0, 14.0, np.random.default_rng(6))
    other, _ = simulate(params, motion, 10.0, 14.0, np.random.default_rng(7))
    assert np.array_equal(whole.quat, again.quat) and np.array_equal(whole.ok, again.ok)
    assert not np.allclose(whole.quat[:10], other.quat[:10])
    model = ImuSensorModel(params, np.random.default_rng(6), 10.0)
    parts = [model.read_until(t, motion) for t in (10.3, 10.3, 11.0051, 12.7, 14.0)]
    assert len(parts[1].t) == 0
    np.testing.assert_array_equal(np.concatenate([p.t for p in parts]), whole.t)
    np.testing.assert_allclose(np.concatenate([p.quat for p in parts]), whole.quat, atol=1e-12)
    np.testing.assert_array_equal(np.concatenate([p.ok for p in parts]), whole.ok)


def test_dropped_readings_repeat_the_last_delivered_one():
    readings, _ = simulate(ImuParams(dropout=0.1), motion, 0.0, 20.0, np.random.default_rng(8))
    assert readings.ok.mean() == pytest.approx(0.9, abs=0.01)
    k, b = np.nonzero(~readings.ok)
    later = k > 0
    k, b = k[later], b[later]
    np.testing.assert_array_equal(readings.quat[k, b], readings.quat[k - 1, b])
    none_lost, _ = simulate(ImuParams(), motion, 0.0, 5.0, np.random.default_rng(8))
    assert none_lost.ok.all()


def test_meta_round_trip_and_bad_input():
    params = ImuParams(rate_hz=120.0, heading_offset=0.25, dropout=0.01)
    again = ImuParams.from_meta(json.loads(json.dumps(params.to_meta())))
    assert again == params
    model = ImuSensorModel(params, np.random.default_rng(0), 0.0)
    json.dumps(model.realised_meta())
    with pytest.raises(SensorModelError, match="no parameter"):
        ImuParams.from_meta({"rate_hz": 100.0, "bias": 1})
    with pytest.raises(SensorModelError, match="returned shape"):
        model.read_until(1.0, lambda t: np.zeros((len(t), 5, 4)))
    with pytest.raises(SensorModelError, match="Generator"):
        ImuSensorModel(params, 3, 0.0)
    for bad in (dict(jitter_deg=-1.0), dict(dropout=1.0), dict(heading_offset="north"),
                dict(clock_ppm=float("nan"))):
        with pytest.raises(SensorModelError):
            ImuParams(**bad)
