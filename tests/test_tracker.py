"""The tracker as a whole: orientation, IMU sync, metrics, and real clips tracked end to end."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from common import config, quat
from common.sensors import MOUNTS
from common.skeleton import EVAL_INDEX, INDEX
from common.tracker.database import PoseDatabase
from common.tracker.imu_sync import ImuBuffer
from common.tracker.metrics import joint_errors
from common.tracker.orientation import HeadingStandIn, RootOrientation
from common.tracker.variants import DEFAULT_VARIANT, NAMES as VARIANTS
from common.wire import schema
from common.wire.recording import RecordingReader, read_messages
from services.eval import track_recording
from common.sim.synthesis import synthesize

DB_CLIPS = ["07_01", "07_02", "13_01", "13_07", "13_10", "14_04", "14_05", "06_01", "05_12", "10_01"]
CLIP = "cmu_daz/13/13_09.bvh.gz"  # held out: drinking, frontal
# Per variant: the bound on its mean joint error (mm; root-relative for imu, which has no
# root position) on CLIP with DB_CLIPS, about 1.5 times what it measured there.  hdbi
# measures worse than hdb here (46.5 against 23.3 mm), so nothing asks it to be better.
VARIANT_BOUND_MM = {
    "hdb": 35.0,     # measured 23.3
    "odb": 40.0,     # measured 26.9
    "idb": 35.0,     # measured 23.3
    "depth": 65.0,   # measured 43.4
    "imu": 135.0,    # measured 91.5 (root-relative)
    "hdbi": 70.0,    # measured 46.5
    "hdbr": 35.0,    # measured 23.6
    "dense": 35.0,   # measured 22.6
}


def _random_quats(n, seed):
    return Rotation.random(n, random_state=seed).as_quat(scalar_first=True)


# ---------------------------------------------------------------- orientation
@pytest.mark.parametrize("with_floor", [True, False])
def test_alignment_recovers_the_camera_imu_rotation(with_floor):
    """Readings q_S = A⁻¹ ∘ hips ∘ M: t0 frames give A back (gravity or averaging)."""
    heading = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), 1.234)
    w = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi / 2)  # camera +y -> IMU +z
    a_true = quat.conj(quat.mul(heading, w))  # IMU -> camera
    hips = _random_quats(10, 1)
    q_s = quat.mul(quat.conj(a_true), quat.mul(hips, MOUNTS[0]))
    o = RootOrientation(frames=10)
    up = np.array([0.0, 1.0, 0.0]) if with_floor else None
    done = [o.offer(h, q, up) for h, q in zip(hips, q_s)]
    assert done[-1] and not any(done[:-1])
    assert quat.angle_between(o.alignment, a_true) < 1e-9
    probe = _random_quats(1, 2)[0]
    got = o.hips_rotation(quat.mul(quat.conj(a_true), quat.mul(probe, MOUNTS[0])))
    assert quat.angle_between(got, probe) < 1e-9


def test_alignment_averages_noisy_t0_poses():
    heading = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), -0.4)
    w = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi / 2)
    a_true = quat.conj(quat.mul(heading, w))
    rng = np.random.default_rng(3)
    hips = _random_quats(10, 4)
    q_s = quat.mul(quat.conj(a_true), quat.mul(hips, MOUNTS[0]))
    noisy = quat.mul(hips, quat.from_rotvec(rng.normal(0, np.radians(5), (10, 3))))
    o = RootOrientation(frames=10)
    for h, q in zip(noisy, q_s):
        o.offer(h, q, np.array([0.0, 1.0, 0.0]))
    # 5° per-frame pose noise averages down to well below 5°.
    assert np.degrees(2 * quat.angle_between(o.alignment, a_true)) < 3.0


@pytest.mark.parametrize("sensor", ["head", "lleg", "rarm"])
def test_t0_from_another_sensor_when_the_root_is_silent(sensor):
    """The alignment from a bone's tracked rotation and its sensor's reading equals the
    one the root gives; root_reading then inverts hips_rotation."""
    from common.sensors import IMU_NAMES
    k = IMU_NAMES.index(sensor)
    heading = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.7)
    w = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi / 2)
    a_true = quat.conj(quat.mul(heading, w))
    bones, hips = _random_quats(10, 7), _random_quats(10, 8)
    q_s = quat.mul(quat.conj(a_true), quat.mul(bones, MOUNTS[k]))
    for up in (np.array([0.0, 1.0, 0.0]), None):
        o = RootOrientation(frames=10)
        for bone, q in zip(bones, q_s):
            o.offer(bone, q, up, sensor)
        assert quat.angle_between(o.alignment, a_true) < 1e-6
        assert quat.angle_between(o.hips_rotation(o.root_reading(hips[3])), hips[3]) < 1e-6
    # The sensor changed half-way: the frames of the first do not count.
    o = RootOrientation(frames=3)
    assert not o.offer(bones[0], q_s[0], None, "root") and not o.offer(bones[1], q_s[1], None,
                                                                      sensor)
    assert not o.calibrated


def test_t0_from_several_sensors_facing_as_the_hips():
    """With the root silent, t0 takes the lower legs and the head as facing where the
    fitted Hips face: their bones turned about the vertical by +δ, -δ and 0 from the
    Hips (feet turned out, the head straight) give the alignment back; a shift of the
    sensors between frames starts t0 again."""
    from common.sensors import IMU_NAMES
    names = ("lleg", "rleg", "head")
    rows = [IMU_NAMES.index(n) for n in names]
    heading = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), -2.1)
    w = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi / 2)
    a_true = quat.conj(quat.mul(heading, w))
    up = np.array([0.0, 1.0, 0.0])
    turns = quat.from_axis_angle(up, np.radians([12.0, -12.0, 0.0]))
    o = RootOrientation(frames=5)
    for hips in quat.mul(quat.from_axis_angle(up, np.linspace(-0.2, 0.2, 5))[:, None],
                         quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), 0.1)):
        bones = quat.mul(turns, hips)
        q_s = quat.mul(quat.conj(a_true), quat.mul(bones, MOUNTS[rows]))
        done = o.offer(np.repeat(hips[None], 3, axis=0), q_s, up, names)
    assert done and np.degrees(2 * quat.angle_between(o.alignment, a_true)) < 1e-6
    o = RootOrientation(frames=2)
    assert not o.offer(np.repeat(hips[None], 3, axis=0), q_s, up, names)
    assert not o.offer(hips, q_s[2], up, "head") and not o.calibrated
    with pytest.raises(ValueError):
        o.offer(hips, q_s, up, names)


def test_t0_waits_for_frames_that_agree():
    """A fit flipped front to back in some t0 frames (as tracked from 4.5 s into the
    demo's dance: six frames 70° one way, four 120° the other) does not enter the
    alignment: the window slides on until ten frames agree, and A is theirs."""
    up = np.array([0.0, 1.0, 0.0])
    w = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), -np.pi / 2)   # IMU +z -> camera +y
    a_true = quat.mul(quat.from_axis_angle(up, 0.9), w)
    hips = quat.mul(quat.from_axis_angle(up, np.linspace(np.pi - 0.2, np.pi + 0.2, 16))[:, None],
                    quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), 0.05)).reshape(-1, 4)
    q_s = quat.mul(quat.conj(a_true), quat.mul(hips, MOUNTS[0]))
    flipped = quat.mul(quat.from_axis_angle(up, np.pi), hips)
    tracked = np.concatenate([flipped[:4], hips[4:]])
    o = RootOrientation(frames=10)
    done = [o.offer(h, q, up) for h, q in zip(tracked, q_s)]
    assert done.index(True) == 13 and o.disagreed == 4
    assert np.degrees(2 * quat.angle_between(o.alignment, a_true)) < 1e-6
    # Frames that agree within agree_deg are averaged, not passed over.
    noisy = quat.mul(quat.from_axis_angle(up, np.radians(np.tile([-8.0, 8.0], 5))), hips[:10])
    o = RootOrientation(frames=10)
    assert [o.offer(h, q, up) for h, q in zip(noisy, q_s)][-1] and o.disagreed == 0


@pytest.mark.parametrize("turn_deg, faces", [(0, True), (40, True), (-40, True), (50, False),
                                             (180, False), (130, False)])
def test_a_t0_fit_must_face_the_camera(turn_deg, faces):
    """Hips turned π about the vertical face the camera (-z); a fit turned more than
    FACING_DEG from that, a flipped one above all, is no t0 frame."""
    from common.tracker.orientation import faces_camera
    up = np.array([0.0, 1.0, 0.0])
    hips = quat.mul(quat.from_axis_angle(up, np.pi + np.radians(turn_deg)),
                    quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), 0.3))   # bent forward
    assert faces_camera(hips) is faces


def test_front_direction_follows_the_root_sensor():
    o = RootOrientation(frames=1)
    hips0 = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi)  # facing the camera
    o.offer(hips0, quat.mul(hips0, MOUNTS[0]), None)
    turn = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(90))
    f = o.front(quat.mul(turn, quat.mul(hips0, MOUNTS[0])))
    assert np.allclose(f, quat.rotate(turn, [0.0, 0.0, -1.0]), atol=1e-12)


# ---------------------------------------------------------------- IMU sync
def test_stand_in_heading_from_the_other_sensors():
    """With the root silent: offsets to the Hips learnt on frames the depth trusts, then
    the Hips' heading from the lower legs and the head, across ±π, a head turned aside
    left out, nothing before any offset."""
    rng = np.random.default_rng(9)
    stand_in = HeadingStandIn(rate=0.2)
    offsets = {"lleg": 0.3, "rleg": -0.2, "head": 0.1}
    assert stand_in.heading({"lleg": 0.0}) is None
    for _ in range(40):
        hips = rng.uniform(-np.pi, np.pi)
        stand_in.learn(hips, {n: hips - d + rng.normal(0, 0.02) for n, d in offsets.items()})
    for hips in (3.1, -3.1, 0.5):
        headings = {n: hips - d for n, d in offsets.items()}
        assert abs(np.angle(np.exp(1j * (stand_in.heading(headings) - hips)))) < 0.02
        headings["head"] += 1.2              # looking aside: the legs outvote it
        assert abs(np.angle(np.exp(1j * (stand_in.heading(headings) - hips)))) < 0.02
        assert abs(np.angle(np.exp(1j * (stand_in.heading({"lleg": hips - 0.3}) - hips)))) < 0.02
    stand_in.reset()
    assert stand_in.heading({"lleg": 0.0, "head": 0.0}) is None


def test_imu_buffer_slerps_to_the_frame_time():
    names = ("root", "larm", "rarm", "lleg", "rleg", "head")
    a, b = _random_quats(6, 5), _random_quats(6, 6)
    buf = ImuBuffer()
    buf.add(10.0, names, a, [True] * 6)
    buf.add(10.01, names, b, [True] * 6)
    got = buf.at(10.004)
    for i in range(6):
        ref = Slerp([0, 1], Rotation.from_quat(np.stack([a[i], b[i]]), scalar_first=True))([0.4])
        assert quat.angle_between(got.quat[i], ref.as_quat(scalar_first=True)[0]) < 1e-9
    assert got.ok.all()
    assert buf.at(11.0) is None  # stale: nothing near that time
    buf.add(9.0, names, a, [True] * 6)  # older than the newest: dropped
    assert len(buf) == 2


def test_joint_errors_against_a_manual_computation():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(4, 23, 3))
    tracked = truth + rng.normal(scale=0.05, size=truth.shape)
    cam, rel = joint_errors(tracked, truth)
    for f in range(4):
        for k, j in enumerate(EVAL_INDEX):
            assert cam[f, k] == pytest.approx(np.linalg.norm(tracked[f, j] - truth[f, j]))
            shift = truth[f, INDEX["Hips"]] - tracked[f, INDEX["Hips"]]
            assert rel[f, k] == pytest.approx(np.linalg.norm(tracked[f, j] + shift - truth[f, j]))


# ---------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def small_db(tmp_path_factory):
    data = config.data_dir()
    db = PoseDatabase.build(data, progress=False, clips=DB_CLIPS)
    path = tmp_path_factory.mktemp("db") / "small.npz"
    db.save(path)
    return db, path


@pytest.fixture(scope="module")
def clip_recording(tmp_path_factory):
    data = config.data_dir()
    out = tmp_path_factory.mktemp("rec") / "drink.rec"
    synthesize(data / "mocap" / CLIP, out, data=data, seed=11, start=1.0, seconds=3.0,
               show_progress=False)
    return out


def test_real_clip_tracks_with_every_stage(small_db, clip_recording):
    db, _ = small_db
    r = track_recording(clip_recording, db, "hdb", config.data_dir())
    assert r["frames"] > 60
    assert r["states"].get("tracking", 0) > r["frames_total"] // 2
    assert sum(r["lookup_share"].values()) == pytest.approx(1.0)
    assert set(r["stage_ms"]) >= {"segment", "extrema", "lookup", "visibility", "optimize"}


def test_every_variant_has_a_bound():
    assert set(VARIANT_BOUND_MM) == set(VARIANTS)


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_tracks_within_its_bound(small_db, clip_recording, variant):
    db, _ = small_db
    r = track_recording(clip_recording, db, variant, config.data_dir())
    key = "root_relative_mean_mm" if variant == "imu" else "mean_mm"
    print(f"\n[tracker] {variant} on {CLIP}: {r[key]:.1f} mm")
    assert r["frames"] > 60 and r[key] < VARIANT_BOUND_MM[variant]
    if variant == "depth":
        assert r["lookup_share"] == {"optical": 1.0}


def test_eval_command_writes_json_poses_and_plots(small_db, clip_recording, tmp_path):
    _, db_path = small_db
    out_json, poses, plots = tmp_path / "e.json", tmp_path / "poses.rec", tmp_path / "plots"
    done = subprocess.run([sys.executable, "-m", "services.cli", "eval", str(clip_recording),
                           "--db", str(db_path), "--json", str(out_json), "--poses-out", str(poses),
                           "--plots", str(plots)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    result = json.loads(out_json.read_text())
    assert result["fps"] > 0 and result["sequences"][0]["frames"] > 0
    depth_t = [m.t for _, _, m in read_messages(clip_recording, "fusepose/depth")]
    pose_t = [m.t for _, _, m in read_messages(poses, "fusepose/pose")]
    assert pose_t == depth_t  # one pose per frame, stamped with the frame's capture time
    assert RecordingReader(poses).meta["tracker_variant"] == DEFAULT_VARIANT   # no --variant
    assert len(list(plots.glob("*.png"))) == 1


def test_eval_reports_a_corrupt_recording(tmp_path, small_db):
    _, db_path = small_db
    bad = tmp_path / "bad.rec"
    bad.write_bytes(b"\x93garbage that is not a recording")
    done = subprocess.run([sys.executable, "-m", "services.cli", "eval", str(bad), "--db",
                           str(db_path)], capture_output=True, text=True)
    assert done.returncode == 2
    assert "bad.rec" in done.stderr and "Traceback" not in done.stderr


def test_pose_messages_decode(small_db, clip_recording, tmp_path):
    db, _ = small_db
    poses = tmp_path / "p.rec"
    track_recording(clip_recording, db, "hdb", config.data_dir(), poses)
    msgs = [m for _, _, m in read_messages(poses)]
    assert msgs and all(isinstance(m, schema.PoseMessage) and m.type == "pose" for m in msgs)
    assert {m.state for m in msgs} <= {"init", "tracking", "lost"}


@pytest.mark.parametrize("variant", ["hdb", "dense"])
def test_a_frame_with_no_visible_part_gives_a_pose_without_energy(small_db, clip_recording,
                                                                  variant):
    """Regression: with no part above τ3 (X^DB seen nowhere) the solver had no surface
    to match the extrema with and raised EnergyError, which would end a tracker
    service; fusion's NaN energy for an empty X_act could not go into a message (dense
    met it on a walk in a circle with the root sensor silent, X^DB placed out of view)."""
    from common.skeleton import Skeleton
    from common.tracker.factory import tracker_factory
    from common.tracker.pipeline import TrackerSettings
    from common.tracker.session import TrackingSession

    db, _ = small_db
    make = tracker_factory(Skeleton.from_meta(RecordingReader(clip_recording).meta["actor"]),
                           db, variant, config.data_dir(), TrackerSettings(tau3=0.999))
    session, energies = None, []
    for _, _, m in read_messages(clip_recording):
        if isinstance(m, schema.ImuBundle) and session is not None:
            session.on_imu(m)
        elif isinstance(m, schema.DepthFrame):
            if session is None:
                session = TrackingSession(make(m.intrinsics()), "t")
            pose, result = session.on_depth(m)
            energies.append((result.trace.aligned, schema.decode_pose(schema.encode(pose)).energy))
            if len(energies) == 40:
                break
    # Before t0 every parameter is active (fixed correspondences), so only the frames
    # after it have an empty X_act.
    after_t0 = [e for aligned, e in energies if aligned]
    assert len(after_t0) >= 20 and all(e is None for e in after_t0), energies
