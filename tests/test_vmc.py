"""The VMC bridge: frame conversion against scipy, OSC packets, and the stream
received by python-osc from a real replay -> tracker stack over zenoh."""
from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from scipy.spatial.transform import Rotation

from clients import vmc
from clients.bridge import RateCap
from common import config, quat
from common.config import resolve_bvh
from common.motion import load_motion
from common.skeleton import DOF_AXIS, DOF_NAMES, INDEX, JOINTS, PARENTS, fk_reference
from common.wire import schema
from helpers import OscReceiver as Receiver
from stack import HANG_BOUND_S, TRACKER, wait_until

S = np.diag([-1.0, 1.0, 1.0])
M = np.diag([1.0, 1.0, -1.0])
FACING_CAMERA = quat.from_axis_angle([0.0, 1.0, 0.0], np.pi)   # rest +Z -> camera -z
STANDS_AT = np.array([0.2, -0.1, 2.5])                          # camera space, metres
HEIGHT = 0.9


@pytest.fixture(scope="module")
def motion():
    return load_motion(resolve_bvh("cmu_mb/05/05_02.bvh.gz", config.data_dir()))


def camera_pose(motion, local_rot: np.ndarray):
    """Positions and global rotations (camera space) of a pose facing the camera."""
    local = np.array(local_rot, dtype=np.float64)
    local[0] = quat.mul(FACING_CAMERA, local[0])
    pos, rot = fk_reference(PARENTS, motion.skeleton.offsets, STANDS_AT[None], local[None])
    return pos[0], rot[0]


def t_pose():
    return np.tile(quat.IDENTITY, (len(JOINTS), 1))


def convert(motion, local_rot):
    return vmc.unity_pose(JOINTS, *camera_pose(motion, local_rot), camera_height=HEIGHT)


def scipy_rot(q_wxyz) -> Rotation:
    q = np.asarray(q_wxyz)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def bone(name: str) -> int:
    return vmc.BONE_NAMES.index(name)


def assert_same_rotation(q_wxyz, expected: Rotation, atol=1e-9):
    np.testing.assert_allclose(scipy_rot(q_wxyz).as_matrix(), expected.as_matrix(), atol=atol)


def unity_fk(pose: vmc.UnityPose):
    """World positions and rotations of the bones, as Unity composes transforms."""
    root = scipy_rot(pose.root_rotation)
    world_rot, world_pos = {}, {}
    for (name, _, parent), p, q in zip(vmc.BONES, pose.bone_positions, pose.bone_rotations):
        prot = root if parent is None else world_rot[parent]
        ppos = pose.root_position if parent is None else world_pos[parent]
        world_pos[name] = ppos + prot.apply(p)
        world_rot[name] = prot * scipy_rot(q)
    return world_pos, world_rot


# --- conversion -------------------------------------------------------------------------

def test_mirror_is_S_R_S_and_a_global_rotation_M_G_S():
    r = Rotation.random(64, random_state=7)
    q = np.concatenate([r.as_quat()[:, 3:], r.as_quat()[:, :3]], axis=1)
    mirrored = scipy_rot(vmc.mirror_x(q)).as_matrix()
    np.testing.assert_allclose(mirrored, S @ r.as_matrix() @ S, atol=1e-12)
    assert not np.allclose(mirrored, r.as_matrix(), atol=1e-3)
    unity = scipy_rot(vmc.unity_global_rotation(q)).as_matrix()
    np.testing.assert_allclose(unity, M @ r.as_matrix() @ S, atol=1e-12)
    assert np.allclose(np.linalg.det(unity), 1.0)          # still proper rotations


def test_the_t_pose_facing_the_camera_is_identity_for_every_bone(motion):
    pose = convert(motion, t_pose())
    for name, q in zip(vmc.BONE_NAMES, pose.bone_rotations):
        assert_same_rotation(q, Rotation.identity()), name
    np.testing.assert_allclose(pose.root_position, [STANDS_AT[0], 0.0, -STANDS_AT[2]])
    np.testing.assert_allclose(pose.bone_positions[bone("Hips")], [0, STANDS_AT[1] + HEIGHT, 0])
    # Unity bone vectors: the avatar's left is -x, its front +z (S of the offsets).
    off = motion.skeleton.offsets
    np.testing.assert_allclose(pose.bone_positions[bone("LeftLowerArm")],
                               S @ off[INDEX["LeftForeArm"]], atol=1e-12)
    assert pose.bone_positions[bone("LeftUpperArm")][0] < -0.1 < 0.1 < \
        pose.bone_positions[bone("RightUpperArm")][0]
    assert pose.bone_positions[bone("LeftToes")][2] > 0.1


def test_unity_fk_of_the_sent_bones_puts_every_joint_where_the_tracker_has_it(motion):
    frame = motion.local_rot[len(motion.local_rot) // 2]
    pos, rot = camera_pose(motion, frame)
    pose = vmc.unity_pose(JOINTS, pos, rot, camera_height=HEIGHT)
    world_pos, world_rot = unity_fk(pose)
    for name, joint, _ in vmc.BONES:
        expected = M @ pos[INDEX[joint]] + [0.0, HEIGHT, 0.0]
        np.testing.assert_allclose(world_pos[name], expected, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(world_rot[name].as_matrix(),
                                   M @ scipy_rot(rot[INDEX[joint]]).as_matrix() @ S,
                                   atol=1e-9, err_msg=name)
    norms = np.linalg.norm(pose.bone_rotations, axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-12)


def test_folded_joints_go_into_the_child_relative_to_the_unity_parent(motion):
    local = t_pose()
    bend = Rotation.from_euler("xz", [20, 10], degrees=True)
    for folded in ("LowerBack", "Neck1"):
        local[INDEX[folded]] = np.roll(bend.as_quat(), 1)
    pose = convert(motion, local)
    for child in ("Spine", "Head"):
        assert_same_rotation(pose.bone_rotations[bone(child)],
                             Rotation.from_matrix(S @ bend.as_matrix() @ S))
    assert_same_rotation(pose.bone_rotations[bone("Chest")], Rotation.identity())
    assert_same_rotation(pose.bone_rotations[bone("Neck")], Rotation.identity())


def test_the_left_elbow_bent_90_degrees_about_its_hinge(motion):
    axis = DOF_AXIS[DOF_NAMES.index("LeftForeArm.hinge")]
    local = t_pose()
    local[INDEX["LeftForeArm"]] = quat.from_axis_angle(axis, np.pi / 2)
    pose = convert(motion, local)
    # Hand computation: a mirror across x = 0 keeps an axis' x, flips y and z.
    expected = Rotation.from_rotvec(np.pi / 2 * np.array([axis[0], -axis[1], -axis[2]]))
    assert_same_rotation(pose.bone_rotations[bone("LeftLowerArm")], expected)
    # In Unity terms: the forearm, along -x at rest, now comes forward (+z) and up.
    forearm = scipy_rot(pose.bone_rotations[bone("LeftLowerArm")]).apply(
        pose.bone_positions[bone("LeftHand")])
    forearm /= np.linalg.norm(forearm)
    assert forearm[2] > 0.7 and forearm[1] > 0.4 and abs(forearm[0]) < 0.2
    for other in ("RightLowerArm", "LeftUpperArm", "LeftHand"):
        assert_same_rotation(pose.bone_rotations[bone(other)], Rotation.identity())


def test_the_body_turned_90_degrees_to_its_left(motion):
    local = t_pose()
    local[0] = quat.from_axis_angle([0.0, 1.0, 0.0], np.pi / 2)   # +90° about +y
    pose = convert(motion, local)
    hips = pose.bone_rotations[bone("Hips")]
    # Unity is left-handed: a turn to the left is -90° about +y.
    assert_same_rotation(hips, Rotation.from_euler("y", -90, degrees=True))
    forward, left_at_rest = scipy_rot(hips).apply([0.0, 0.0, 1.0]), np.array([-1.0, 0.0, 0.0])
    np.testing.assert_allclose(forward, left_at_rest, atol=1e-12)
    # The same direction as the person's forward in camera space, mapped by M.
    _, rot = camera_pose(motion, local)
    np.testing.assert_allclose(forward, M @ quat.rotate(rot[0], [0.0, 0.0, 1.0]), atol=1e-12)


def test_the_left_arm_raised(motion):
    local = t_pose()
    local[INDEX["LeftArm"]] = quat.from_axis_angle([0.0, 0.0, 1.0], np.pi / 2)
    pos, _ = camera_pose(motion, local)
    assert pos[INDEX["LeftForeArm"], 1] > pos[INDEX["LeftArm"], 1] + 0.25   # raised indeed
    pose = convert(motion, local)
    assert_same_rotation(pose.bone_rotations[bone("LeftUpperArm")],
                         Rotation.from_rotvec([0.0, 0.0, -np.pi / 2]))
    upper = scipy_rot(pose.bone_rotations[bone("LeftUpperArm")]).apply(
        pose.bone_positions[bone("LeftLowerArm")])
    assert upper[1] / np.linalg.norm(upper) > 0.95
    assert_same_rotation(pose.bone_rotations[bone("RightUpperArm")], Rotation.identity())


def test_a_pose_without_the_humanoid_joints_is_refused(motion):
    pos, rot = camera_pose(motion, t_pose())
    keep = [i for i, j in enumerate(JOINTS) if j != "LeftToeBase"]
    with pytest.raises(vmc.VmcError, match="lacks the joints LeftToeBase"):
        vmc.unity_pose([JOINTS[i] for i in keep], pos[keep], rot[keep])


# --- protocol -------------------------------------------------------------------------------

def parse(datagrams):
    msgs = []
    for d in datagrams:
        assert OscBundle.dgram_is_bundle(d) and len(d) <= vmc.MAX_DATAGRAM
        msgs += [(m.address, list(m.params)) for m in OscBundle(d)]
    return msgs


def test_a_frame_packs_into_bundles_in_vmc_order_and_types(motion):
    local = t_pose()
    local[INDEX["LeftForeArm"]] = quat.from_axis_angle([0.0, -1.0, 0.0], 1.0)
    pose = convert(motion, local)
    datagrams = vmc.pack(vmc.frame_messages(pose, (1, 3, 0, 1), 12.5))
    assert len(datagrams) >= 2                                 # no IP fragments on a LAN
    msgs = parse(datagrams)
    assert [a for a, _ in msgs] == ["/VMC/Ext/Root/Pos"] + ["/VMC/Ext/Bone/Pos"] * 21 + \
        ["/VMC/Ext/OK", "/VMC/Ext/T"]
    assert msgs[0][1][0] == "root" and [m[1][0] for m in msgs[1:22]] == list(vmc.BONE_NAMES)
    for _, args in msgs[:22]:
        assert len(args) == 8 and all(isinstance(v, float) for v in args[1:])
    elbow = msgs[1 + bone("LeftLowerArm")][1]
    q = pose.bone_rotations[bone("LeftLowerArm")]
    np.testing.assert_allclose(elbow[4:], [q[1], q[2], q[3], q[0]], atol=1e-6)  # x y z w
    assert msgs[-2][1] == [1, 3, 0, 1] and msgs[-1][1] == [12.5]


def test_ok_follows_the_tracker_state():
    c = vmc.UNCALIBRATED
    seen = []
    for state in ("lost", "init", "tracking", "lost", "imu_only", "init"):
        c = vmc.calibration_after(state, c)
        seen.append(vmc.ok_arguments(state, c))
    assert seen == [(1, 0, 0, 0), (1, 2, 0, 1), (1, 3, 0, 1), (1, 3, 0, 0), (1, 3, 0, 1),
                    (1, 2, 0, 1)]


def test_the_rate_cap_keeps_the_average_and_passes_everything_without_a_cap():
    def admitted(hz, times):
        cap = RateCap(hz)
        return sum(cap.admit(t) for t in times)

    steady = np.arange(90) / 30.0                      # 3 s at 30 Hz
    assert admitted(None, steady) == admitted(60.0, steady) == 90
    assert abs(admitted(20.0, steady) - 60) <= 1 and abs(admitted(10.0, steady) - 30) <= 2
    jittery = steady + np.random.default_rng(3).uniform(-0.008, 0.008, 90)
    assert admitted(30.0, jittery) >= 88               # a 30 Hz cap passes a jittery 30 Hz
    assert abs(admitted(20.0, jittery) - 60) <= 2


def pose_message(motion, source=TRACKER, state="tracking", seq=1):
    pos, rot = camera_pose(motion, t_pose())
    return schema.PoseMessage(type="pose", source=source, seq=seq, t=time.time(),
                              t_pub=time.time(), joints=JOINTS, parents=PARENTS, position=pos,
                              rotation=rot, state=state, lookup="optical")


def test_the_bridge_counts_failed_sends_goes_on_and_follows_one_tracker(motion):
    sent, now = [], [0.0]

    def send(datagram):
        if now[0] < 0.1:
            raise ConnectionRefusedError(111, "Connection refused")
        sent.append(datagram)

    bridge = vmc.VmcBridge(send, clock=lambda: now[0])
    assert bridge.on_pose(pose_message(motion))           # converted, but nobody listens
    assert bridge.stats()["send_errors"] >= 2 and not sent
    now[0] = 0.2
    assert not bridge.on_pose(pose_message(motion, source="other"))
    assert bridge.on_pose(pose_message(motion, state="lost"))
    assert parse(sent)[-2][1] == [1, 3, 0, 0]     # calibrated before, lost now
    assert bridge.stats()["other_tracker"] == 1 and bridge.tracker == TRACKER
    now[0] = 2.0                                            # the first tracker went quiet
    assert bridge.on_pose(pose_message(motion, source="other"))
    assert bridge.tracker == "other" and bridge.counts["frames_sent"] == 3
    assert "ConnectionRefusedError" in bridge.stats()["last_send_error"]
    bridge.heartbeat()                                      # no pose: "not loaded" + time
    assert [a for a, _ in parse(sent[-1:])] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
    assert parse(sent[-1:])[0][1] == [0, 3, 0, 0]


# --- end to end: replay -> tracker -> fusepose vmc -> python-osc ------------------------------

def frames_of(messages):
    """Root/Pos + the Bone/Pos messages after it, per frame."""
    frames = []
    for _, address, args in messages:
        if address == "/VMC/Ext/Root/Pos":
            frames.append({"root": args, "bones": {}})
        elif address == "/VMC/Ext/Bone/Pos" and frames:
            frames[-1]["bones"][args[0]] = args[1:]
    return [f for f in frames if len(f["bones"]) == len(vmc.BONE_NAMES)]


def as_unity_pose(frame) -> vmc.UnityPose:
    def wxyz(v):
        return np.array([v[6], v[3], v[4], v[5]])
    bones = [frame["bones"][b] for b in vmc.BONE_NAMES]
    return vmc.UnityPose(np.array(frame["root"][1:4]), wxyz(frame["root"][1:]),
                         np.array([b[:3] for b in bones]), np.array([wxyz(b) for b in bones]))


def same_frame(a: vmc.UnityPose, b: vmc.UnityPose, atol=1e-5) -> bool:
    dots = np.abs(np.sum(a.bone_rotations * b.bone_rotations, axis=1))
    return bool(np.all(dots > 1 - atol) and np.allclose(a.bone_positions, b.bone_positions,
                                                        atol=atol)
                and np.allclose(a.root_position, b.root_position, atol=atol))


def test_the_vmc_stream_has_the_humanoid_bones_unit_quaternions_and_the_pose_rate(replay_stack):
    receiver = Receiver()
    procs = replay_stack.procs
    procs.start("vmc-stream", "vmc", "--port", str(receiver.port), "--name", "vmc-stream")
    try:
        assert wait_until(lambda: receiver.got("/VMC/Ext/Root/Pos")), procs.logs_text()
        with replay_stack.client(tracker=TRACKER) as client:
            before, t0, poses = len(receiver.messages), time.monotonic(), []
            for pose in client.poses(timeout=HANG_BOUND_S):
                poses.append(pose)
                if time.monotonic() - t0 > 3.0:
                    break
            span = time.monotonic() - t0
            time.sleep(0.2)                                 # the last frames' datagrams
            window = receiver.messages[before:]
            info = client.info("vmc-stream")
        assert procs.procs["vmc-stream"].poll() is None
    finally:
        code = procs.stop("vmc-stream")
        receiver.close()
    assert code == 0
    names = {m[2][0] for m in receiver.got("/VMC/Ext/Bone/Pos")}
    assert names == set(vmc.BONE_NAMES)
    quats = np.array([m[2][4:8] for m in receiver.got("/VMC/Ext/Bone/Pos")])
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-5)
    root = receiver.got("/VMC/Ext/Root/Pos")[-1][2]
    assert root[0] == "root" and np.isclose(np.linalg.norm(root[4:8]), 1.0, atol=1e-5)
    assert all(len(m[2]) == 4 and m[2][0] == 1 for m in receiver.got("/VMC/Ext/OK"))
    times = [m[2][0] for m in receiver.got("/VMC/Ext/T")]
    assert len(times) > 10 and times == sorted(times)
    # Every pose is sent: the frame rate is the pose rate, within broad bounds.
    frames = [as_unity_pose(f) for f in frames_of(window)]
    assert len(poses) > 20 and abs(len(frames) - len(poses)) <= max(4, 0.15 * len(poses))
    assert 10.0 < len(frames) / span < 60.0
    assert info["kind"] == "vmc" and info["stats"]["frames_sent"] > 0
    assert info["stats"]["send_errors"] == 0 and info["stats"]["tracker"] == TRACKER
    # The frames are the poses converted (float32 aside), nothing mixed up on the way.
    expected = [vmc.unity_pose(p.joints, p.positions, p.rotations) for p in poses]
    matched = sum(any(same_frame(f, e) for e in expected) for f in frames)
    assert matched >= 0.8 * len(frames), (matched, len(frames))
    # Nothing mirrored end to end: the avatar's left hip is on the avatar's left.
    world_pos, world_rot = unity_fk(frames[-1])
    left = world_rot["Hips"].apply([-1.0, 0.0, 0.0])
    assert np.dot(world_pos["LeftUpperLeg"] - world_pos["Hips"], left) > 0.05
    assert np.dot(world_pos["RightUpperLeg"] - world_pos["Hips"], left) < -0.05


def closed_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_bridge_survives_no_receiver_and_serves_one_that_appears(replay_stack):
    port = closed_udp_port()
    procs = replay_stack.procs
    procs.start("vmc-late", "vmc", "--port", str(port), "--name", "vmc-late")
    receiver = None
    try:
        with replay_stack.client() as client:
            def errors():
                info = client.info("vmc-late", timeout=0.5)
                return info if info and info["stats"]["send_errors"] >= 10 else None
            info = wait_until(errors)
            assert info, procs.logs_text()
            assert "ConnectionRefusedError" in info["stats"]["last_send_error"]
            assert procs.procs["vmc-late"].poll() is None
            receiver = Receiver(port)
            assert wait_until(lambda: len(receiver.got("/VMC/Ext/Bone/Pos")) >= 42)
    finally:
        code = procs.stop("vmc-late")
        if receiver is not None:
            receiver.close()
    assert code == 0
    assert {m[2][0] for m in receiver.got("/VMC/Ext/Bone/Pos")} == set(vmc.BONE_NAMES)
