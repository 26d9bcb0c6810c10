"""End to end: a real CMU clip through ``fusepose synth`` into a recording."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from common import config, quat
from common.body import BodyModel
from common.bvh import bvh_fk, load_bvh
from common.camera import Intrinsics
from common.motion import SOURCES, load_motion
from common.sensors import IMU_BONE_INDEX, MOUNTS
from common.sim.imu_model import W_CAMERA_TO_IMU, ImuParams
from common.sim.rig import RigSettings, SyntheticRig
from common.sim.synthesis import synthesize
from common.skeleton import JOINTS
from common.tracker.segmentation import Segmenter
from common.wire.recording import RecordingReader, read_messages

CLIP = "cmu_mb/05/05_02.bvh.gz"
DAZ_CLIP = "cmu_daz/13/13_18.bvh.gz"
SECONDS = 1.5


@pytest.fixture(scope="module")
def data():
    return config.data_dir()


@pytest.fixture(scope="module")
def recording(tmp_path_factory, data):
    out = tmp_path_factory.mktemp("synth") / "clip.rec"
    preview = out.parent / "preview"
    report = synthesize(data / "mocap" / CLIP, out, data=data, seed=7, start=1.0,
                        seconds=SECONDS, preview=preview, show_progress=False)
    return out, report, preview


def _streams(path):
    out = {"depth": [], "imu": [], "truth": []}
    for key, _t, msg in read_messages(path):
        out[key.split("/")[1]].append(msg)
    return out


def test_recording_holds_all_streams_and_the_meta(recording):
    path, report, preview = recording
    meta = RecordingReader(path).meta
    for name in ("bvh", "bvh_scale", "bvh_start", "fps", "seed", "camera_from_world",
                 "imu_heading_offset", "noise", "actor", "intrinsics"):
        assert name in meta, name
    assert meta["bvh"] == CLIP and meta["seed"] == 7 and meta["bvh_start"] == 1.0
    s = _streams(path)
    n = int(np.floor(SECONDS * 30 + 1e-9)) + 1
    assert len(s["depth"]) == len(s["truth"]) == n == report.frames
    assert [m.seq for m in s["truth"]] == list(range(n))
    assert len(list(preview.glob("*.png"))) == 6


def test_depth_frames_show_a_plausible_person(recording):
    path, _, _ = recording
    s = _streams(path)
    intr = s["depth"][0].intrinsics()
    seg = Segmenter(intr)
    for depth, truth in list(zip(s["depth"], s["truth"]))[::9]:
        assert depth.width == 320 and depth.height == 240
        person = seg.segment(depth.image_u16(), depth.scale)
        # A 1.6-1.9 m person at 2.5-3 m covers a few thousand pixels at 320x240.
        assert 2000 < person.mask.sum() < 15000
        rows = np.flatnonzero(person.mask.any(axis=1))
        height_px = rows[-1] - rows[0]
        assert 0.8 * _projected_height(truth, intr) < height_px < 1.3 * _projected_height(truth, intr)
        # The measured surface lies just in front of the skeleton.
        assert abs(np.median(person.points[:, 2]) - truth.position[0, 2]) < 0.25


def _projected_height(truth, intr: Intrinsics) -> float:
    uv = intr.project(truth.position)
    return float(uv[:, 1].max() - uv[:, 1].min())


def test_imu_is_unit_and_faster_than_60_hz(recording):
    s = _streams(recording[0])
    t = np.array([m.t for m in s["imu"]])
    q = np.stack([m.quat for m in s["imu"]])
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-9)
    assert (len(t) - 1) / (t[-1] - t[0]) >= 60.0
    assert np.all(np.diff(t) > 0)
    assert s["imu"][0].names == ("root", "larm", "rarm", "lleg", "rleg", "head")


def test_imu_readings_follow_the_truth_bones(recording):
    """Readings ≈ H ∘ W ∘ G_b ∘ M_b ∘ E_b with the recorded heading offset and mounts."""
    path, _, _ = recording
    meta = RecordingReader(path).meta
    s = _streams(path)
    truth_t = np.array([m.t for m in s["truth"]])
    mount_err = np.asarray(meta["noise"]["imu_realised"]["mount_errors"])
    heading = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), meta["imu_heading_offset"])
    errors = []
    for m in s["imu"]:
        k = int(np.argmin(np.abs(truth_t - m.t)))
        if abs(truth_t[k] - m.t) > 0.004:
            continue  # compare only readings taken within 4 ms of a truth frame
        g = s["truth"][k].rotation[IMU_BONE_INDEX]
        expected = quat.mul(heading, quat.mul(W_CAMERA_TO_IMU, quat.mul(g, quat.mul(MOUNTS, mount_err))))
        errors.append(np.degrees(2 * quat.angle_between(expected, m.quat)))
    errors = np.concatenate(errors)
    assert len(errors) >= 6 * 10
    assert np.median(errors) < 3.0  # jitter 0.7° rms, drift and 4 ms of motion on top


def test_imu_exact_without_noise(data):
    """With jitter and drift off the reading is exactly the composed orientation."""
    motion = load_motion(data / "mocap" / CLIP)
    rig = SyntheticRig(motion, BodyModel.load("tracker", data=data), seed=3, bvh_start=1.0,
                       bvh_end=1.5, t0=1000.0, settings=RigSettings(),
                       imu=ImuParams(jitter_deg=0.0, drift_deg_per_min=0.0, walk_deg_per_sqrt_s=0.0))
    readings = rig.imu_model.read_until(1000.3, rig.global_rot_at)
    g = rig.global_rot_at(readings.t_true)[:, IMU_BONE_INDEX]
    heading = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), rig.imu_model.heading_offset)
    expected = quat.mul(heading, quat.mul(W_CAMERA_TO_IMU, quat.mul(g, quat.mul(
        MOUNTS, rig.imu_model.mount_errors))))
    assert np.max(quat.angle_between(expected, readings.quat)) < 1e-7


@pytest.mark.parametrize("clip", [CLIP, DAZ_CLIP])
def test_truth_is_bvh_fk_placed_by_camera_from_world(tmp_path, data, clip):
    out = tmp_path / "t.rec"
    synthesize(data / "mocap" / clip, out, data=data, seed=1, seconds=0.5, show_progress=False)
    meta = RecordingReader(out).meta
    bvh = load_bvh(data / "mocap" / clip)
    m = np.asarray(meta["camera_from_world"])
    truths = [msg for key, _, msg in read_messages(out, "fusepose/truth")]
    frames = [int(round((meta["bvh_start"] + k / meta["fps"]) / bvh.frame_time)) for k in range(len(truths))]
    world, _ = bvh_fk(bvh, frames)  # metres, BVH world
    cam = world @ m[:3, :3].T + m[:3, 3]
    # tracker joint -> the BVH joint it sits on (end sites are not BVH joints)
    sources = {n: src for n, (src, _) in SOURCES[bvh.rig].items() if not src.startswith("end:")}
    ours = [JOINTS.index(n) for n in sources]
    names = [bvh.joint_names.index(src) for src in sources.values()]
    assert len(ours) >= 20
    for k, truth in enumerate(truths):
        assert truth.t == pytest.approx(meta["t0"] + k / meta["fps"])
        err = np.linalg.norm(truth.position[ours] - cam[k, names], axis=-1)
        assert err.max() < 1e-3


def test_cli_sets_the_imus_drift_and_mounting(tmp_path):
    """--imu-drift and --imu-mount reach the IMU model: its parameters and realised
    draws are in the meta (for tests to compare; the tracker never reads them)."""
    out = tmp_path / "imu.rec"
    run = subprocess.run([sys.executable, "-m", "services.cli", "synth", CLIP, "-o", str(out),
                          "--seconds", "0.3", "--imu-drift", "30", "--imu-mount", "90"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    noise = RecordingReader(out).meta["noise"]
    assert noise["imu"]["drift_deg_per_min"] == 30.0 and noise["imu"]["mount_error_deg"] == 90.0
    mounts = np.array(noise["imu_realised"]["mount_errors"])
    angles = np.degrees(2 * np.arccos(np.clip(np.abs(mounts[:, 0]), 0, 1)))
    assert angles.max() <= 90.0 and angles.max() > 20.0
    assert np.abs(noise["imu_realised"]["drift_deg_per_min"]).max() > 5.0
    bad = subprocess.run([sys.executable, "-m", "services.cli", "synth", CLIP, "-o",
                          str(tmp_path / "x.rec"), "--imu-mount", "200"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "mount_error_deg" in bad.stderr and "Traceback" not in bad.stderr


def test_cli_reports_missing_and_malformed_clips(tmp_path):
    missing = subprocess.run([sys.executable, "-m", "services.cli", "synth", "nope.bvh", "-o",
                              str(tmp_path / "x.rec")], capture_output=True, text=True)
    assert missing.returncode == 2 and "no BVH file" in missing.stderr
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 zero\n CHANNELS 3 Xposition Yposition Zposition\n}\n"
                   "MOTION\nFrames: 1\nFrame Time: 0.0083333\n0 0 0\n")
    broken = subprocess.run([sys.executable, "-m", "services.cli", "synth", str(bad), "-o",
                             str(tmp_path / "x.rec")], capture_output=True, text=True)
    assert broken.returncode == 2
    assert "bad.bvh:4" in broken.stderr and "Traceback" not in broken.stderr


def test_demo_runs(tmp_path):
    done = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--offline",
                           "--seconds", "0.5", "--output", str(tmp_path / "demo.rec")],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "fusepose/depth/kinect0" in done.stdout and "frames" in done.stdout
