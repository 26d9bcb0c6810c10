"""``fusepose osc``: tracked poses as VRChat's OSC trackers.

    fusepose osc --host 192.168.1.40 --port 9000 --connect tcp/192.168.1.20:7447

VRChat takes up to eight full-body trackers over OSC (UDP, port 9000 by
default): ``/tracking/trackers/N/position`` and ``/tracking/trackers/N/rotation``,
N = 1..8, three floats each, plus ``/tracking/trackers/head/position`` and
``/rotation``, which VRChat uses only to align the trackers' space with the
headset's.  Each tracked pose becomes one datagram per message (VRChat reads
plain messages), for these joints:

    1 hip (Hips)        2 chest (Spine1)
    3 left foot         4 right foot          (LeftFoot, RightFoot)
    5 left knee         6 right knee          (LeftLeg, RightLeg)
    7 left elbow        8 right elbow         (LeftForeArm, RightForeArm)
    head (Head)

Frames: Unity's, as ``fusepose vmc`` writes them (clients.vmc: +y up, the
floor ``--camera-height`` below the camera, +z from the scene towards the
camera, nothing mirrored).  A position is in metres; a rotation is the joint's
global rotation as Unity Euler angles in degrees (x, y, z), which Unity
applies z first, then x, then y: R = R_y R_x R_z.  VRChat calibrates each
tracker to its avatar bone, so a rotation rigid with the bone is what it
needs.  Lost poses are not sent (VRChat then holds the trackers).

Exit status: 0 after SIGTERM/SIGINT, 2 for bad options.
"""
from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable, Sequence

import numpy as np
from pythonosc.osc_message_builder import OscMessageBuilder

from clients.bridge import (PoseGate, UdpSender, add_bridge_args, add_udp_args,
                            run_udp_bridge)
from clients.vmc import DEFAULT_CAMERA_HEIGHT, unity_global_rotation, unity_point
from common import quat
from common.net.service import RateMeter
from common.net.transport import add_zenoh_args
from common.wire import schema

log = logging.getLogger("fusepose.osc")

DEFAULT_PORT = 9000            # VRChat's OSC input port
DEFAULT_NAME = "osc"

# (OSC tracker id, tracker joint)
TRACKERS: tuple[tuple[str, str], ...] = (
    ("1", "Hips"), ("2", "Spine1"), ("3", "LeftFoot"), ("4", "RightFoot"),
    ("5", "LeftLeg"), ("6", "RightLeg"), ("7", "LeftForeArm"), ("8", "RightForeArm"),
    ("head", "Head"),
)


class OscTrackerError(ValueError):
    """A pose the bridge cannot convert."""


def unity_euler(q: np.ndarray) -> np.ndarray:
    """Unity Euler angles (x, y, z) in degrees of quaternions (…, 4) w x y z:
    R = R_y(y) R_x(x) R_z(z), x in [-90, 90]."""
    m = quat.to_matrix(quat.normalize(np.asarray(q, dtype=np.float64)))
    x = np.arcsin(np.clip(-m[..., 1, 2], -1.0, 1.0))
    y = np.arctan2(m[..., 0, 2], m[..., 2, 2])
    z = np.arctan2(m[..., 1, 0], m[..., 1, 1])
    # At x = ±90° only y - z (or y + z) is defined: all of it goes to y.
    lock = np.abs(m[..., 1, 2]) > 1.0 - 1e-9
    y = np.where(lock, np.arctan2(-m[..., 2, 0], m[..., 0, 0]), y)
    z = np.where(lock, 0.0, z)
    return np.degrees(np.stack([x, y, z], axis=-1))


def tracker_messages(joints: Sequence[str], positions: np.ndarray, rotations: np.ndarray,
                     camera_height: float = DEFAULT_CAMERA_HEIGHT) -> list[bytes]:
    """The OSC datagrams of one pose (joint names, camera-space positions (J, 3) and
    global rotations (J, 4)): position then rotation of every tracker in TRACKERS."""
    missing = [j for _, j in TRACKERS if j not in joints]
    if missing:
        raise OscTrackerError(f"the pose lacks the joints {', '.join(missing)}")
    rows = [list(joints).index(j) for _, j in TRACKERS]
    pos = unity_point(np.asarray(positions, dtype=np.float64)[rows], camera_height)
    rot = unity_euler(unity_global_rotation(np.asarray(rotations, dtype=np.float64)[rows]))
    if not (np.isfinite(pos).all() and np.isfinite(rot).all()):
        raise OscTrackerError("the pose has non-finite positions or rotations")
    out = []
    for (tid, _), p, r in zip(TRACKERS, pos, rot):
        for what, values in (("position", p), ("rotation", r)):
            builder = OscMessageBuilder(f"/tracking/trackers/{tid}/{what}")
            for v in values:
                builder.add_arg(float(v), "f")
            out.append(builder.build().dgram)
    return out


class OscTrackerBridge:
    """Pose messages in, OSC tracker datagrams out through ``send``."""

    def __init__(self, send: Callable[[bytes], object], *, tracker: str = "*",
                 rate: float | None = None, camera_height: float = DEFAULT_CAMERA_HEIGHT,
                 clock: Callable[[], float] = time.monotonic):
        self._out = UdpSender(send, "OSC receiver", log)
        self.gate = PoseGate(tracker, log, rate, lost=False)
        self.camera_height = camera_height
        self._clock = clock
        self.counts = {"poses_sent": 0, "unusable": 0}
        self._rate = RateMeter()

    @property
    def tracker(self) -> str | None:
        return self.gate.tracker

    def on_pose(self, msg: schema.PoseMessage) -> bool:
        """Send one pose's trackers; False when skipped (other tracker, lost, rate, bad)."""
        if not self.gate.admit(msg.source, msg.state, self._clock()):
            return False
        try:
            datagrams = tracker_messages(msg.joints, msg.position, msg.rotation,
                                         self.camera_height)
        except OscTrackerError as exc:
            self.counts["unusable"] += 1
            log.debug("pose %s/%d skipped: %s", msg.source, msg.seq, exc)
            return False
        self._out.send_all(datagrams)
        self.counts["poses_sent"] += 1
        self._rate.tick()
        return True

    def stats(self) -> dict:
        """For the info reply (a zenoh thread: plain reads only)."""
        return {**self.gate.counts, **self.counts, "datagrams_sent": self._out.sent,
                "send_errors": self._out.errors,
                "pose_rate_hz": round(self._rate.rate(), 3), "tracker": self.tracker,
                "last_send_error": self._out.last_error}


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "osc", help="VRChat OSC trackers (UDP) from the tracked poses",
        description="Sends hip, chest, feet, knees and elbows of every tracked pose as "
                    "VRChat OSC trackers 1-8, and the head for alignment.")
    add_udp_args(p, DEFAULT_PORT, "VRChat machine", DEFAULT_CAMERA_HEIGHT)
    add_bridge_args(p, DEFAULT_NAME)
    add_zenoh_args(p)
    return p


def main(args: argparse.Namespace) -> int:
    return run_udp_bridge(
        args, "osc", lambda send, tracker: OscTrackerBridge(
            send, tracker=tracker, rate=args.rate, camera_height=args.camera_height),
        {"trackers": {tid: joint for tid, joint in TRACKERS}}, log)
