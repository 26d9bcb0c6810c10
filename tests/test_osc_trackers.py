"""fusepose osc: VRChat OSC trackers, checked with python-osc as the receiver."""
from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pythonosc.osc_message import OscMessage
from scipy.spatial.transform import Rotation

from clients import osc_trackers as osc
from clients.vmc import CAMERA_TO_UNITY
from common import config, quat
from common.config import resolve_bvh
from common.motion import load_motion
from common.skeleton import INDEX, JOINTS, PARENTS, fk_reference
from common.wire import schema
from helpers import OscReceiver
from stack import TRACKER, wait_until

FACING_CAMERA = quat.from_axis_angle([0.0, 1.0, 0.0], np.pi)   # rest +Z -> camera -z
STANDS_AT = np.array([0.2, -0.1, 2.5])
HEIGHT = 0.9
ADDRESSES = [f"/tracking/trackers/{tid}/{what}" for tid, _ in osc.TRACKERS
             for what in ("position", "rotation")]


@pytest.fixture(scope="module")
def motion():
    return load_motion(resolve_bvh("cmu_mb/05/05_02.bvh.gz", config.data_dir()))


def camera_pose(motion, hips_turn: float = 0.0):
    """The T-pose facing the camera, turned by ``hips_turn`` rad about the vertical."""
    local = np.tile(quat.IDENTITY, (len(JOINTS), 1))
    local[0] = quat.mul(quat.from_axis_angle([0.0, 1.0, 0.0], hips_turn), FACING_CAMERA)
    pos, rot = fk_reference(PARENTS, motion.skeleton.offsets, STANDS_AT[None], local[None])
    return pos[0], rot[0]


def unity_rotation(euler_xyz_deg) -> Rotation:
    """Unity's Quaternion.Euler(x, y, z): z first, then x, then y (extrinsic), i.e.
    intrinsic Y-X-Z."""
    x, y, z = euler_xyz_deg
    return Rotation.from_euler("YXZ", [y, x, z], degrees=True)


def decoded(datagrams) -> dict:
    return {m.address: np.array(m.params) for m in map(OscMessage, datagrams)}


def test_euler_angles_rebuild_the_quaternion_as_unity_applies_them():
    rng = np.random.default_rng(1)
    q = quat.normalize(rng.normal(size=(200, 4)))
    angles = osc.unity_euler(q)
    for qi, a in zip(q, angles):
        expected = Rotation.from_quat([qi[1], qi[2], qi[3], qi[0]]).as_matrix()
        np.testing.assert_allclose(unity_rotation(a).as_matrix(), expected, atol=1e-9)
    # gimbal lock: x = ±90°, the rest on y
    locked = Rotation.from_euler("YXZ", [30.0, 90.0, 20.0], degrees=True).as_quat()
    a = osc.unity_euler(np.array([locked[3], *locked[:3]]))
    assert a[0] == pytest.approx(90.0) and a[2] == 0.0
    np.testing.assert_allclose(unity_rotation(a).as_quat(), locked, atol=1e-9)


@pytest.mark.parametrize("turn_deg", [0.0, 90.0, -150.0])
def test_known_poses_land_where_unity_expects_them(motion, turn_deg):
    pos, rot = camera_pose(motion, np.radians(turn_deg))
    got = decoded(osc.tracker_messages(JOINTS, pos, rot, camera_height=HEIGHT))
    assert list(got) == ADDRESSES
    for tid, joint in osc.TRACKERS:
        p = pos[INDEX[joint]]
        expected = np.array([p[0], p[1] + HEIGHT, -p[2]])   # +y up, +z towards the camera
        np.testing.assert_allclose(got[f"/tracking/trackers/{tid}/position"], expected,
                                   atol=1e-6)
    hips = unity_rotation(got["/tracking/trackers/1/rotation"])
    facing = quat.rotate(rot[0], [0.0, 0.0, 1.0]) @ CAMERA_TO_UNITY
    left = quat.rotate(rot[0], [1.0, 0.0, 0.0]) @ CAMERA_TO_UNITY
    np.testing.assert_allclose(hips.apply([0.0, 0.0, 1.0]), facing, atol=1e-6)   # Unity +z: forward
    np.testing.assert_allclose(hips.apply([-1.0, 0.0, 0.0]), left, atol=1e-6)    # Unity -x: left
    if turn_deg == 0.0:   # facing the camera: the avatar faces +z unturned
        np.testing.assert_allclose(got["/tracking/trackers/1/rotation"], 0.0, atol=1e-6)


def test_a_pose_without_the_trackers_joints_is_refused(motion):
    pos, rot = camera_pose(motion)
    keep = [i for i, j in enumerate(JOINTS) if j != "LeftFoot"]
    with pytest.raises(osc.OscTrackerError, match="lacks the joints LeftFoot"):
        osc.tracker_messages([JOINTS[i] for i in keep], pos[keep], rot[keep])
    with pytest.raises(osc.OscTrackerError, match="non-finite"):
        osc.tracker_messages(JOINTS, np.full_like(pos, np.nan), rot)


def pose_message(pos, rot, state="tracking", source=TRACKER, seq=0):
    return schema.PoseMessage(type="pose", source=source, seq=seq, t=1.0, t_pub=1.0,
                              joints=JOINTS, parents=PARENTS, position=pos, rotation=rot,
                              state=state, lookup="optical", visibility={}, energy=None)


def test_the_bridge_sends_over_udp_skips_lost_and_counts_what_it_cannot_send(motion):
    receiver = OscReceiver()
    pos, rot = camera_pose(motion, 0.3)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.connect(("127.0.0.1", receiver.port))
            bridge = osc.OscTrackerBridge(sock.send, camera_height=HEIGHT)
            assert bridge.on_pose(pose_message(pos, rot))
            assert not bridge.on_pose(pose_message(pos, rot, state="lost"))
            assert wait_until(lambda: len(receiver.messages) >= len(ADDRESSES))
        expected = decoded(osc.tracker_messages(JOINTS, pos, rot, camera_height=HEIGHT))
        assert [m[1] for m in receiver.messages] == ADDRESSES
        for _, address, args in receiver.messages:
            np.testing.assert_allclose(args, expected[address], rtol=1e-6, atol=1e-5)  # float32
        s = bridge.stats()
        assert (s["poses_sent"], s["skipped_lost"], s["unusable"]) == (1, 1, 0)
        assert s["datagrams_sent"] == len(ADDRESSES) and s["send_errors"] == 0
    finally:
        receiver.close()

    def refused(datagram):
        raise ConnectionRefusedError(111, "Connection refused")

    bridge = osc.OscTrackerBridge(refused)
    assert bridge.on_pose(pose_message(pos, rot))
    assert bridge.stats()["send_errors"] == len(ADDRESSES)


def test_the_command_sends_the_replayed_poses(replay_stack):
    receiver = OscReceiver()
    procs = replay_stack.procs
    procs.start("osc", "osc", "--port", str(receiver.port), "--name", "osc")
    try:
        assert wait_until(lambda: all(len(receiver.got(a)) >= 10 for a in ADDRESSES)), \
            procs.logs_text()
        began = time.monotonic()
        time.sleep(2.0)
        rates = {a: sum(began <= t < began + 2.0 for t, _, _ in receiver.got(a)) / 2.0
                 for a in ADDRESSES}
        with replay_stack.client() as client:
            info = client.info("osc", timeout=5.0)
        assert info["stats"]["poses_sent"] >= 10 and info["stats"]["send_errors"] == 0
    finally:
        code = procs.stop("osc")
        receiver.close()
    assert code == 0
    print(f"\n[osc] {min(rates.values()):.1f}-{max(rates.values()):.1f} Hz per tracker address")
    assert min(rates.values()) >= 25.0   # every tracker at the replay's 30 poses/s
    for a in ADDRESSES:
        assert all(len(args) == 3 and np.isfinite(args).all() for _, _, args in receiver.got(a))
