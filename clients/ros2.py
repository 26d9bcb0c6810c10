"""``fusepose ros2``: tracked poses as ROS 2 messages on rmw_zenoh's key space.

    fusepose ros2 --domain 0 --connect tcp/192.168.1.20:7447

ROS 2 over rmw_zenoh is zenoh underneath: a publisher's samples go to the key
``<domain>/<topic without its slashes>/<pkg>::msg::dds_::<Type>_/<type hash>``
as CDR (little-endian, with its 4-byte encapsulation header), each with an
attachment of its sequence number, source time stamp (ns) and publisher gid,
and every node and publisher announces itself by a liveliness token under
``@ros2_lv/<domain>/...``, from which ``ros2 topic list``, ``ros2 node list``
and RViz build their graph.  So this bridge publishes, with no ROS
installation and no bridge process, as one node ``/fusepose``:

- ``/tf`` (``tf2_msgs/msg/TFMessage``): one transform per joint, each child
  frame the joint's name (``--frame-prefix`` before it) and its parent the
  skeleton's, the Hips' parent the ``--root-frame`` (default ``fusepose_camera``:
  the depth camera, DESIGN §3 axes: +z out of the lens, +y up, +x the camera's
  left; a camera optical frame is it turned 180° about z);
- ``/fusepose/skeleton`` (``visualization_msgs/msg/MarkerArray``): the bones as
  one LINE_LIST marker in the root frame.

The CDR payloads and type hashes come from ``rosbags`` (its Jazzy type store);
the attachment is zenoh-ext's serialisation of (int64, int64, 16 bytes), as
rmw_zenoh_cpp's ``AttachmentData`` writes it.  Key and token layouts follow
rmw_zenoh_cpp's ``liveliness_utils.cpp`` and ``attachment_helpers.cpp`` of its
zenoh 1.x line (Jazzy and later; docs/clients.md says what was checked).

Exit status: 0 after SIGTERM/SIGINT, 2 for bad options.
"""
from __future__ import annotations

import argparse
import hashlib
import logging
import sys
import time
from collections.abc import Sequence

import numpy as np

from clients.bridge import PoseGate, add_bridge_args, bridge_names, serve_poses
from common import quat
from common.net.service import RateMeter, Service, ServiceStopped
from common.net.transport import TransportError, add_zenoh_args, config_from_args
from common.wire import schema

log = logging.getLogger("fusepose.ros2")

DEFAULT_NAME = "ros2"
NODE = "fusepose"
TF_TOPIC = ("/tf", "tf2_msgs/msg/TFMessage", 100)          # tf2's broadcaster depth
SKELETON_TOPIC = ("/fusepose/skeleton", "visualization_msgs/msg/MarkerArray", 10)
DEFAULT_DEPTH = 10           # rmw's default QoS depth: not written in a token
EXIT_USAGE = 2


class Ros2Error(ValueError):
    """Bad options, or a pose the bridge cannot convert."""


def dds_type(name: str) -> str:
    """``pkg/msg/Type`` as rmw names it on the wire: ``pkg::msg::dds_::Type_``."""
    pkg, kind, typ = name.split("/")
    return f"{pkg}::{kind}::dds_::{typ}_"


def mangle(name: str) -> str:
    """A ROS name in a liveliness token: every / becomes % (an empty namespace: %)."""
    return name.replace("/", "%")


def qos_token(depth: int) -> str:
    """The QoS part of a token for reliable, volatile, keep-last ``depth``: what equals
    rmw's default profile is left empty."""
    return "::," + ("" if depth == DEFAULT_DEPTH else str(depth)) + ":,:,:,,"


def attachment(sequence: int, stamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's per-sample attachment: zenoh-ext serialisation of the sequence
    number, the source time stamp and the publisher's 16-byte gid."""
    import zenoh.ext as zx
    return zx.z_serialize((zx.Int64(sequence), zx.Int64(stamp_ns), bytes(gid))).to_bytes()


class Graph:
    """The keys and liveliness tokens of one node and its publishers in a domain."""

    def __init__(self, domain: int, zid: str, node: str = NODE, namespace: str = "/"):
        self.domain, self.zid, self.node, self.namespace = domain, zid, node, namespace

    def _entity(self, nid: int, eid: int, kind: str) -> str:
        return (f"@ros2_lv/{self.domain}/{self.zid}/{nid}/{eid}/{kind}/{mangle('/')}/"
                f"{mangle(self.namespace)}/{self.node}")

    def node_token(self) -> str:
        return self._entity(0, 0, "NN")

    def publisher_token(self, eid: int, topic: str, typename: str, type_hash: str,
                        depth: int) -> str:
        return (f"{self._entity(0, eid, 'MP')}/{mangle(topic)}/{dds_type(typename)}/"
                f"{type_hash}/{qos_token(depth)}")

    def data_key(self, topic: str, typename: str, type_hash: str) -> str:
        return f"{self.domain}/{topic.strip('/')}/{dds_type(typename)}/{type_hash}"


def gid_of(token: str) -> bytes:
    """A publisher's 16-byte gid, a hash of its liveliness token (rmw_zenoh hashes the
    token too, with XXH3-128; subscribers only compare gids, never recompute them)."""
    return hashlib.blake2b(token.encode(), digest_size=16).digest()


class Messages:
    """Pose messages -> the CDR payloads of /tf and /fusepose/skeleton (rosbags)."""

    def __init__(self, root_frame: str = "fusepose_camera", frame_prefix: str = ""):
        from rosbags.typesys import Stores, get_typestore
        self.store = get_typestore(Stores.ROS2_JAZZY)
        self.types = self.store.types
        self.root_frame, self.prefix = root_frame, frame_prefix

    def type_hash(self, typename: str) -> str:
        return self.store.hash_rihs01(typename)

    def _header(self, t: float, frame: str):
        T = self.types
        sec = int(np.floor(t))
        nanosec = min(int(round((t - sec) * 1e9)), 999_999_999)
        stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def frames(self, joints: Sequence[str]) -> list[str]:
        return [self.prefix + j for j in joints]

    def tf(self, pose: schema.PoseMessage) -> bytes:
        """One TransformStamped per joint: its position and rotation in its parent's frame."""
        T = self.types
        pos, rot = np.asarray(pose.position, float), np.asarray(pose.rotation, float)
        names = self.frames(pose.joints)
        out = []
        for j, p in enumerate(pose.parents):
            if p < 0:
                parent, t, q = self.root_frame, pos[j], rot[j]
            else:
                parent = names[p]
                t = quat.rotate(quat.conj(rot[p]), pos[j] - pos[p])
                q = quat.mul(quat.conj(rot[p]), rot[j])
            transform = T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]))
            out.append(T["geometry_msgs/msg/TransformStamped"](
                header=self._header(pose.t, parent), child_frame_id=names[j],
                transform=transform))
        return bytes(self.store.serialize_cdr(T["tf2_msgs/msg/TFMessage"](transforms=out),
                                              TF_TOPIC[1]))

    def skeleton(self, pose: schema.PoseMessage) -> bytes:
        """The bones (parent joint to joint) as one LINE_LIST marker in the root frame."""
        T = self.types
        Marker = T["visualization_msgs/msg/Marker"]
        pos = np.asarray(pose.position, float)
        points = [T["geometry_msgs/msg/Point"](x=v[0], y=v[1], z=v[2])
                  for j, p in enumerate(pose.parents) if p >= 0 for v in (pos[p], pos[j])]
        identity = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
        tracking = pose.state in ("tracking", "imu_only")
        marker = Marker(
            header=self._header(pose.t, self.root_frame), ns="fusepose", id=0,
            type=Marker.LINE_LIST, action=Marker.ADD, pose=identity,
            scale=T["geometry_msgs/msg/Vector3"](x=0.02, y=0.0, z=0.0),
            color=T["std_msgs/msg/ColorRGBA"](r=0.1 if tracking else 0.9, g=0.8, b=0.2, a=1.0),
            lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=500_000_000),
            frame_locked=False, points=points, colors=[], texture_resource="",
            texture=T["sensor_msgs/msg/CompressedImage"](
                header=self._header(0.0, ""), format="", data=np.zeros(0, np.uint8)),
            uv_coordinates=[], text="", mesh_resource="",
            mesh_file=T["visualization_msgs/msg/MeshFile"](filename="",
                                                            data=np.zeros(0, np.uint8)),
            mesh_use_embedded_materials=False)
        return bytes(self.store.serialize_cdr(
            T["visualization_msgs/msg/MarkerArray"](markers=[marker]), SKELETON_TOPIC[1]))


class Ros2Bridge:
    """Pose messages in; each one published on /tf and /fusepose/skeleton through
    ``put(key, payload, attachment)``.  ``graph`` gives the keys and tokens."""

    def __init__(self, graph: Graph, messages: Messages, put, tracker: str = "*",
                 clock=time.time):
        self.graph, self.messages, self._put, self._clock = graph, messages, put, clock
        self.gate = PoseGate(tracker, log, lost=False)
        self.topics = []
        for eid, (topic, typename, depth) in enumerate((TF_TOPIC, SKELETON_TOPIC), start=1):
            type_hash = messages.type_hash(typename)
            token = graph.publisher_token(eid, topic, typename, type_hash, depth)
            self.topics.append({"topic": topic, "type": typename, "token": token,
                                "key": graph.data_key(topic, typename, type_hash),
                                "gid": gid_of(token), "sequence": 0})
        self.counts = {"poses_sent": 0, "unusable": 0}
        self._rate = RateMeter()

    @property
    def tokens(self) -> list[str]:
        return [self.graph.node_token(), *(t["token"] for t in self.topics)]

    def on_pose(self, pose: schema.PoseMessage) -> bool:
        """Publish one pose on both topics; False when skipped (another tracker, lost, bad)."""
        if not self.gate.admit(pose.source, pose.state, time.monotonic()):
            return False
        try:
            payloads = (self.messages.tf(pose), self.messages.skeleton(pose))
        except (ValueError, IndexError) as exc:
            self.counts["unusable"] += 1
            log.debug("pose %s/%d skipped: %s", pose.source, pose.seq, exc)
            return False
        now_ns = int(self._clock() * 1e9)
        for topic, payload in zip(self.topics, payloads):
            topic["sequence"] += 1
            self._put(topic["key"], payload, attachment(topic["sequence"], now_ns, topic["gid"]))
        self.counts["poses_sent"] += 1
        self._rate.tick()
        return True

    def stats(self) -> dict:
        return {**self.gate.counts, **self.counts, "pose_rate_hz": round(self._rate.rate(), 3),
                "tracker": self.gate.tracker,
                "topics": {t["topic"]: {"key": t["key"], "samples": t["sequence"]}
                           for t in self.topics}}


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "ros2", help="tracked poses as ROS 2 /tf and markers on rmw_zenoh's key space",
        description="Publishes every tracked pose as tf2_msgs/TFMessage on /tf and a "
                    "visualization_msgs/MarkerArray on /fusepose/skeleton, as the ROS 2 "
                    "node /fusepose over rmw_zenoh (RViz sees them through rmw_zenohd).")
    p.add_argument("--domain", type=int, default=0, help="ROS domain id (default: 0)")
    p.add_argument("--root-frame", default="fusepose_camera",
                   help="the frame the Hips transform hangs from (default: fusepose_camera)")
    p.add_argument("--frame-prefix", default="",
                   help="put before every joint's frame name (e.g. person0/)")
    add_bridge_args(p, DEFAULT_NAME)
    add_zenoh_args(p)
    return p


def main(args: argparse.Namespace) -> int:
    try:
        name, tracker = bridge_names(args)
        if not 0 <= args.domain <= 232:
            raise Ros2Error(f"--domain {args.domain}: a ROS domain id is 0..232")
        zconfig = config_from_args(args)
        messages = Messages(args.root_frame, args.frame_prefix)
    except (Ros2Error, TransportError) as exc:
        print(f"fusepose ros2: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ImportError as exc:
        print(f"fusepose ros2: {exc}; install it with: pip install rosbags", file=sys.stderr)
        return EXIT_USAGE
    made: list[Ros2Bridge] = []   # the bridge needs the session's id; info asks it
    try:
        with Service("ros2", name, zconfig, args.prefix,
                     info_fn=lambda: made[0].stats() if made else {}, summary={
                "domain": args.domain, "node": f"/{NODE}", "root_frame": args.root_frame,
                "frame_prefix": args.frame_prefix, "tracker": tracker}) as svc:
            session = svc.session
            publishers: dict[str, object] = {}

            def put(key: str, payload: bytes, extra: bytes) -> None:
                if key not in publishers:
                    publishers[key] = session.declare_publisher(key)
                publishers[key].put(payload, attachment=extra)

            bridge = Ros2Bridge(Graph(args.domain, str(session.zid())), messages, put, tracker)
            made.append(bridge)
            tokens = [session.liveliness().declare_token(t) for t in bridge.tokens]
            log.info("ros2 %s: poses of %s -> domain %d, /tf and %s", name, tracker,
                     args.domain, SKELETON_TOPIC[0])
            serve_poses(svc, tracker, bridge.on_pose)
            for token in tokens:
                token.undeclare()
        log.info("ros2 %s stopped: %s (%d poses sent)", name, svc.stop_reason,
                 made[0].counts["poses_sent"] if made else 0)
        return 0
    except ServiceStopped:
        return 0
    except TransportError as exc:
        print(f"fusepose ros2: {exc}", file=sys.stderr)
        return EXIT_USAGE
