"""``--source slimevr``: SlimeVR trackers over UDP as one body's IMU bundles.

The gateway plays the SlimeVR server's side of the trackers' protocol
(``common.sources.slimevr``): it answers each tracker's handshake, keeps it
alive with a heartbeat and a ping every KEEPALIVE_S (the echo gives the
round trip), acknowledges its sensor info, and takes its rotation data.  A
sensor's IMU name comes from ``--assign`` (by the tracker's MAC, optionally
``/sensor id``, or by body position), else from the body position the tracker
announced in its sensor info: head, hip, lower legs and lower arms are the
six IMU names.  Readings are stamped on arrival.  The bundle holds every
sensor's newest reading and goes out whenever a sensor reports again since
the last one (the fastest tracker's rate) or all six have reported; a sensor
whose tracker has been silent for more than SILENT_S is not ``ok``, and the
info names the silent trackers.
"""
from __future__ import annotations

import math
import select
import socket
import time
from dataclasses import dataclass, field
from typing import Callable

from common.sensors import IMU_NAMES
from common.sources import Outgoing, Source, SourceError, SourceUnavailable, Tally, Wait
from common.sources import slimevr as proto
from common.sources.imu import unit_quaternion
from common.wire import schema

DEFAULT_PORT = 6969
SILENT_S = 1.0        # no datagram for this long: the tracker is silent, its sensors not ok
KEEPALIVE_S = 0.5     # heartbeat and ping period, per tracker (as the SlimeVR server's)
POLL_S = 0.02         # longest a read waits for a datagram
POSITION_NAMES = {proto.POSITIONS["head"]: "head", proto.POSITIONS["hip"]: "root",
                  proto.POSITIONS["left_lower_leg"]: "lleg",
                  proto.POSITIONS["right_lower_leg"]: "rleg",
                  proto.POSITIONS["left_lower_arm"]: "larm",
                  proto.POSITIONS["right_lower_arm"]: "rarm"}
_IDENTITY = (1.0, 0.0, 0.0, 0.0)


def parse_assign(items: list[str]) -> dict[str, str]:
    """``--assign KEY=NAME`` items: KEY a body position (name or id), a MAC, or
    MAC/sensor id; NAME one of the six IMU names."""
    out = {}
    for item in items:
        key, sep, name = item.partition("=")
        key = key.strip().lower()
        if not sep or name not in IMU_NAMES:
            raise SourceError(f"--assign {item!r}: expected KEY=NAME, NAME one of "
                              f"{', '.join(IMU_NAMES)}")
        if key in proto.POSITIONS:
            key = str(proto.POSITIONS[key])
        elif not (key.isdigit() or _is_mac(key.split("/")[0])):
            raise SourceError(f"--assign {item!r}: KEY is a body position ("
                              f"{', '.join(proto.POSITIONS)}, or its id), a MAC or MAC/sensor")
        out[key] = name
    return out


def _is_mac(text: str) -> bool:
    parts = text.split(":")
    return len(parts) == 6 and all(len(p) == 2 and all(c in "0123456789abcdef" for c in p)
                                   for p in parts)


@dataclass
class _Tracker:
    address: tuple
    hello: proto.Handshake
    last_number: int = 0
    last_seen: float = 0.0
    positions: dict = field(default_factory=dict)   # sensor id -> body position id
    battery: float | None = None
    rtt_ms: float | None = None
    ping_id: int = 0
    ping_sent: float = -math.inf
    packets: int = 0

    @property
    def label(self) -> str:
        return self.hello.mac or f"{self.address[0]}:{self.address[1]}"


class SlimeVrImu(Source):
    kind = "slimevr"

    def __init__(self, *, host: str = "0.0.0.0", port: int = DEFAULT_PORT,
                 assign: dict[str, str] | None = None, sensor: str = "body0",
                 latency_s: float = 0.0, clock: Callable[[], float] = time.time):
        self.host, self.port = host, port
        self.assign = dict(assign or {})
        self.sensor = sensor
        self.latency_s = latency_s
        self._clock = clock
        self._sock: socket.socket | None = None
        self.trackers: dict[tuple, _Tracker] = {}
        self._latest: dict[str, tuple] = {}     # IMU name -> (quat, t_recv, tracker address)
        self._fresh: set[str] = set()
        self._seq = 0
        self.tally = Tally()
        self.drops = Tally()

    # --- the socket -------------------------------------------------------------------
    def open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise SourceUnavailable(f"cannot listen on UDP {self.host}:{self.port}: "
                                    f"{exc.strerror or exc}") from None
        sock.setblocking(False)
        self._sock = sock
        self.port = sock.getsockname()[1]

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def read(self, wait: Wait) -> list[Outgoing]:
        out: list[Outgoing] = []
        ready, _, _ = select.select([self._sock], [], [], POLL_S)
        while ready:
            try:
                data, address = self._sock.recvfrom(2048)
            except BlockingIOError:
                break
            except OSError:   # an ICMP error of an earlier send to a tracker that left
                continue
            out += self.on_datagram(data, address, self._clock())
        self._keep_alive(self._clock())
        return out

    def _send(self, data: bytes, address: tuple) -> None:
        try:
            self._sock.sendto(data, address)
        except OSError:
            self.tally.add("send_errors")

    # --- the protocol (no socket below: tests feed datagrams) ---------------------------
    def on_datagram(self, data: bytes, address: tuple, t_recv: float) -> list[Outgoing]:
        """One datagram from ``address``; the bundles it completes."""
        try:
            kind, number, packets = proto.parse(data)
        except proto.ProtocolError:
            self.drops.add("malformed")
            return []
        tracker = self.trackers.get(address)
        if kind == proto.HANDSHAKE:
            tracker = self._hello(address, packets[0], t_recv)
        elif tracker is None:
            self.drops.add("no_handshake")
            return []
        elif number != 0 and number <= tracker.last_number:
            self.drops.add("out_of_order")
            return []
        tracker.last_number = number if number else tracker.last_number
        tracker.last_seen = t_recv
        tracker.packets += 1
        out = []
        for packet in packets:
            out += self._packet(tracker, packet, t_recv)
        return out

    def _hello(self, address: tuple, hello: proto.Handshake, t_recv: float) -> _Tracker:
        self._send(proto.HANDSHAKE_REPLY, address)
        moved = next((a for a, t in self.trackers.items()
                      if hello.mac is not None and t.hello.mac == hello.mac), None)
        old = self.trackers.pop(moved, None) if moved is not None else self.trackers.get(address)
        tracker = _Tracker(address, hello, last_seen=t_recv,
                           positions=old.positions if old is not None else {})
        self.trackers[address] = tracker
        self.tally.add("handshakes")
        return tracker

    def _packet(self, tracker: _Tracker, packet, t_recv: float) -> list[Outgoing]:
        if isinstance(packet, proto.Rotation):
            return self._rotation(tracker, packet, t_recv)
        if isinstance(packet, proto.SensorInfo):
            if packet.position is not None:
                tracker.positions[packet.sensor] = packet.position
            self._send(proto.sensor_info_ack(packet.sensor, packet.status), tracker.address)
        elif isinstance(packet, proto.Ping):
            if packet.ping_id == tracker.ping_id and math.isfinite(tracker.ping_sent):
                tracker.rtt_ms = (t_recv - tracker.ping_sent) * 1e3
        elif isinstance(packet, proto.Battery):
            tracker.battery = packet.level
        return []

    def _rotation(self, tracker: _Tracker, packet: proto.Rotation, t_recv: float):
        if packet.data_type != proto.DATA_NORMAL:
            self.tally.add("correction_data")
            return []
        name = self.name_of(tracker, packet.sensor)
        if name is None:
            self.drops.add("unassigned")
            return []
        q = unit_quaternion(packet.quat)
        if q is None:
            self.drops.add("bad_quaternion")
            return []
        self.tally.add("readings")
        out = [self._bundle()] if name in self._fresh else []
        self._latest[name] = (q, t_recv, tracker.address)
        self._fresh.add(name)
        if len(self._fresh) == len(IMU_NAMES):
            out.append(self._bundle())
        return out

    def name_of(self, tracker: _Tracker, sensor: int) -> str | None:
        """The IMU name of a tracker's sensor: --assign by MAC/sensor, by MAC (sensor 0),
        by body position; else the body position's own name, if one of the six."""
        mac = (tracker.hello.mac or "").lower()
        position = tracker.positions.get(sensor)
        for key in (f"{mac}/{sensor}", mac if sensor == 0 else None,
                    None if position is None else str(position)):
            if key and key in self.assign:
                return self.assign[key]
        return POSITION_NAMES.get(position)

    def _bundle(self) -> Outgoing:
        """The newest reading of every sensor; ok while its tracker is not silent."""
        t = max(t_recv for _, t_recv, _ in self._latest.values())
        quats, ok = [], []
        for name in IMU_NAMES:
            got = self._latest.get(name)
            tracker = self.trackers.get(got[2]) if got is not None else None
            alive = tracker is not None and t - tracker.last_seen <= SILENT_S
            quats.extend(got[0] if alive else _IDENTITY)
            ok.append(alive)
        self._fresh.clear()
        bundle = schema.ImuBundle(sensor=self.sensor, seq=self._seq, t=t - self.latency_s,
                                  names=IMU_NAMES, quat=quats, ok=ok)
        self._seq += 1
        self.tally.add("bundles")
        if not all(ok):
            self.tally.add("incomplete_bundles")
        return Outgoing("imu", self.sensor, schema.encode(bundle), bundle.t)

    def _keep_alive(self, now: float) -> None:
        for tracker in list(self.trackers.values()):
            if now - tracker.ping_sent >= KEEPALIVE_S:
                tracker.ping_id = (tracker.ping_id + 1) & 0x7FFFFFFF
                tracker.ping_sent = now
                self._send(proto.heartbeat(), tracker.address)
                self._send(proto.ping(tracker.ping_id), tracker.address)

    # --- info -------------------------------------------------------------------------
    def describe(self) -> dict:
        return {"source": self.kind, "sensor": self.sensor, "udp": f"{self.host}:{self.port}",
                "assign": self.assign, "latency_s": self.latency_s, "names": list(IMU_NAMES)}

    def stats(self) -> dict:
        now = self._clock()
        trackers = []
        latest = list(self._latest.items())
        for t in list(self.trackers.values()):
            names = sorted(n for n, (_, _, address) in latest if address == t.address)
            trackers.append({
                "tracker": t.label, "address": f"{t.address[0]}:{t.address[1]}",
                "firmware": t.hello.firmware, "protocol": t.hello.protocol,
                "imu": names, "positions": {str(s): p for s, p in t.positions.items()},
                "battery": t.battery, "rtt_ms": None if t.rtt_ms is None else round(t.rtt_ms, 2),
                "packets": t.packets, "silent": now - t.last_seen > SILENT_S,
                "last_seen_s": round(now - t.last_seen, 3)})
        return {**self.tally.snapshot(), "drops": self.drops.snapshot(), "trackers": trackers,
                "silent": [t["tracker"] for t in trackers if t["silent"]]}
