"""The actor calibration (common.tracker.calibration, calibrating): its pieces against
slow references, and the whole of it on a synthetic recording of another actor."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

from common import config
from common.body import BodyError, BodyModel
from common.body_shape import PRESETS
from common.config import resolve_bvh
from common.sim.synthesis import synthesize
from common.sensors import IMU_NAMES
from common.skeleton import INDEX, Skeleton
from common.tracker.calibration import (BONES, LIMB_BONES, RATIOS, CalibrationError,
                                        CalibrationParams, CalibrationWindow, actor_from_ratios,
                                        bone_lengths, discrepancy)
from common.tracker.database import PoseDatabase
from common.tracker.energy import PoseModel
from common.tracker.factory import calibrating_factory, template_actor
from common.tracker.live import LiveTracker
from common.wire import schema
from common.wire.recording import RecordingReader, read_messages
from services.eval import track_recording


@pytest.fixture(scope="module")
def body():
    return BodyModel.load("tracker", data=config.data_dir())


@pytest.fixture(scope="module")
def template():
    return template_actor(config.data_dir())


def test_unit_ratios_give_the_template(template):
    same = actor_from_ratios(template, np.ones(len(RATIOS)))
    np.testing.assert_array_equal(same.offsets, template.offsets)


def test_each_ratio_scales_only_its_bones(template):
    base = bone_lengths(template)
    r = np.ones(len(RATIOS))
    r[RATIOS.index("shank")] = 1.2
    changed = bone_lengths(actor_from_ratios(template, r)) / base
    for (a, b), k in zip(BONES, changed):
        assert k == pytest.approx(1.2 if b in ("LeftFoot", "RightFoot") else 1.0)
    r = np.ones(len(RATIOS))
    r[RATIOS.index("height")] = 0.9
    np.testing.assert_allclose(bone_lengths(actor_from_ratios(template, r)), 0.9 * base)


def test_widths_scale_across_the_body_only(template):
    r = np.ones(len(RATIOS))
    r[RATIOS.index("hips")] = 1.5
    out = actor_from_ratios(template, r).offsets
    j = INDEX["LeftUpLeg"]
    assert out[j, 0] == pytest.approx(1.5 * template.offsets[j, 0])
    np.testing.assert_array_equal(out[j, 1:], template.offsets[j, 1:])


def test_bone_lengths_match_a_manual_chain(template):
    off = template.offsets
    forearm = np.linalg.norm(off[INDEX["LeftHand"]])
    hip_to_knee = np.linalg.norm(off[INDEX["LeftLeg"]])
    got = dict(zip(BONES, bone_lengths(template)))
    assert got[("LeftForeArm", "LeftHand")] == pytest.approx(forearm)
    assert got[("LeftUpLeg", "LeftLeg")] == pytest.approx(hip_to_knee)
    spine = off[INDEX["LowerBack"]] + off[INDEX["Spine"]]
    assert got[("Hips", "Spine")] == pytest.approx(np.linalg.norm(spine))


def test_girth_one_is_the_plain_fit_and_girth_keeps_the_joints(body, template):
    plain, same = body.fit(template), body.fit(template, girth=1.0)
    np.testing.assert_array_equal(plain.inv_bind_lin, same.inv_bind_lin)
    np.testing.assert_array_equal(plain.inv_bind_off, same.inv_bind_off)
    wide = body.fit(template, girth=1.2)
    root, local = plain.bind_pose()
    v1, v2 = plain.skin(root, local), wide.skin(root, local)
    pos, _ = plain.fk(root, local)
    # A forearm's vertices 1.2x as far from its bone axis, the joints unmoved.
    a, b = pos[INDEX["LeftForeArm"]], pos[INDEX["LeftHand"]]
    axis = (b - a) / np.linalg.norm(b - a)
    part = body.parts["larm"]
    part = part[body.w_idx[part, 0] == INDEX["LeftForeArm"]]

    def radius(v):
        d = v[part] - a
        return np.linalg.norm(d - np.outer(d @ axis, axis), axis=1).mean()

    assert radius(v2) / radius(v1) == pytest.approx(1.2, rel=0.03)
    with pytest.raises(BodyError):
        body.fit(template, girth=0.1)


def test_refit_poses_as_a_fresh_model_would(body, template):
    r = np.ones(len(RATIOS))
    r[[RATIOS.index("thigh"), RATIOS.index("girth")]] = (1.15, 1.1)
    other = body.fit(actor_from_ratios(template, r), girth=1.1)
    first = body.fit(template)
    kept = (first.actor.offsets.copy(), first.inv_bind_lin.copy(), first.inv_bind_off.copy())
    model = PoseModel(first)
    model.refit(other)
    fresh = PoseModel(other)
    x = np.zeros(42)
    x[2], x[10] = 3.0, 0.4
    np.testing.assert_allclose(model.skin(x), fresh.skin(x), atol=1e-12)
    # ... and the fit the model was built on was not written through.
    for before, now in zip(kept, (first.actor.offsets, first.inv_bind_lin, first.inv_bind_off)):
        np.testing.assert_array_equal(before, now)


def _discrepancy_slow(mask, z, model_z, tau):
    cost = 0.0
    for v in range(mask.shape[0]):
        for u in range(mask.shape[1]):
            seen, drawn = mask[v, u], model_z[v, u] > 0
            if seen and drawn:
                cost += min(1.0, ((model_z[v, u] - z[v, u]) / tau) ** 2)
            elif seen or drawn:
                cost += 1.0
    return cost / mask.sum()


def test_discrepancy_against_a_pixel_loop():
    rng = np.random.default_rng(3)
    mask = rng.random((24, 32)) < 0.4
    z = np.where(mask, 2.0 + rng.normal(0, 0.02, mask.shape), 0.0)
    model_z = np.where(rng.random(mask.shape) < 0.5, 2.0 + rng.normal(0, 0.05, mask.shape), 0.0)
    assert discrepancy(mask, z, model_z, 0.03) == pytest.approx(
        _discrepancy_slow(mask, z, model_z, 0.03))
    assert discrepancy(mask, z, np.where(mask, z, 0.0), 0.03) == 0.0


def test_window_keeps_spread_frames_of_the_whole_body():
    p = CalibrationParams(seconds=1.0, n_frames=4, min_frames=2, give_up_s=2.0)
    w = CalibrationWindow(p)

    class Seg:
        mask = np.zeros((2, 2), bool)
        points = np.zeros((0, 3))
        pixels = np.zeros(0, np.int32)

    seen = {"larm": 1.0, "rarm": 1.0, "lleg": 1.0, "rleg": 1.0, "body": 1.0}
    hidden = {**seen, "larm": 0.1}
    kept = [w.offer(k / 30, Seg, np.zeros((2, 2), np.uint16), 0.001, np.zeros(42),
                    hidden if 10 <= k < 20 else seen) for k in range(30)]
    # every 1/4 s at most, never with the left arm hidden
    assert [k for k, x in enumerate(kept) if x] == [0, 8, 20, 28]
    assert w.ready and not w.failed
    lost = CalibrationWindow(p)
    for k in range(90):
        lost.offer(k / 30, None, None, 0.001, None, {})
    assert lost.failed and not lost.ready


def test_bad_settings_are_refused():
    for bad in ({"seconds": 0.0}, {"n_frames": 0}, {"steps": ()}, {"bounds": (1.1, 1.5)},
                {"min_frames": 20}):
        with pytest.raises(CalibrationError):
            CalibrationParams(**bad)


# ---------------------------------------------------------------- end to end
DB_CLIPS = ["07_01", "07_02", "13_01", "13_07", "14_04", "06_01", "05_12", "10_01"]
CLIP = "cmu_daz/13/13_09.bvh.gz"   # held out: drinking, frontal; forearms 31 % longer
                                   # than the template's, thighs 8 % shorter


@pytest.fixture(scope="module")
def small_db():
    return PoseDatabase.build(config.data_dir(), progress=False, clips=DB_CLIPS)


@pytest.fixture(scope="module")
def shaped(tmp_path_factory):
    """A heavy and a slim actor of the same clip (the tracker's mesh is the average)."""
    data, folder = config.data_dir(), tmp_path_factory.mktemp("cal")
    out = {}
    for preset in ("heavy", "slim"):
        out[preset] = folder / f"{preset}.rec"
        synthesize(resolve_bvh(CLIP, data), out[preset], data=data, seed=7, seconds=7.0,
                   shape=PRESETS[preset], show_progress=False)
    return out


@pytest.fixture(scope="module")
def estimated(small_db, shaped):
    return {preset: track_recording(rec, small_db, "hdbi", config.data_dir(), actor="estimate")
            for preset, rec in shaped.items()}


def test_calibration_recovers_the_limbs_and_the_girth(shaped, estimated):
    data = config.data_dir()
    truth = bone_lengths(Skeleton.from_meta(RecordingReader(shaped["heavy"]).meta["actor"]))
    limbs = list(LIMB_BONES)
    template_err = np.abs(bone_lengths(template_actor(data)) - truth)[limbs].mean() * 1000
    for preset, r in estimated.items():
        est = r["calibration"]["estimate"]
        print(f"\n[calibration] {preset}: limb bones {template_err:.1f} -> "
              f"{r['limb_bone_error_mm']:.1f} mm (all {r['bone_error_mm']:.1f}), girth "
              f"{est['girth']:.2f}, {est['frames']} frames over {est['data_s']:.1f} s, "
              f"{est['compute_s']:.1f} s compute")
        assert r["calibration"]["state"] == "done" and est["data_s"] <= 5.0
        assert r["limb_bone_error_mm"] < 0.85 * template_err   # measured 0.65, 0.77
        assert r["states"]["init"] < r["frames_total"]   # the estimate tracked after it
    girth = {p: r["calibration"]["estimate"]["girth"] for p, r in estimated.items()}
    assert girth["heavy"] > girth["slim"] + 0.05             # measured 0.98, 0.82


def test_live_tracker_calibrates_on_a_thread_and_switches(small_db, shaped):
    data = config.data_dir()
    cal = calibrating_factory(small_db, "hdbi", data, background=True)
    # The template's trackers do not know the mounts yet (no inertial start before t0).
    assert not cal.factory.settings.mounts_known
    live = LiveTracker("trk", cal.factory, calibrating=cal)
    assert live.info()["state"] == "calibrating"
    messages = list(read_messages(shaped["heavy"]))
    states = []
    for _ in range(20):   # the recording again until the solve on its thread is taken
        for key, t_recv, msg in messages:
            if isinstance(msg, schema.ImuBundle):
                live.on_imu(key, msg, t_recv)
            elif isinstance(msg, schema.DepthFrame):
                states.append(live.on_depth(key, msg, t_recv).state)
        if cal.state in ("done", "failed"):
            break
        time.sleep(0.5)
    info = json.loads(json.dumps(live.info()))
    assert info["calibration"]["state"] == "done", info["calibration"]
    assert info["state"] != "calibrating" and states[0] == "init"
    estimate = info["calibration"]["estimate"]
    assert info["actor_skeleton"] == estimate["actor_skeleton"]
    # The mounts were estimated with it and the estimate's tracker reads through them
    # (how close they come is test_calibration_recovers_the_mounts'; on this drinking
    # clip, where the person stands, the heading ψ is poorly fixed: docs/benchmark.md).
    assert set(estimate["mount_deg"]) == set(IMU_NAMES)
    np.testing.assert_allclose(live.session.tracker.mounts.mounts, estimate["mounts"],
                               atol=1e-6)
    assert live.session.tracker.settings.mounts_known
    assert info["girth"] == pytest.approx(estimate["girth"], abs=1e-4)
    live.recalibrate()   # the calibrate queryable: collecting again, the estimate tracking
    assert live.info()["state"] == "calibrating" and cal.state == "collecting"


def test_with_nobody_in_view_the_calibration_gives_up_and_the_template_stays(body, template):
    from types import SimpleNamespace

    from common.tracker.calibrating import Calibrating

    def never(result):
        raise AssertionError("no estimate without frames")

    template_trackers = object()
    cal = Calibrating(body, template, template_trackers, never,
                      CalibrationParams(seconds=1.0, give_up_s=2.0))
    lost = SimpleNamespace(state="lost", params=None, visibility={},
                           trace=SimpleNamespace(segmentation=None))
    for k in range(70):   # 2.3 s of frames in which nobody is seen
        assert cal.step(None, k / 30, lost, None, 0.001) is None
    assert cal.state == "failed" and not cal.active
    assert "0 frames showed the whole body" in cal.error
    assert cal.factory is template_trackers and cal.snapshot()["estimate"] is None
    cal.restart()
    assert cal.state == "collecting" and cal.error is None


MOUNT_CLIP = "cmu_mb/05/05_02.bvh.gz"   # held out: a dancer turning, every bone tilting


@pytest.fixture(scope="module")
def strapped(tmp_path_factory):
    """The same 7 s with the IMUs on their nominal mounts (5° off at most) and strapped
    on up to 45° off (at 90° the template's tracking can swap the legs before the
    estimate, which then maps a sensor onto the other leg: docs/benchmark.md)."""
    from common.sim.imu_model import ImuParams
    data, folder = config.data_dir(), tmp_path_factory.mktemp("mount")
    out = {}
    for deg in (5.0, 45.0):
        out[deg] = folder / f"mount{deg:.0f}.rec"
        synthesize(resolve_bvh(MOUNT_CLIP, data), out[deg], data=data, seed=11, seconds=7.0,
                   imu=ImuParams(mount_error_deg=deg), show_progress=False)
    return out


def test_calibration_recovers_the_mounts(small_db, strapped):
    from common.sensors import BONE_AXIS
    from common.tracker.mounting import angle_deg, bone_axis_deg
    runs = {deg: track_recording(rec, small_db, "hdbi", config.data_dir(), actor="estimate")
            for deg, rec in strapped.items()}
    meta = RecordingReader(strapped[45.0]).meta
    truth = np.array(meta["noise"]["imu_realised"]["mount_errors"])
    est = runs[45.0]["calibration"]["estimate"]
    mounts = np.array(est["mounts"])
    whole, axis = angle_deg(mounts, truth), bone_axis_deg(mounts, truth, BONE_AXIS)
    print(f"\n[mounting] true mounts {np.round(angle_deg(truth, [1.0, 0, 0, 0]))} deg; "
          f"estimate off by {np.round(whole, 1)}, bone axes {np.round(axis, 1)}; error "
          f"{runs[5.0]['mean_mm']:.1f} mm (mounts ≤ 5°) -> {runs[45.0]['mean_mm']:.1f} mm")
    assert set(est["mount_deg"]) == set(IMU_NAMES)
    trunk_and_legs = [IMU_NAMES.index(n) for n in ("root", "lleg", "rleg")]
    assert whole[trunk_and_legs].max() < 8.0     # measured 4.8, 3.3, 3.8
    assert axis.max() < 8.0                      # measured 4.7 at most
    assert runs[45.0]["mean_mm"] < 1.4 * runs[5.0]["mean_mm"]   # measured 1.20
