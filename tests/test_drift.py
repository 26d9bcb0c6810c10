"""IMU heading drift corrected from the depth fit (common.tracker.drift)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common import quat
from common.sensors import BONE_AXIS, IMU_NAMES, MOUNTS
from common.tracker.drift import DriftParams, HeadingCorrection, residuals, twist_angle

Z = np.array([0.0, 0.0, 1.0])
N = len(IMU_NAMES)
WHOLE = np.array([True, False, False, True, True, True])   # the forearms by direction


def rz(angle) -> np.ndarray:
    return quat.from_axis_angle(Z, np.asarray(angle, dtype=float))


def swings(rng, n):
    """Rotations about horizontal axes by less than 90°: no twist about z."""
    phi = rng.uniform(0, 2 * np.pi, n)
    axes = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], axis=1)
    return quat.from_axis_angle(axes, rng.uniform(-1.5, 1.5, n))


def test_twist_angle_of_a_swing_and_a_twist():
    rng = np.random.default_rng(0)
    theta = rng.uniform(-3.1, 3.1, 200)
    s = swings(rng, 200)
    np.testing.assert_allclose(twist_angle(quat.mul(s, rz(theta)), Z), theta, atol=1e-12)
    np.testing.assert_allclose(twist_angle(quat.mul(rz(theta), s), Z), theta, atol=1e-12)
    # The same angle read off scipy's rotation of a pure twist, either sign of q.
    q = Rotation.from_rotvec(np.outer(theta, Z)).as_quat()[:, [3, 0, 1, 2]]
    np.testing.assert_allclose(twist_angle(-q, Z), theta, atol=1e-12)


EVERY = DriftParams(sensors=IMU_NAMES)


def closed_loop(rate_deg_per_min, seconds, follow=0.5, seen=True, fps=30.0, params=EVERY):
    """Six sensors drifting at ``rate``; the 'fit' puts each bone ``follow`` of the way
    from the truth to the corrected sensor, as an IMU term in the energy pulls it.
    Returns the corrected readings' heading error (deg) at the end, per sensor."""
    rng = np.random.default_rng(1)
    alignment = quat.normalize(rng.normal(size=4))
    bones = quat.normalize(rng.normal(size=(N, 4)))           # camera-space bone rotations
    truth = quat.mul(quat.mul(quat.conj(alignment), bones), MOUNTS)   # their true readings
    rates = np.radians(rate_deg_per_min) / 60.0 * np.linspace(-1.0, 1.0, N)
    drift = HeadingCorrection(params)
    for k in range(int(seconds * fps)):
        raw = quat.mul(rz(rates * k / fps), truth)
        corrected = drift.apply(raw)
        err = twist_angle(quat.mul(corrected, quat.conj(truth)), Z)
        fitted_reading = quat.mul(rz(-(1.0 - follow) * err), corrected)
        fit = quat.mul(quat.mul(alignment, fitted_reading), quat.conj(MOUNTS))
        drift.update(corrected, fit, alignment, np.full(N, seen), WHOLE, 1.0 / fps)
    return np.degrees(np.abs(err))


def test_a_drifting_sensor_is_brought_back_by_the_fit():
    before = closed_loop(30.0, 30.0, seen=False)
    after = closed_loop(30.0, 30.0)
    assert before.max() == pytest.approx(15.0, abs=0.1)   # 30°/min for 30 s, the fastest
    # A ramp is followed with the lag rate·τ/(1 - follow) = 0.5°/s · 0.5 s / 0.5 = 0.5°.
    assert after.max() == pytest.approx(0.5, abs=0.05)


def test_only_the_chosen_sensors_are_corrected():
    err = closed_loop(30.0, 30.0, params=DriftParams(sensors=("lleg",)))
    assert err[IMU_NAMES.index("lleg")] < 1.0
    others = np.delete(err, IMU_NAMES.index("lleg"))
    np.testing.assert_allclose(others, np.abs(np.linspace(-15.0, 15.0, N))[
        np.arange(N) != IMU_NAMES.index("lleg")], atol=0.1)


def test_a_fit_that_follows_the_sensor_moves_nothing():
    """Where depth says nothing the fit follows the sensor: no residual, no change."""
    assert closed_loop(30.0, 10.0, follow=1.0).max() == pytest.approx(5.0, abs=0.1)


def test_one_wrong_frame_moves_a_sensor_by_at_most_its_share_of_the_limit():
    drift = HeadingCorrection(DriftParams(time_constant_s=2.0, max_residual_deg=10.0))
    alignment = quat.IDENTITY
    readings = np.tile(quat.IDENTITY, (N, 1))
    fit = quat.mul(rz(np.full(N, math.radians(90.0))), quat.conj(MOUNTS))   # 90° off
    e = drift.update(readings, fit, alignment, np.ones(N, bool), np.ones(N, bool), 1.0 / 30)
    limbs = np.isin(IMU_NAMES, ("larm", "rarm", "lleg", "rleg"))   # the default's sensors
    np.testing.assert_allclose(np.degrees(e), np.where(limbs, 90.0, 0.0), atol=1e-9)
    np.testing.assert_allclose(np.degrees(drift.offset), np.where(limbs, 10.0 / 60, 0.0),
                               atol=1e-9)
    drift.reset()
    assert (drift.offset == 0).all()
    np.testing.assert_array_equal(drift.apply(readings), readings)


def test_a_forearm_counts_by_its_bone_direction():
    rng = np.random.default_rng(4)
    level = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), 0.3)   # bone axis 17° off level
    measured = np.tile(level, (N, 1))
    spun = quat.mul(measured, quat.from_axis_angle(BONE_AXIS, rng.uniform(0.5, 1.0, N)))
    e, usable = residuals(measured, spun, np.zeros(N, bool))
    np.testing.assert_allclose(e, 0.0, atol=1e-12)     # a twist about the bone: no heading
    assert usable.all()
    e, _ = residuals(measured, quat.mul(rz(np.full(N, 0.2)), measured), np.zeros(N, bool))
    np.testing.assert_allclose(e, 0.2, atol=1e-12)
    # The same bone 80° off level: too steep to show a heading; whole sensors always count.
    steep = np.tile(quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), math.radians(80)), (N, 1))
    _, usable = residuals(steep, steep, np.zeros(N, bool))
    assert not usable[BONE_AXIS[:, 0] == 1].any()
    assert residuals(steep, steep, np.ones(N, bool))[1].all()


def test_bad_settings_are_refused():
    for bad in (dict(time_constant_s=0.0), dict(max_residual_deg=-1.0),
                dict(min_visibility=1.5), dict(time_constant_s=float("nan")),
                dict(sensors=("spine",))):
        with pytest.raises(ValueError):
            DriftParams(**bad)
