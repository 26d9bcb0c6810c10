"""The SlimeVR trackers' UDP protocol, the server's side of it (docs/gateways.md).

Written from the protocol as the SlimeVR-Tracker-ESP firmware speaks it and
SlimeVR-Server reads it: every field big-endian; a tracker's datagram is

    i32 type | i64 packet number | body

and a number that is not above the last one accepted from that tracker is a
stale or repeated datagram (0 is always taken: a tracker that restarted).
What a server sends carries the number 0 too, except the two replies that
have no header: the handshake's and the sensor info's acknowledgement.

Bodies this module reads (anything else is :class:`Other`, skipped):

- 3 handshake: i32 board, i32 IMU type, i32 MCU, 3 × i32 IMU info, i32
  protocol version (the firmware build), u8 n + n bytes firmware name, 6
  bytes MAC; a tracker sends what its version has, so trailing fields may
  be missing;
- 10 ping: i32 id (a server's ping, echoed);
- 12 battery: [f32 voltage,] f32 level (0-1);
- 15 sensor info: u8 sensor id, u8 status, then optionally u8 IMU type, u16
  config, u8 rest-calibrated, u8 body position, u8 data type;
- 17 rotation data: u8 sensor id, u8 data type (1 normal, 2 correction),
  f32 x y z w, u8 accuracy;
- 100 bundle: (i16 n, n bytes: i32 type + body) repeated;
- 101 compact bundle: (u8 n, n bytes: u8 type + body) repeated.

Quaternions come in the tracker's own frame (z up, a heading of its own).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

HEADER = struct.Struct(">iq")
HEARTBEAT, SERVER_HEARTBEAT, HANDSHAKE, PING, BATTERY = 0, 1, 3, 10, 12
SENSOR_INFO, ROTATION_DATA, BUNDLE, BUNDLE_COMPACT = 15, 17, 100, 101
DATA_NORMAL = 1
HANDSHAKE_REPLY = (bytes([HANDSHAKE]) + b"Hey OVR =D 5").ljust(64, b"\0")

# SlimeVR's body positions (its TrackerPosition ids) by name, for --assign.
POSITIONS = {
    "head": 1, "neck": 2, "upper_chest": 3, "chest": 4, "waist": 5, "hip": 6,
    "left_upper_leg": 7, "right_upper_leg": 8, "left_lower_leg": 9, "right_lower_leg": 10,
    "left_foot": 11, "right_foot": 12, "left_lower_arm": 13, "right_lower_arm": 14,
    "left_upper_arm": 15, "right_upper_arm": 16, "left_hand": 17, "right_hand": 18,
    "left_shoulder": 19, "right_shoulder": 20,
}


class ProtocolError(ValueError):
    """A datagram that is not the protocol (too short, a body cut off)."""


@dataclass(frozen=True)
class Handshake:
    board: int | None
    imu: int | None
    mcu: int | None
    protocol: int | None
    firmware: str
    mac: str | None       # "AA:BB:CC:DD:EE:FF"


@dataclass(frozen=True)
class Rotation:
    sensor: int
    data_type: int
    quat: tuple[float, float, float, float]   # w x y z
    accuracy: int


@dataclass(frozen=True)
class SensorInfo:
    sensor: int
    status: int
    position: int | None   # a POSITIONS id, if the tracker says


@dataclass(frozen=True)
class Battery:
    voltage: float | None
    level: float


@dataclass(frozen=True)
class Ping:
    ping_id: int


@dataclass(frozen=True)
class Other:
    """A packet type this server does not use (heartbeats, taps, temperature ...)."""
    type: int


class _Reader:
    def __init__(self, data: bytes, what: str):
        self.data, self.at, self.what = data, 0, what

    @property
    def left(self) -> int:
        return len(self.data) - self.at

    def take(self, fmt: str):
        size = struct.calcsize(">" + fmt)
        if self.left < size:
            raise ProtocolError(f"{self.what}: cut off ({len(self.data)} bytes)")
        values = struct.unpack_from(">" + fmt, self.data, self.at)
        self.at += size
        return values if len(values) > 1 else values[0]


def parse(datagram: bytes) -> tuple[int, int, list]:
    """(type, packet number, packets) of one datagram; a bundle's packets in order."""
    if len(datagram) < HEADER.size:
        raise ProtocolError(f"{len(datagram)} bytes: shorter than a header")
    kind, number = HEADER.unpack_from(datagram)
    body = datagram[HEADER.size:]
    if kind == BUNDLE:
        return kind, number, _bundle(body, ">h", ">i")
    if kind == BUNDLE_COMPACT:
        return kind, number, _bundle(body, ">B", ">B")
    return kind, number, [_packet(kind, body)]


def _bundle(body: bytes, length_fmt: str, type_fmt: str) -> list:
    out, at = [], 0
    n_len, n_type = struct.calcsize(length_fmt), struct.calcsize(type_fmt)
    while at < len(body):
        if len(body) - at < n_len:
            raise ProtocolError("bundle: a length cut off")
        (size,) = struct.unpack_from(length_fmt, body, at)
        at += n_len
        if size < n_type or at + size > len(body):
            raise ProtocolError(f"bundle: a packet of {size} bytes does not fit")
        (kind,) = struct.unpack_from(type_fmt, body, at)
        out.append(_packet(kind, body[at + n_type:at + size]))
        at += size
    return out


def _packet(kind: int, body: bytes):
    r = _Reader(body, f"packet {kind}")
    if kind == ROTATION_DATA:
        sensor, data_type, x, y, z, w, accuracy = r.take("BBffffB")
        return Rotation(sensor, data_type, (w, x, y, z), accuracy)
    if kind == SENSOR_INFO:
        sensor, status = r.take("BB")
        position = body[6] if len(body) >= 7 else None   # after type, config (2), rest-cal
        return SensorInfo(sensor, status, position)
    if kind == HANDSHAKE:
        return _handshake(r)
    if kind == PING:
        return Ping(r.take("i"))
    if kind == BATTERY:
        if r.left >= 8:
            return Battery(*r.take("ff"))
        return Battery(None, r.take("f"))
    return Other(kind)


def _handshake(r: _Reader) -> Handshake:
    board = imu = mcu = protocol = None
    if r.left >= 4:
        board = r.take("i")
    if r.left >= 4:
        imu = r.take("i")
    if r.left >= 4:
        mcu = r.take("i")
    if r.left >= 12:
        r.take("iii")
    if r.left >= 4:
        protocol = r.take("i")
    firmware = ""
    if r.left >= 1:
        n = r.take("B")
        raw = r.take(f"{n}s") if n else b""
        firmware = raw.split(b"\0", 1)[0].decode("ascii", "replace")
    mac = ":".join(f"{b:02X}" for b in r.take("6B")) if r.left >= 6 else None
    return Handshake(board, imu, mcu, protocol, firmware, mac)


# --- what a server sends --------------------------------------------------------------

def heartbeat() -> bytes:
    return HEADER.pack(SERVER_HEARTBEAT, 0)


def ping(ping_id: int) -> bytes:
    return HEADER.pack(PING, 0) + struct.pack(">i", ping_id)


def sensor_info_ack(sensor: int, status: int) -> bytes:
    return struct.pack(">iBB", SENSOR_INFO, sensor, status)
