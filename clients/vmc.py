"""``fusepose vmc``: tracked poses as VMC protocol (OSC over UDP) for game engines.

    fusepose vmc --host 192.168.1.30 --port 39539 --connect tcp/192.168.1.20:7447

Each pose of ``{prefix}/pose/{tracker}`` becomes one frame of the Virtual
Motion Capture protocol, the way a VMC "performer" drives a "marionette"
(EVMC4U in Unity, VMC4UE in Unreal, Godot, VMC4B in Blender, VSeeFace):
``/VMC/Ext/Root/Pos``, ``/VMC/Ext/Bone/Pos`` for 21 Unity humanoid bones,
``/VMC/Ext/OK`` and ``/VMC/Ext/T``, packed into OSC bundles that each fit
one Ethernet frame.

The conversion (pure numpy, below) writes a *normalised humanoid*: every
bone's rest frame is the avatar's, so the T-pose has identity local
rotations, in Unity's left-handed frame (+x right, +y up, +z forward):

* The avatar's world: origin on the floor below the depth camera, +y up,
  +x the camera's left, +z from the scene towards the camera.  Points map as
  ``(x, y, z)_camera -> (x, y + camera_height, -z)``.  A person facing the
  camera is an avatar facing +z (Unity's default): it faces a viewer at the
  camera, and nothing is mirrored (the person's left arm is the avatar's).
* Bone frames: the tracker's rest frames have the body's left at +X, Unity's
  at -X.  With S = diag(-1, 1, 1) and M = diag(1, 1, -1), a global rotation
  G (camera space) becomes ``M G S``, a local rotation L becomes ``S L S``:
  for a quaternion, w and x stay, y and z change sign (a reflection flips
  the axis components parallel to its mirror plane).
* Bones: ``BONES`` maps each Unity bone to one tracker joint.  The local
  rotation of a bone is relative to its Unity parent, so the rotations of
  the tracker joints that have no Unity bone (LowerBack, zero-length at the
  hips, and Neck1) are folded into the child's local rotation (Spine, Head).
* Root/Pos: the hips projected onto the floor, identity rotation; the Hips
  bone carries the hips' height and the whole body's orientation.  Other
  bones' positions are the parent-relative bone vectors of the pose (the
  tracked actor's proportions).

Exit status: 0 after SIGTERM/SIGINT, 2 for bad options.
"""
from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder

from clients.bridge import (PoseGate, UdpSender, add_bridge_args, add_udp_args,
                            run_udp_bridge)
from common import quat
from common.net.service import RateMeter
from common.net.transport import add_zenoh_args
from common.wire import schema

log = logging.getLogger("fusepose.vmc")

DEFAULT_PORT = 39539           # the marionette port of the VMC protocol
DEFAULT_NAME = "vmc"
DEFAULT_CAMERA_HEIGHT = 1.0    # metres above the floor
MAX_DATAGRAM = 1400            # bytes: an Ethernet frame less IP/UDP headers, no fragments
HEARTBEAT_S = 1.0              # no pose this long: an "OK 0" + time heartbeat

# (Unity bone, tracker joint, Unity parent); parents first.
BONES: tuple[tuple[str, str, str | None], ...] = (
    ("Hips", "Hips", None),
    ("Spine", "Spine", "Hips"),
    ("Chest", "Spine1", "Spine"),
    ("Neck", "Neck", "Chest"),
    ("Head", "Head", "Neck"),
    *((f"{s}Shoulder", f"{s}Shoulder", "Chest") for s in ("Left", "Right")),
    *((f"{s}UpperArm", f"{s}Arm", f"{s}Shoulder") for s in ("Left", "Right")),
    *((f"{s}LowerArm", f"{s}ForeArm", f"{s}UpperArm") for s in ("Left", "Right")),
    *((f"{s}Hand", f"{s}Hand", f"{s}LowerArm") for s in ("Left", "Right")),
    *((f"{s}UpperLeg", f"{s}UpLeg", "Hips") for s in ("Left", "Right")),
    *((f"{s}LowerLeg", f"{s}Leg", f"{s}UpperLeg") for s in ("Left", "Right")),
    *((f"{s}Foot", f"{s}Foot", f"{s}LowerLeg") for s in ("Left", "Right")),
    *((f"{s}Toes", f"{s}ToeBase", f"{s}Foot") for s in ("Left", "Right")),
)
BONE_NAMES: tuple[str, ...] = tuple(b for b, _, _ in BONES)
_PARENT_ROWS = np.array([BONE_NAMES.index(p) for _, _, p in BONES[1:]])

CAMERA_TO_UNITY = np.diag([1.0, 1.0, -1.0])   # M: camera axes -> avatar world axes
BODY_TO_UNITY = np.diag([-1.0, 1.0, 1.0])     # S: tracker bone frames -> Unity bone frames
_HALF_TURN_Y = np.array([0.0, 0.0, 1.0, 0.0])  # M·S = rotation by 180° about +y

# /VMC/Ext/OK calibration states (protocol v2.5)
UNCALIBRATED, CALIBRATING, CALIBRATED = 0, 2, 3


class VmcError(ValueError):
    """Bad bridge options, or a pose the bridge cannot convert."""


# --- frames ---------------------------------------------------------------------------

def mirror_x(q: np.ndarray) -> np.ndarray:
    """S R S for S = diag(-1, 1, 1), on quaternions (…, 4) w x y z."""
    return np.asarray(q, dtype=np.float64) * np.array([1.0, 1.0, -1.0, -1.0])


def unity_global_rotation(q_camera: np.ndarray) -> np.ndarray:
    """A tracker global rotation (camera space) as a Unity global rotation: M G S."""
    return quat.mul(_HALF_TURN_Y, mirror_x(q_camera))


def unity_point(p_camera: np.ndarray, camera_height: float) -> np.ndarray:
    """Camera-space points (…, 3) in the avatar's world (floor below the camera at y = 0)."""
    return np.asarray(p_camera, dtype=np.float64) @ CAMERA_TO_UNITY + [0.0, camera_height, 0.0]


@dataclass(frozen=True)
class UnityPose:
    """One pose as VMC sends it; quaternions w x y z, metres, Unity frame.

    ``bone_positions``/``bone_rotations`` (21, 3)/(21, 4) are local to the
    Unity parent (the Hips' to the root), rows in ``BONE_NAMES`` order."""
    root_position: np.ndarray
    root_rotation: np.ndarray
    bone_positions: np.ndarray
    bone_rotations: np.ndarray


def unity_pose(joints: Sequence[str], positions: np.ndarray, rotations: np.ndarray,
               camera_height: float = DEFAULT_CAMERA_HEIGHT) -> UnityPose:
    """A tracker pose (joint names, camera-space positions (J, 3) and global
    rotations (J, 4)) as the bones of a normalised Unity humanoid."""
    missing = [j for _, j, _ in BONES if j not in joints]
    if missing:
        raise VmcError(f"the pose lacks the joints {', '.join(missing)}")
    rows = [list(joints).index(j) for _, j, _ in BONES]
    pos = np.asarray(positions, dtype=np.float64)[rows]
    rot = quat.normalize(np.asarray(rotations, dtype=np.float64)[rows])
    parent_rot, parent_pos = rot[_PARENT_ROWS], pos[_PARENT_ROWS]
    local_rot = mirror_x(quat.mul(quat.conj(parent_rot), rot[1:]))
    local_pos = quat.rotate(quat.conj(parent_rot), pos[1:] - parent_pos) @ BODY_TO_UNITY
    hips = unity_point(pos[0], camera_height)
    bone_pos = np.vstack([[0.0, hips[1], 0.0], local_pos])
    bone_rot = quat.canonical(np.vstack([unity_global_rotation(rot[0]), local_rot]))
    return UnityPose(np.array([hips[0], 0.0, hips[2]]), quat.IDENTITY.copy(), bone_pos, bone_rot)


# --- the protocol --------------------------------------------------------------------------

def calibration_after(state: str, previous: int) -> int:
    """The /VMC/Ext/OK calibration state after a pose in ``state`` (DESIGN §5 states):
    the tracker's init is its calibration; a lost pose keeps what was."""
    if state == "init":
        return CALIBRATING
    if state in ("tracking", "imu_only"):
        return CALIBRATED
    return previous


def ok_arguments(state: str, calibration: int) -> tuple[int, int, int, int]:
    """(loaded, calibration state, calibration mode, tracking status) of protocol v2.7."""
    return 1, calibration, 0, 0 if state == "lost" else 1


def _message(address: str, *args) -> OscMessage:
    builder = OscMessageBuilder(address)
    for a in args:
        kind = "s" if isinstance(a, str) else "i" if isinstance(a, int) else "f"
        builder.add_arg(float(a) if kind == "f" else a, kind)
    return builder.build()


def _transform(address: str, name: str, p: np.ndarray, q: np.ndarray) -> OscMessage:
    # VMC quaternions are x y z w.
    return _message(address, name, *p, q[1], q[2], q[3], q[0])


def frame_messages(pose: UnityPose, ok: Sequence[int], t: float) -> list[OscMessage]:
    """Root/Pos, Bone/Pos of every bone, OK and T: one frame."""
    msgs = [_transform("/VMC/Ext/Root/Pos", "root", pose.root_position, pose.root_rotation)]
    msgs += [_transform("/VMC/Ext/Bone/Pos", name, p, q)
             for name, p, q in zip(BONE_NAMES, pose.bone_positions, pose.bone_rotations)]
    return msgs + status_messages(ok, t)


def status_messages(ok: Sequence[int], t: float) -> list[OscMessage]:
    return [_message("/VMC/Ext/OK", *(int(v) for v in ok)), _message("/VMC/Ext/T", float(t))]


def pack(messages: Sequence[OscMessage], max_bytes: int = MAX_DATAGRAM) -> list[bytes]:
    """OSC bundles (datagrams) of at most ``max_bytes`` each, messages in order."""
    datagrams, builder, size = [], None, 0
    for msg in messages:
        need = 4 + msg.size                       # a bundle element: size, then the message
        if builder is not None and size + need > max_bytes:
            datagrams.append(builder.build().dgram)
            builder = None
        if builder is None:
            builder, size = OscBundleBuilder(IMMEDIATELY), 16   # "#bundle\0" + time tag
        builder.add_content(msg)
        size += need
    if builder is not None:
        datagrams.append(builder.build().dgram)
    return datagrams


# --- the bridge (no zenoh inside) ---------------------------------------------------------

class VmcBridge:
    """Pose messages in, VMC datagrams out through ``send`` (a UDP socket's).

    A failing send (no receiver: ICMP port unreachable comes back as
    ConnectionRefusedError) is counted and the next frame is sent as usual."""

    def __init__(self, send: Callable[[bytes], object], *, tracker: str = "*",
                 rate: float | None = None, camera_height: float = DEFAULT_CAMERA_HEIGHT,
                 clock: Callable[[], float] = time.monotonic):
        self._out = UdpSender(send, "VMC receiver", log)
        self.gate = PoseGate(tracker, log, rate)
        self.camera_height = camera_height
        self._clock = clock
        self._start = clock()
        self.calibration = UNCALIBRATED
        self.state: str | None = None
        self.counts = {"frames_sent": 0, "unusable": 0, "heartbeats": 0}
        self._frames = RateMeter()

    @property
    def tracker(self) -> str | None:
        return self.gate.tracker

    def on_pose(self, msg: schema.PoseMessage) -> bool:
        """Send one pose as a VMC frame; False when skipped (rate cap, other tracker, bad)."""
        now = self._clock()
        if not self.gate.admit(msg.source, msg.state, now):
            return False
        try:
            pose = unity_pose(msg.joints, msg.position, msg.rotation, self.camera_height)
        except VmcError as exc:
            self.counts["unusable"] += 1
            log.debug("pose %s/%d skipped: %s", msg.source, msg.seq, exc)
            return False
        self.state = msg.state
        self.calibration = calibration_after(msg.state, self.calibration)
        self._send_all(frame_messages(pose, ok_arguments(msg.state, self.calibration),
                                      now - self._start))
        self.counts["frames_sent"] += 1
        self._frames.tick()
        return True

    def heartbeat(self) -> None:
        """No pose for a while: "not loaded" and the time, so receivers see the link."""
        self.counts["heartbeats"] += 1
        self._send_all(status_messages((0, self.calibration, 0, 0), self._clock() - self._start))

    def _send_all(self, messages: list[OscMessage]) -> None:
        self._out.send_all(pack(messages))

    def stats(self) -> dict:
        """For the info reply (a zenoh thread: plain reads only)."""
        return {**self.gate.counts, **self.counts, "datagrams_sent": self._out.sent,
                "send_errors": self._out.errors,
                "frame_rate_hz": round(self._frames.rate(), 3), "tracker": self.tracker,
                "state": self.state, "calibration": self.calibration,
                "last_send_error": self._out.last_error}


# --- the command ------------------------------------------------------------------------------

def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "vmc", help="VMC protocol (OSC/UDP) bridge for game engines",
        description="Sends every tracked pose as Virtual Motion Capture protocol messages "
                    "(a normalised Unity humanoid) to a VMC receiver: EVMC4U, VMC4UE, "
                    "Godot, VMC4B, VSeeFace.")
    add_udp_args(p, DEFAULT_PORT, "VMC receiver", DEFAULT_CAMERA_HEIGHT)
    add_bridge_args(p, DEFAULT_NAME)
    add_zenoh_args(p)
    return p


def main(args: argparse.Namespace) -> int:
    return run_udp_bridge(
        args, "vmc", lambda send, tracker: VmcBridge(send, tracker=tracker, rate=args.rate,
                                                     camera_height=args.camera_height),
        {"bones": list(BONE_NAMES)}, log, HEARTBEAT_S)
