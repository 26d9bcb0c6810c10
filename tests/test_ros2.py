"""fusepose ros2: ROS 2 messages on rmw_zenoh's key space, decoded with rosbags."""
from __future__ import annotations

import struct
import threading

import numpy as np
import pytest
import zenoh
import zenoh.ext as zx
from rosbags.typesys import Stores, get_typestore

from clients import ros2
from common import config, quat
from common.config import resolve_bvh
from common.motion import load_motion
from common.skeleton import JOINTS, PARENTS, fk_reference
from common.wire import schema
from stack import TRACKER, wait_until

STORE = get_typestore(Stores.ROS2_JAZZY)
TF_HASH = STORE.hash_rihs01("tf2_msgs/msg/TFMessage")


@pytest.fixture(scope="module")
def pose():
    motion = load_motion(resolve_bvh("cmu_mb/05/05_02.bvh.gz", config.data_dir()))
    rng = np.random.default_rng(4)
    local = quat.normalize(np.tile(quat.IDENTITY, (len(JOINTS), 1))
                           + rng.normal(0, 0.2, (len(JOINTS), 4)))
    pos, rot = fk_reference(PARENTS, motion.skeleton.offsets, np.array([[0.1, -0.2, 2.6]]),
                            local[None])
    return schema.PoseMessage(type="pose", source=TRACKER, seq=3, t=1797000000.25, t_pub=0.0,
                              joints=JOINTS, parents=PARENTS, position=pos[0],
                              rotation=rot[0], state="tracking", lookup="optical",
                              visibility={}, energy=None)


def test_names_keys_and_tokens_have_rmw_zenohs_layout():
    assert ros2.dds_type("tf2_msgs/msg/TFMessage") == "tf2_msgs::msg::dds_::TFMessage_"
    assert ros2.mangle("/fusepose/skeleton") == "%fusepose%skeleton"
    assert ros2.qos_token(10) == "::,:,:,:,,"
    assert ros2.qos_token(100) == "::,100:,:,:,,"
    g = ros2.Graph(0, "a1b2")
    assert g.data_key("/tf", "tf2_msgs/msg/TFMessage", TF_HASH) == \
        f"0/tf/tf2_msgs::msg::dds_::TFMessage_/{TF_HASH}"
    assert g.node_token() == "@ros2_lv/0/a1b2/0/0/NN/%/%/fusepose"
    assert g.publisher_token(1, "/tf", "tf2_msgs/msg/TFMessage", TF_HASH, 100) == (
        f"@ros2_lv/0/a1b2/0/1/MP/%/%/fusepose/%tf/tf2_msgs::msg::dds_::TFMessage_/"
        f"{TF_HASH}/::,100:,:,:,,")
    assert TF_HASH.startswith("RIHS01_") and len(TF_HASH) == 7 + 64


def test_the_attachment_is_two_little_endian_int64_and_a_16_byte_gid():
    gid = bytes(range(16))
    raw = ros2.attachment(7, 1797000000123456789, gid)
    assert raw == struct.pack("<qq", 7, 1797000000123456789) + bytes([16]) + gid
    seq, stamp, back = zx.z_deserialize(tuple[zx.Int64, zx.Int64, bytes], zenoh.ZBytes(raw))
    assert (int(seq), int(stamp), back) == (7, 1797000000123456789, gid)


def test_tf_transforms_chain_back_to_the_tracked_joints(pose):
    m = ros2.Messages(root_frame="cam", frame_prefix="p0/")
    tf = STORE.deserialize_cdr(m.tf(pose), "tf2_msgs/msg/TFMessage")
    assert [t.child_frame_id for t in tf.transforms] == [f"p0/{j}" for j in JOINTS]
    parents = ["cam" if p < 0 else f"p0/{JOINTS[p]}" for p in PARENTS]
    assert [t.header.frame_id for t in tf.transforms] == parents
    assert (tf.transforms[0].header.stamp.sec, tf.transforms[0].header.stamp.nanosec) == \
        (1797000000, 250_000_000)
    # composing the transforms from the root frame gives back every joint
    world_p, world_q = {}, {}
    for j, (t, p) in enumerate(zip(tf.transforms, PARENTS)):
        v = t.transform.translation
        r = t.transform.rotation
        lp, lq = np.array([v.x, v.y, v.z]), np.array([r.w, r.x, r.y, r.z])
        if p < 0:
            world_p[j], world_q[j] = lp, lq
        else:
            world_p[j] = world_p[p] + quat.rotate(world_q[p], lp)
            world_q[j] = quat.mul(world_q[p], lq)
        np.testing.assert_allclose(world_p[j], pose.position[j], atol=1e-9)
        assert abs(abs(world_q[j] @ pose.rotation[j]) - 1.0) < 1e-9


def test_the_skeleton_marker_is_a_line_list_of_the_bones(pose):
    m = ros2.Messages(root_frame="cam")
    arr = STORE.deserialize_cdr(m.skeleton(pose), "visualization_msgs/msg/MarkerArray")
    (marker,) = arr.markers
    assert marker.type == marker.LINE_LIST and marker.header.frame_id == "cam"
    pts = np.array([[p.x, p.y, p.z] for p in marker.points]).reshape(-1, 2, 3)
    bones = [(p, j) for j, p in enumerate(PARENTS) if p >= 0]
    np.testing.assert_allclose(pts, [[pose.position[p], pose.position[j]] for p, j in bones])


def test_the_command_publishes_decodable_samples_with_attachments_and_tokens(replay_stack):
    from common.net.transport import loopback_config
    samples, lock = [], threading.Lock()

    def on_sample(s):
        with lock:
            samples.append((str(s.key_expr), s.payload.to_bytes(),
                            s.attachment.to_bytes() if s.attachment is not None else None))

    procs = replay_stack.procs
    procs.start("ros2", "ros2", "--domain", "7", "--name", "ros2")
    config_ = loopback_config(connect=[replay_stack.port], mode="client", shared_memory=False)
    try:
        with zenoh.open(config_) as session:
            session.declare_subscriber("7/**", on_sample)
            assert wait_until(lambda: len(samples) >= 40), procs.logs_text()
            tokens = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/7/**")
                      if r.ok is not None]
    finally:
        code = procs.stop("ros2")
    assert code == 0
    with lock:
        got = list(samples)
    marker_hash = STORE.hash_rihs01("visualization_msgs/msg/MarkerArray")
    keys = {f"7/tf/tf2_msgs::msg::dds_::TFMessage_/{TF_HASH}": "tf2_msgs/msg/TFMessage",
            f"7/fusepose/skeleton/visualization_msgs::msg::dds_::MarkerArray_/{marker_hash}":
            "visualization_msgs/msg/MarkerArray"}
    assert {k for k, _, _ in got} == set(keys)
    last = {}
    for key, payload, extra in got:
        assert payload[:4] == b"\x00\x01\x00\x00"             # CDR little-endian
        msg = STORE.deserialize_cdr(payload, keys[key])       # every sample decodes
        assert len(msg.transforms if hasattr(msg, "transforms") else msg.markers) >= 1
        seq, stamp, gid = zx.z_deserialize(tuple[zx.Int64, zx.Int64, bytes], zenoh.ZBytes(extra))
        assert int(seq) == last.get(key, int(seq) - 1) + 1 and len(gid) == 16 and int(stamp) > 0
        last[key] = int(seq)
    zid = tokens[0].split("/")[2]
    assert sorted(tokens) == sorted([
        f"@ros2_lv/7/{zid}/0/0/NN/%/%/fusepose",
        f"@ros2_lv/7/{zid}/0/1/MP/%/%/fusepose/%tf/tf2_msgs::msg::dds_::TFMessage_/"
        f"{TF_HASH}/::,100:,:,:,,",
        f"@ros2_lv/7/{zid}/0/2/MP/%/%/fusepose/%fusepose%skeleton/"
        f"visualization_msgs::msg::dds_::MarkerArray_/{marker_hash}/::,:,:,:,,"])
