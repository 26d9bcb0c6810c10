"""``fusepose export``: pose messages → BVH / CSV, read back by an independent
BVH parser (bvhio), by common.bvh and by the csv module."""
from __future__ import annotations

import csv
import dataclasses
import subprocess
import sys

import bvhio
import numpy as np
import pytest

from clients import export
from clients.export import (ExportError, UNITS, csv_header, fk_error, frame_numbers,
                            poses_to_bvh, read_poses, rest_offsets, to_world, write_bvh,
                            write_csv)
from common import config
from common.bvh import bvh_fk, load_bvh
from common.motion import load_motion
from common.skeleton import JOINTS, PARENTS, Skeleton, fk_reference
from common.wire import schema
from common.wire.recording import RecordingReader, RecordingWriter
from services import cli
from stack import HANG_BOUND_S, ROOT, TRACKER, synth_recording

SHORT_SECONDS = 1.5
EXACT_M = 1e-3        # truth is FK of the actor skeleton: anything above a millimetre is a bug
REQUIRED_M = 0.01     # the bound for tracked poses


@pytest.fixture(scope="module")
def synth_rec(tmp_path_factory):
    return synth_recording(tmp_path_factory.mktemp("export") / "short.rec", seconds=SHORT_SECONDS)


@pytest.fixture(scope="module")
def truth(synth_rec):
    track, meta, notes = read_poses(synth_rec, "truth")
    assert notes == []
    return track, meta


def bvhio_read(path) -> tuple[float, np.ndarray]:
    """Frame time and world joint positions (F, J, 3) in file units, by bvhio."""
    container = bvhio.readAsBvh(str(path))
    root = bvhio.convertBvhToHierarchy(container.Root).loadRestPose(recursive=True)
    by_name = {joint.Name: joint for joint, _, _ in root.layout()}
    assert tuple(by_name) == JOINTS
    frames = []
    for f in range(container.FrameCount):
        root.loadPose(f)
        frames.append([tuple(by_name[name].PositionWorld) for name in JOINTS])
    return container.FrameTime, np.array(frames)


def max_error(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.linalg.norm(got - want, axis=-1).max())


# ---------------------------------------------------------------- BVH of the truth

@pytest.mark.parametrize("units", ["cm", "m"])
def test_truth_bvh_read_back_by_bvhio_gives_the_recorded_positions(truth, tmp_path, units):
    track, meta = truth
    offsets, how = rest_offsets(track, meta)
    assert how == "the recording's actor"
    motion = poses_to_bvh(track, offsets)
    assert motion.n_frames == len(track) and motion.pose_index.tolist() == list(range(len(track)))
    out = tmp_path / f"truth-{units}.bvh"
    write_bvh(out, motion, units)
    frame_time, pos = bvhio_read(out)
    err = max_error(pos / UNITS[units], track.positions)
    print(f"\ntruth -> BVH ({units}) -> bvhio: max position error {err * 1000:.4f} mm")
    assert err < EXACT_M
    assert frame_time == pytest.approx(1 / 30, abs=1e-6)
    # The poses move (a BVH repeating one frame would fail).
    assert np.ptp(track.positions, axis=0).max() > 0.05


def test_metres_are_read_right_by_common_bvh(truth, tmp_path):
    track, meta = truth
    out = tmp_path / "truth-m.bvh"
    write_bvh(out, poses_to_bvh(track, rest_offsets(track, meta)[0]), "m")
    clip = load_bvh(out)
    # Without LHipJoint/RHipJoint it is not a full CMU MB rig: read as "generic", metres.
    assert clip.rig == "generic" and clip.joint_names == JOINTS
    assert clip.parents.tolist() == PARENTS.tolist() and len(clip.end_site_parents) == 5
    assert clip.channels[0] == export.ROOT_CHANNELS and clip.channels[1] == export.JOINT_CHANNELS
    pos, _ = bvh_fk(clip)
    err = max_error(pos, track.positions)
    print(f"\ntruth -> BVH (m) -> common.bvh: max position error {err * 1000:.4f} mm")
    assert err < EXACT_M


def test_world_frame_is_the_clip_world(truth, tmp_path):
    track, meta = truth
    world = to_world(track, meta)
    motion = load_motion(config.data_dir() / "mocap" / meta["bvh"])
    root_pos, local = motion.sample(meta["bvh_start"] + track.seq / meta["fps"])
    clip_pos, _ = fk_reference(PARENTS, motion.skeleton.offsets, root_pos, local)
    assert max_error(world.positions, clip_pos) < EXACT_M
    out = tmp_path / "world.bvh"
    write_bvh(out, poses_to_bvh(world, rest_offsets(world, meta)[0]), "m")
    assert max_error(bvhio_read(out)[1], clip_pos) < EXACT_M
    # Camera space is not the world: the floor is at y = 0 only in the world.
    feet = [JOINTS.index("LeftToeBase"), JOINTS.index("RightToeBase")]
    assert abs(world.positions[:, feet, 1].min()) < 0.1 < abs(track.positions[:, feet, 1].min())
    with pytest.raises(ExportError, match="no camera_from_world"):
        to_world(track, {})


def test_estimated_offsets_are_the_actor_when_positions_come_from_fk(truth, tmp_path):
    track, meta = truth
    offsets, how = rest_offsets(track, {})
    assert how == f"estimated from {len(track)} poses"
    actor = Skeleton.from_meta(meta["actor"]).offsets
    np.testing.assert_allclose(offsets[1:], actor[1:], atol=1e-6)
    assert fk_error(track, offsets).max() < 1e-6
    with pytest.raises(ExportError, match="no actor"):
        rest_offsets(track, {}, "actor")


def test_a_gap_repeats_the_pose_before_it(truth):
    track, meta = truth
    keep = np.r_[0:5, 8:len(track)]                       # poses 5, 6, 7 lost
    gappy = dataclasses.replace(track, t=track.t[keep], seq=track.seq[keep],
                                positions=track.positions[keep], rotations=track.rotations[keep])
    offsets = rest_offsets(track, meta)[0]
    motion = poses_to_bvh(gappy, offsets)
    assert motion.n_frames == len(track)                  # the timeline keeps its length
    assert motion.pose_index[4:9].tolist() == [4, 4, 4, 4, 5]
    np.testing.assert_array_equal(motion.root_pos[5], gappy.positions[4, 0])
    assert poses_to_bvh(gappy, offsets, fill_gaps=False).n_frames == len(track) - 3


def test_frame_numbers_follow_time_and_never_merge_two_poses():
    assert frame_numbers(np.array([0, 1, 5, 6]) * 0.1, 0.1).tolist() == [0, 1, 5, 6]
    # Jitter: a pose early by 0.8 frame still gets a frame of its own.
    assert frame_numbers(np.array([0, 1, 2, 3, 3.2, 5, 6]) / 30, 1 / 30).tolist() == list(range(7))


def test_a_single_pose_gets_the_default_frame_time(truth, tmp_path):
    track, meta = truth
    one = dataclasses.replace(track, t=track.t[:1], seq=track.seq[:1],
                              positions=track.positions[:1], rotations=track.rotations[:1])
    out = tmp_path / "one.bvh"
    write_bvh(out, poses_to_bvh(one, rest_offsets(one, meta)[0]))
    frame_time, pos = bvhio_read(out)
    assert pos.shape == (1, len(JOINTS), 3) and frame_time == pytest.approx(1 / 30)


# ---------------------------------------------------------------- CSV

def test_csv_read_back_by_the_csv_module(truth, tmp_path):
    track, _ = truth
    out = tmp_path / "truth.csv"
    write_csv(out, track, quaternions=True)
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == csv_header(JOINTS, quaternions=True)
    assert len(rows) == len(track)
    pos = np.array([[[float(r[f"{j}_{a}"]) for a in "xyz"] for j in JOINTS] for r in rows])
    rot = np.array([[[float(r[f"{j}_q{a}"]) for a in "wxyz"] for j in JOINTS] for r in rows])
    assert max_error(pos, track.positions) < 1e-5
    np.testing.assert_allclose(rot, track.rotations, atol=1e-6)
    np.testing.assert_allclose([float(r["t"]) for r in rows], track.t, atol=1e-6)
    assert [int(r["seq"]) for r in rows] == track.seq.tolist()
    assert {(r["state"], r["lookup"]) for r in rows} == {("tracking", "none")}
    write_csv(out, track)
    with open(out, newline="") as f:
        assert next(csv.reader(f)) == csv_header(JOINTS)


# ---------------------------------------------------------------- sources and states

@pytest.fixture(scope="module")
def two_trackers(synth_rec, tmp_path_factory):
    """The truth re-sent as pose messages of trackers "a" and "b" (every 4th of
    "b" lost), one malformed pose payload and the file cut inside the last record."""
    path = tmp_path_factory.mktemp("export") / "two.rec"
    with RecordingWriter(path, {}) as rec:
        rec.write("fusepose/pose/a", 0.0, b"\x81\xa1v\x01")     # a map without type
        for t_recv, msg in _truth_messages(synth_rec):
            for name in ("a", "b"):
                state = "lost" if name == "b" and msg.seq % 4 == 0 else "tracking"
                pose = dataclasses.replace(msg, type="pose", source=name, state=state,
                                           in_view=None)
                rec.write(f"fusepose/pose/{name}", t_recv, schema.encode(pose))
    path.write_bytes(path.read_bytes()[:-3])        # the last pose of "b" is cut
    return path


def _truth_messages(path):
    for key, t_recv, payload in RecordingReader(path):
        if "/truth/" in key:
            yield t_recv, schema.decode(payload)


def test_sources_states_and_notes(two_trackers, truth):
    with pytest.raises(ExportError, match=r"from 2 sources \(a, b\); choose one with --tracker"):
        read_poses(two_trackers)
    with pytest.raises(ExportError, match=r"no pose messages from 'c' \(there are: a, b\)"):
        read_poses(two_trackers, tracker="c")
    with pytest.raises(ExportError, match=r"no truth messages .* try --source pose"):
        read_poses(two_trackers, "truth")
    track, _, notes = read_poses(two_trackers, tracker="b", states=("tracking",))
    n = len(truth[0])
    lost = len(range(0, n, 4))
    cut = 0 if (n - 1) % 4 == 0 else 1
    assert len(track) == n - lost - cut and set(track.states) == {"tracking"}
    assert len(read_poses(two_trackers, tracker="a")[0]) == n
    assert notes == ["1 malformed pose messages skipped", "the file ends inside a record (skipped)"]
    with pytest.raises(ExportError, match=r"in state init \(there are: lost \d+, tracking \d+\)"):
        read_poses(two_trackers, tracker="b", states=("init",))


def test_a_source_that_changes_its_skeleton_is_refused(truth, tmp_path):
    track, _ = truth
    path = tmp_path / "mixed.rec"
    with RecordingWriter(path, {}) as rec:
        for k, joints in enumerate([JOINTS, ("Pelvis",) + JOINTS[1:]]):
            msg = schema.PoseMessage(type="pose", source="x", seq=k, t=float(k), t_pub=float(k),
                                     joints=joints, parents=PARENTS,
                                     position=track.positions[k], rotation=track.rotations[k],
                                     state="tracking", lookup="optical")
            rec.write("fusepose/pose/x", float(k), schema.encode(msg))
    with pytest.raises(ExportError, match=r"change their joints or parents \(seq 1\)"):
        read_poses(path)


# ---------------------------------------------------------------- the command line

def _cli(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.cli", "export", *argv], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _check_one_line_error(what: str, code: int, stdout: str, stderr: str) -> None:
    assert code == 2, (what, stderr)
    assert stderr.count("\n") == 1 and stderr.startswith("fusepose export: "), (what, stderr)
    assert what in stderr and "Traceback" not in stderr and stdout == ""


def test_bad_recordings_exit_2_with_one_line_in_a_child_process(tmp_path):
    corrupt = tmp_path / "corrupt.rec"
    RecordingWriter(corrupt, {}).close()
    with open(corrupt, "ab") as f:
        f.write(b"\xc1" + bytes(100))                  # 0xc1: never a msgpack byte
    out = str(tmp_path / "x.bvh")
    cases = {"cannot open": [str(tmp_path / "missing.rec"), "--bvh", out],
             "not msgpack": [str(corrupt), "--bvh", out]}
    procs = {what: _cli(*argv) for what, argv in cases.items()}    # in parallel: start-up dominates
    for what, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=HANG_BOUND_S)
        _check_one_line_error(what, proc.returncode, stdout, stderr)


def test_bad_inputs_exit_2_with_one_line(synth_rec, two_trackers, tmp_path, capsys):
    text = tmp_path / "notes.txt"
    text.write_text("not a recording\n")
    cut = tmp_path / "cut.rec"
    cut.write_bytes(synth_rec.read_bytes()[:40])
    out = str(tmp_path / "x.bvh")
    cases = {
        "not a recording": [str(text), "--bvh", out],
        "truncated header": [str(cut), "--bvh", out],
        "no pose messages (it holds truth from kinect0); try --source truth":
            [str(synth_rec), "--bvh", out],
        "from 2 sources (a, b); choose one with --tracker": [str(two_trackers), "--csv", out],
        "nothing to write": [str(synth_rec)],
        "cannot write the BVH": [str(synth_rec), "--source", "truth",
                                 "--bvh", str(tmp_path / "no" / "x.bvh")],
        "no camera_from_world": [str(two_trackers), "--tracker", "a", "--frame", "world",
                                 "--csv", str(tmp_path / "x.csv")],
    }
    for what, argv in cases.items():
        code = cli.main(["export", *argv])
        captured = capsys.readouterr()
        _check_one_line_error(what, code, captured.out, captured.err)


# ---------------------------------------------------------------- end to end

def _record_poses(stack, path, meta: dict, count: int) -> list:
    """``count`` poses from the stack's tracker into a recording, as published."""
    got = []
    with stack.client(tracker=TRACKER) as client, RecordingWriter(path, meta) as rec:
        for pose in client.poses(timeout=HANG_BOUND_S):
            rec.write(client.keys.pose(TRACKER), pose.t_recv, schema.encode(pose.message))
            got.append(pose)
            if len(got) == count:
                break
    return sorted(got, key=lambda p: p.t)


def _bvh_error(bvh, poses) -> tuple[float, int]:
    """Max distance between bvhio's FK and each pose at its BVH frame (its time
    since the first pose in frame times, at least one after the previous), and
    the frame count."""
    frame_time, pos = bvhio_read(bvh)
    frames: list[int] = []
    for p in poses:
        f = round((p.t - poses[0].t) / frame_time)
        frames.append(max(f, frames[-1] + 1) if frames else f)
    assert frames[-1] == len(pos) - 1
    want = np.array([p.positions for p in poses])
    return max_error(pos[frames] / UNITS["cm"], want), len(pos)


def test_end_to_end_tracked_poses_to_bvh_and_csv(replay_stack, tmp_path):
    rec = tmp_path / "poses.rec"
    poses = _record_poses(replay_stack, rec, {}, 45)
    bvh, table = tmp_path / "poses.bvh", tmp_path / "poses.csv"
    proc = _cli(str(rec), "--bvh", str(bvh), "--csv", str(table))
    stdout, stderr = proc.communicate(timeout=HANG_BOUND_S)
    assert proc.returncode == 0, stderr
    assert f"45 pose messages of {TRACKER}" in stdout and "rest skeleton: estimated" in stdout
    err, frames = _bvh_error(bvh, poses)
    print(f"\ntracked poses -> BVH (estimated skeleton) -> bvhio: max position error "
          f"{err * 1000:.4f} mm over {frames} frames\n{stdout}")
    assert err < REQUIRED_M
    with open(table, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["seq"]) for r in rows] == [p.seq for p in poses]
    assert max_error(np.array([[float(r[f"Head_{a}"]) for a in "xyz"] for r in rows]),
                     np.array([p.position_of("Head") for p in poses])) < 1e-5


def test_end_to_end_with_the_actor_skeleton(replay_stack, tmp_path, capsys):
    rec = tmp_path / "poses-actor.rec"
    actor = RecordingReader(replay_stack.recording).meta["actor"]
    poses = _record_poses(replay_stack, rec, {"actor": actor}, 30)
    bvh = tmp_path / "poses-actor.bvh"
    assert cli.main(["export", str(rec), "--bvh", str(bvh)]) == 0
    stdout = capsys.readouterr().out
    assert "rest skeleton: the recording's actor" in stdout
    err, frames = _bvh_error(bvh, poses)
    with capsys.disabled():
        print(f"\ntracked poses -> BVH (actor skeleton) -> bvhio: max position error "
              f"{err * 1000:.4f} mm over {frames} frames\n{stdout}")
    assert err < REQUIRED_M


OTHER_ACTOR_CLIP = "cmu_daz/13/13_09.bvh.gz"   # another subject than the stack's gateways


def test_a_tracker_on_another_actor_exports_on_its_own_skeleton(replay_stack, tmp_path, capsys):
    """``fusepose record`` + ``fusepose export`` of a tracker whose actor differs from
    the one the gateways announce: the BVH is built on the tracker's skeleton (its
    info), so FK of the file gives back the tracked joints; on the gateways' actor
    the joints would be centimetres off."""
    other, rec = "trk-other", tmp_path / "other.rec"
    replay_stack.procs.start(other, "tracker", "--id", other, "--db", str(replay_stack.db),
                             "--actor-clip", OTHER_ACTOR_CLIP)
    try:
        with replay_stack.client(tracker=other) as client:
            assert client.latest(timeout=HANG_BOUND_S) is not None, \
                replay_stack.procs.logs_text()
        subprocess.run([sys.executable, "-m", "services.cli", "record", "-o", str(rec),
                        "--keys", f"pose/{other}", "--seconds", "2", *replay_stack.net],
                       cwd=ROOT, check=True, capture_output=True, timeout=HANG_BOUND_S)
    finally:
        replay_stack.procs.stop(other)
    meta = RecordingReader(rec).meta
    tracked = Skeleton.from_meta(meta["trackers"][other]["actor"])
    gateways = Skeleton.from_meta(meta["actor"])
    assert meta["actor_from"] == "gateway replay-depth"
    assert np.abs(np.asarray(tracked.offsets) - np.asarray(gateways.offsets)).max() > 0.02
    track, _, _ = read_poses(rec, "pose", other)
    assert fk_error(track, np.asarray(gateways.offsets)).max() > 0.02   # the old export's error
    bvh = tmp_path / "other.bvh"
    assert cli.main(["export", str(rec), "--bvh", str(bvh), "--tracker", other]) == 0
    assert f"rest skeleton: the skeleton tracker {other} tracked with" in capsys.readouterr().out
    frame_time, pos = bvhio_read(bvh)
    frames = export.frame_numbers(track.t, frame_time)
    err = max_error(pos[frames] / UNITS["cm"], track.positions)
    with capsys.disabled():
        print(f"\n{len(track)} poses of a tracker on another actor -> BVH -> bvhio: "
              f"max position error {err * 1000:.4f} mm")
    assert err < EXACT_M
