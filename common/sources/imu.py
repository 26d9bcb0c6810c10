"""IMU sources: the synthetic body, Xsens MT devices (Xbus), DIY boards (text).

Every source publishes bundles (DESIGN §5): the orientations of the mapped
sensors at one sample instant, ``ok`` false for a sensor without a valid
reading in it.  A device sensor becomes one of the six IMU names through an
``ImuMap`` (``--map ID=NAME``, ``--map-file``); readings of unmapped sensors
are ignored and counted per id.

Device bundles are stamped ``t = host receive time - latency``: the receive
time of the first byte block holding the bundle's first reading.  A device
that disappears (read error, port gone) raises DeviceLost: the gateway stops
publishing, reports ``connected: false`` and reopens the port with back-off.
"""
from __future__ import annotations

import json
import math
import re
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from common.sensors import IMU_NAMES
from common.sources import (DeviceLost, Outgoing, Source, SourceError, SourceUnavailable,
                            Tally, Wait, optional_import)
from common.sources import xsens
from common.sources.textproto import LineDecoder
from common.wire import schema

SERIAL_POLL_S = 0.05   # longest block on a serial read: a stop is honoured quickly
QUAT_TOLERANCE = 1e-2  # accepted |‖q‖ - 1| of a device quaternion (as common.wire.schema)
_IDENTITY = (1.0, 0.0, 0.0, 0.0)
_DEVICE_ID = re.compile(r"[0-9A-Fa-f]{8}")


# --- mapping device sensors to IMU names -------------------------------------------

def xsens_key(key: str) -> str:
    """An Xsens map key: 8 hex digits = device id (upper case), else a bus id 0..255."""
    key = str(key).strip()
    if _DEVICE_ID.fullmatch(key):
        return key.upper()
    try:
        bid = int(key, 16) if key.lower().startswith("0x") else int(key, 10)
    except ValueError:
        bid = -1
    if not 0 <= bid <= 0xFF:
        raise SourceError(f"map key {key!r}: expected an Xsens bus id (1-255, 255 = a "
                          "single device) or an 8-hex-digit device id such as 00B41234")
    return str(bid)


def text_key(key: str) -> str:
    key = str(key).strip()
    if not re.fullmatch(r"[A-Za-z0-9_-]{1,16}", key):
        raise SourceError(f"map key {key!r}: a text-protocol sensor id is 1-16 of A-Z a-z 0-9 _ -")
    return key


class ImuMap:
    """Device sensor ids -> IMU names (one id per name)."""

    def __init__(self, mapping: dict[str, str]):
        if not mapping:
            raise SourceError("the IMU map is empty: give at least one --map ID=NAME")
        seen: dict[str, str] = {}
        for key, name in mapping.items():
            if name not in IMU_NAMES:
                raise SourceError(f"map {key}={name}: {name!r} is not an IMU name "
                                  f"({', '.join(IMU_NAMES)})")
            if name in seen:
                raise SourceError(f"map: {seen[name]} and {key} both map to {name}")
            seen[name] = key
        self.mapping = dict(mapping)
        self.names = tuple(n for n in IMU_NAMES if n in seen)

    @classmethod
    def from_args(cls, items: Iterable[str], file: str | None, key: Callable[[str], str],
                  default: dict[str, str]) -> "ImuMap":
        """``--map-file`` entries, overridden (by id and by name) by the
        ``--map ID=NAME`` items; ``default`` if neither is given."""
        from_file = {} if file is None else {key(k): v for k, v in _read_map_file(file).items()}
        from_cli: dict[str, str] = {}
        for item in items:
            ident, sep, name = item.partition("=")
            if not sep or not ident.strip() or not name.strip():
                raise SourceError(f"--map {item!r}: expected DEVICE_ID=NAME, e.g. 1=root")
            if name.strip() in from_cli.values():
                raise SourceError(f"--map {item}: {name.strip()} is already mapped")
            from_cli[key(ident)] = name.strip()
        kept = {k: v for k, v in from_file.items()
                if k not in from_cli and v not in from_cli.values()}
        return cls({**kept, **from_cli} or default)

    def name(self, ids: Iterable[str]) -> str | None:
        """The IMU name of the first id that is mapped."""
        for ident in ids:
            name = self.mapping.get(ident)
            if name is not None:
                return name
        return None


def _read_map_file(path: str) -> dict[str, str]:
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        raise SourceError(f"--map-file {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise SourceError(f"--map-file {path}: not JSON ({exc})") from None
    if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
        raise SourceError(f"--map-file {path}: expected a JSON object {{\"ID\": \"NAME\", ...}}")
    return {str(k): v for k, v in data.items()}


XSENS_DEFAULT_MAP = {str(i + 1): name for i, name in enumerate(IMU_NAMES)}
TEXT_DEFAULT_MAP = {name: name for name in IMU_NAMES}


# --- bundles ------------------------------------------------------------------------

def unit_quaternion(q) -> tuple[float, float, float, float] | None:
    """``q`` normalised, or None if it is not finite or its norm is off by more than
    QUAT_TOLERANCE (a sensor reporting garbage)."""
    norm = math.sqrt(sum(v * v for v in q))
    if not math.isfinite(norm) or abs(norm - 1.0) > QUAT_TOLERANCE:
        return None
    return tuple(v / norm for v in q)


class BundleAssembler:
    """Groups single-sensor readings into bundles of one sample instant.

    Readings with the same group key (packet counter, sample time) belong
    together; a bundle is complete when every name has reported, and is
    emitted early, incomplete, when a reading of another group or a repeated
    sensor arrives, or on ``flush``.  A key of None groups by arrival only."""

    def __init__(self, names: tuple[str, ...]):
        self.names = names
        self._pending: dict[str, tuple] = {}
        self._key = None
        self._t = 0.0

    def add(self, name: str, q, key, t_recv: float) -> list[tuple[float, dict]]:
        out = []
        if self._pending and (key != self._key or name in self._pending):
            out.append(self._take())
        if not self._pending:
            self._key, self._t = key, t_recv
        self._pending[name] = q
        if len(self._pending) == len(self.names):
            out.append(self._take())
        return out

    def flush(self) -> list[tuple[float, dict]]:
        return [self._take()] if self._pending else []

    def _take(self) -> tuple[float, dict]:
        got, self._pending = self._pending, {}
        return self._t, got


# --- serial devices -------------------------------------------------------------------

class SerialLink:
    """A serial port (pyserial) that reports any failure as DeviceLost."""

    def __init__(self, port: str, baud: int):
        if not isinstance(baud, int) or baud <= 0:
            raise SourceError(f"--baud must be a positive integer, got {baud!r}")
        self.port, self.baud = port, baud
        self._serial = None

    def open(self) -> None:
        serial = optional_import("serial", "pyserial")
        try:
            self._serial = serial.Serial(self.port, self.baud, timeout=SERIAL_POLL_S)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SourceUnavailable(f"cannot open serial port {self.port}: {exc}") from None

    def read(self) -> bytes:
        """What arrived within SERIAL_POLL_S (b"" if nothing)."""
        try:
            data = self._serial.read(1)
            if data:
                data += self._serial.read(self._serial.in_waiting)
            return data
        except OSError as exc:  # SerialException is an OSError
            raise DeviceLost(f"serial port {self.port}: {exc}") from None

    def write(self, data: bytes) -> None:
        try:
            self._serial.write(data)
        except OSError as exc:
            raise DeviceLost(f"serial port {self.port}: {exc}") from None

    def close(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            try:
                port.close()
            except OSError:
                pass  # the device is already gone


class _DeviceImu(Source):
    """Bundle numbering, stamping and counters shared by the serial sources."""

    def __init__(self, *, port: str, baud: int, imu_map: ImuMap, sensor: str, latency_s: float):
        self.link = SerialLink(port, baud)
        self.map = imu_map
        self.sensor = sensor
        self.latency_s = latency_s
        self.drops = Tally()
        self.unmapped = Tally()
        self.tally = Tally()
        self._seq = 0

    def _bundle(self, t_recv: float, quats: dict) -> Outgoing:
        names = self.map.names
        ok = [n in quats for n in names]
        quat = [v for n in names for v in quats.get(n, _IDENTITY)]
        bundle = schema.ImuBundle(sensor=self.sensor, seq=self._seq, t=t_recv - self.latency_s,
                                  names=names, quat=quat, ok=ok)
        self._seq += 1
        self.tally.add("bundles")
        if not all(ok):
            self.tally.add("incomplete_bundles")
        return Outgoing("imu", self.sensor, schema.encode(bundle), bundle.t)

    def _checked(self, q) -> tuple | None:
        unit = unit_quaternion(q)
        if unit is None:
            self.drops.add("bad_quaternion")
        return unit

    def close(self) -> None:
        self.link.close()

    def describe(self) -> dict:
        return {"source": self.kind, "sensor": self.sensor, "port": self.link.port,
                "baud": self.link.baud, "latency_s": self.latency_s, "map": self.map.mapping,
                "names": list(self.map.names)}

    def _stats(self, decoder_counts: dict) -> dict:
        return {**self.tally.snapshot(), "drops": {**decoder_counts, **self.drops.snapshot()},
                "unmapped": self.unmapped.snapshot()}


class XsensImu(_DeviceImu):
    """Xsens MT devices speaking MTData2 on one serial port.

    Each MTData2 message is one device's sample; the device is identified by
    its DeviceId packet (0xE080) if present, else by the message's bus id.
    Readings are grouped into bundles by packet counter (0x1020), else by
    sample time fine (0x1060), else by arrival.  Quaternions (0x201x) in ENU
    or NWU (both +z up) and any number format are accepted; NED ones are
    dropped and counted as ``ned_quaternion``.  On every (re)connection the
    gateway sends GoToMeasurement (and again on a WakeUp); a device already
    measuring ignores it."""

    kind = "xsens"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.decoder = xsens.XbusDecoder()
        self.assembler = BundleAssembler(self.map.names)
        self._lock = threading.Lock()

    def open(self) -> None:
        self.link.open()
        self.link.write(xsens.goto_measurement())

    def read(self, wait: Wait) -> list[Outgoing]:
        data = self.link.read()
        t_recv = time.time()
        with self._lock:
            if not data:
                groups = self.assembler.flush()
            else:
                groups = []
                for msg in self.decoder.feed(data):
                    groups += self._message(msg, t_recv)
        return [self._bundle(t, quats) for t, quats in groups]

    def _message(self, msg: xsens.XbusMessage, t_recv: float) -> list[tuple[float, dict]]:
        if msg.mid == xsens.MID_WAKEUP:  # a device that restarted: back to measuring
            self.link.write(xsens.goto_measurement())
            self.tally.add("wakeups")
            return []
        if msg.mid == xsens.MID_ERROR:
            self.tally.add("device_errors")
            return []
        if msg.mid != xsens.MID_MTDATA2:
            self.tally.add("other_messages")
            return []
        try:
            data = xsens.parse_mtdata2(msg.data)
        except xsens.XbusError:
            self.drops.add("bad_packet")
            return []
        return self._reading(msg.bid, data, t_recv)

    def _reading(self, bid: int, data: xsens.MtData2, t_recv: float) -> list[tuple[float, dict]]:
        if data.quaternion is None:
            self.drops.add("no_quaternion")
            return []
        if data.coord == "NED":
            self.drops.add("ned_quaternion")
            return []
        ids = ([f"{data.device_id:08X}"] if data.device_id is not None else []) + [str(bid)]
        name = self.map.name(ids)
        if name is None:
            self.unmapped.add(ids[0])
            return []
        q = self._checked(data.quaternion)
        if q is None:
            return []
        key = data.packet_counter if data.packet_counter is not None else data.sample_time_fine
        return self.assembler.add(name, q, key, t_recv)

    def stats(self) -> dict:
        d = self.decoder
        with self._lock:
            counts = {"bad_checksum": d.bad_checksum, "bad_length": d.bad_length,
                      "garbage_bytes": d.garbage_bytes}
            frames = d.frames
        return {"frames": frames, **self._stats(counts)}


class TextImu(_DeviceImu):
    """A DIY board speaking the text protocol (``common.sources.textproto``):
    every line is one bundle."""

    kind = "serial"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.decoder = LineDecoder()
        self._lock = threading.Lock()

    def open(self) -> None:
        self.link.open()

    def read(self, wait: Wait) -> list[Outgoing]:
        data = self.link.read()
        t_recv = time.time()
        out = []
        with self._lock:
            for reading_set in self.decoder.feed(data):
                quats = self._quats(reading_set.readings)
                if quats is not None:
                    out.append(self._bundle(t_recv, quats))
        return out

    def _quats(self, readings) -> dict | None:
        """Mapped readings of one line; None if the line holds no mapped sensor."""
        quats, mapped = {}, False
        for ident, q in readings:
            name = self.map.name([ident])
            if name is None:
                self.unmapped.add(ident)
                continue
            mapped = True
            if q is not None and (q := self._checked(q)) is not None:
                quats[name] = q
        return quats if mapped else None

    def stats(self) -> dict:
        with self._lock:
            counts = dict(self.decoder.drops)
            lines = self.decoder.lines
        return {"lines": lines, **self._stats(counts)}


# --- synthetic ------------------------------------------------------------------------

class SyntheticImu(Source):
    """The looping rig's IMU model (``common.sim.imu_model``), live at its own rate.
    Bundles are stamped by the model (its sample clock on the host time
    line); what the model produced before the source started is not sent."""

    kind = "synthetic"

    def __init__(self, rig):
        self.rig = rig
        self.period = 1.0 / rig.imu_model.params.rate_hz
        self._last: float | None = None
        self.tally = Tally()

    def read(self, wait: Wait) -> list[Outgoing]:
        if self._last is not None and not wait(max(0.0, self._last + self.period - time.time())):
            return []
        now = time.time()
        bundles = self.rig.imu_until(now)
        first, self._last = self._last is None, now
        if first:
            return []
        self.tally.add("bundles", len(bundles))
        return [Outgoing("imu", b.sensor, schema.encode(b), b.t) for b in bundles]

    def describe(self) -> dict:
        p = self.rig.imu_model.params
        return {"source": self.kind, "sensor": self.rig.settings.imu_sensor,
                "rate_hz": p.rate_hz, "names": list(IMU_NAMES), **self.rig.summary()}

    def stats(self) -> dict:
        return self.tally.snapshot()
