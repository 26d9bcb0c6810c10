"""Replay of a recording (DESIGN §6) in real time, as a gateway source.

Time rule.  The whole recording moves by one constant: with ``t_first`` the
``t_recv`` of its first record and ``start`` the UNIX time the replay begins
(``--start-at``, default: when the source opens), a record is published at
``start + (t_recv - t_first)`` and every time stamp of its message (``t``,
and ``t_pub`` of truth) gets the same shift ``start - t_first``.  So the
first record plays "now", arrival pattern and latencies stay as recorded, and
the relative timing between streams is kept exactly.  ``t_first`` is taken
over all records, whatever this gateway publishes, so two gateways replaying
the same file with the same ``--start-at`` agree to the microsecond.

``--speed X`` divides every interval by X (time stamps too, so they stay on
the host clock).  ``--loop`` plays the file again and again: repetition n is
shifted by n * period, ``period`` = the recording's span (first to last
``t_recv``) plus one frame period (1 / meta fps, or the median interval of
the first key's records), and the ``seq`` values of each stream by n * (that
stream's largest seq + 1), so time stamps and sequence numbers keep increasing
and a receiver sees no gap in any stream at the seam.

Records are validated (``common.wire.schema``) before they are republished;
invalid ones are skipped and counted.  Republished messages keep every field
of the recording, unknown ones included, except the shifted times, the
sequence number, the sensor name (``--sensor``) and the depth encoding
(``--encoding``).
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np

from common.sources import Outgoing, Source, SourceError, SourceExhausted, Tally, Wait
from common.wire import schema
from common.wire.recording import RecordingError, RecordingReader

KINDS = ("depth", "truth", "imu")
_DECODERS = {"depth": schema.decode_depth, "truth": schema.decode_pose, "imu": schema.decode_imu}
_TIME_FIELDS = ("t", "t_pub")


def _kind_and_name(key: str) -> tuple[str, str] | None:
    chunks = key.split("/")
    if len(chunks) >= 2 and chunks[-2] in KINDS and chunks[-1]:
        return chunks[-2], chunks[-1]
    return None


@dataclasses.dataclass(frozen=True)
class ReplayPlan:
    """What one pass over the recording establishes before playing."""
    t_first: float      # t_recv of the first record
    period: float       # recording time between repetitions
    seq_periods: dict   # (kind, name) -> seq offset between repetitions
    names: dict         # kind -> sorted names found
    records: int


def plan_replay(path: Path) -> ReplayPlan:
    """Scan ``path`` once: first time, loop period, seq period, streams."""
    reader = _reader(path)
    t_recvs, seq_max, names, by_key = [], {}, {}, {}
    try:
        for key, t_recv, payload in reader:
            t_recvs.append(t_recv)
            found = _kind_and_name(key)
            if found is not None:
                names.setdefault(found[0], set()).add(found[1])
            by_key.setdefault(key, []).append(t_recv)
            try:
                m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
            except (ValueError, TypeError, msgpack.UnpackException):
                continue
            if found is not None and isinstance(m, dict) and isinstance(m.get("seq"), int):
                seq_max[found] = max(seq_max.get(found, 0), m["seq"])
    except RecordingError as exc:   # a corrupt record after a good header
        raise SourceError(str(exc)) from None
    if not t_recvs:
        raise SourceError(f"{path}: the recording has no records")
    t_first = t_recvs[0]
    span = max(t_recvs) - t_first
    return ReplayPlan(t_first=t_first, period=span + _frame_period(reader.meta, by_key),
                      seq_periods={k: v + 1 for k, v in seq_max.items()},
                      names={k: sorted(v) for k, v in names.items()},
                      records=len(t_recvs))


def _frame_period(meta: dict, by_key: dict[str, list[float]]) -> float:
    fps = meta.get("fps")
    if isinstance(fps, (int, float)) and not isinstance(fps, bool) and fps > 0:
        return 1.0 / float(fps)
    first = np.diff(next(iter(by_key.values())))
    positive = first[first > 0]
    return float(np.median(positive)) if positive.size else 0.0


def _reader(path: Path) -> RecordingReader:
    try:
        return RecordingReader(path)
    except RecordingError as exc:
        raise SourceError(str(exc)) from None


class ReplaySource(Source):
    """Publishes the records of ``kinds`` (e.g. depth and truth) of a recording."""

    kind = "replay"

    def __init__(self, path: Path, kinds: tuple[str, ...], *, loop: bool = False,
                 speed: float = 1.0, start_at: float | None = None, sensor: str | None = None,
                 encoding: str | None = None):
        if not speed > 0:
            raise SourceError(f"--speed must be > 0, got {speed}")
        if encoding is not None and encoding not in schema.DEPTH_ENCODINGS:
            raise SourceError(f"depth encoding {encoding!r}: expected one of "
                              f"{', '.join(schema.DEPTH_ENCODINGS)}")
        self.path = Path(path)
        self.kinds = kinds
        self.loop, self.speed, self.start_at = loop, float(speed), start_at
        self.encoding = encoding
        self.plan = plan_replay(self.path)
        self.found = sorted({n for k in kinds for n in self.plan.names.get(k, [])})
        self.sensor = self._check_sensor(sensor)
        self.rejects = schema.RejectCounter()
        self.tally = Tally()
        self._records: Iterator | None = None
        self.start: float | None = None
        self.repetition = 0

    def _check_sensor(self, sensor: str | None) -> str | None:
        if not self.found:
            raise SourceError(f"{self.path}: no {' or '.join(self.kinds)} records to replay")
        if sensor is not None and len(self.found) > 1:
            raise SourceError(f"--sensor renames one stream, but {self.path} has several: "
                              f"{', '.join(self.found)}")
        return sensor

    def open(self) -> None:
        if self._records is None:
            self._records = self._stream()

    def _stream(self) -> Iterator[tuple[int, str, str, float, bytes]]:
        while True:
            for key, t_recv, payload in _reader(self.path):
                found = _kind_and_name(key)
                if found is not None and found[0] in self.kinds:
                    yield self.repetition, found[0], found[1], t_recv, payload
            if not self.loop:
                return
            self.repetition += 1

    def wall_time(self, t: float, repetition: int) -> float:
        """Where recording time ``t`` of repetition ``repetition`` plays on the host clock."""
        return self.start + (t - self.plan.t_first + repetition * self.plan.period) / self.speed

    def read(self, wait: Wait) -> list[Outgoing]:
        if self.start is None:  # now: once the gateway is connected and publishing
            self.start = time.time() if self.start_at is None else float(self.start_at)
        try:
            repetition, kind, name, t_recv, payload = next(self._records)
        except StopIteration:
            raise SourceExhausted(f"end of {self.path}") from None
        if not wait(max(0.0, self.wall_time(t_recv, repetition) - time.time())):
            return []
        out = self._republish(kind, name, payload, repetition)
        return [] if out is None else [out]

    def _republish(self, kind: str, name: str, payload: bytes, repetition: int) -> Outgoing | None:
        try:
            msg = _DECODERS[kind](payload, self.rejects, kind)
        except schema.SchemaError:
            self.tally.add("invalid")
            return None
        if kind == "truth" and msg.type != "truth":
            self.tally.add("invalid")
            return None
        m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        for field in _TIME_FIELDS:
            if field in m:
                m[field] = self.wall_time(float(m[field]), repetition)
        m["seq"] = int(m["seq"]) + repetition * self.plan.seq_periods.get((kind, name), 1)
        if self.sensor is not None:
            name = self.sensor
            m["source" if kind == "truth" else "sensor"] = name
        if self.encoding is not None and kind == "depth" and msg.encoding != self.encoding:
            m["encoding"] = self.encoding
            m["data"] = dataclasses.replace(msg, encoding=self.encoding).to_map()["data"]
        self.tally.add(kind)
        return Outgoing(kind, name, msgpack.packb(m, use_bin_type=True), m["t"])

    def describe(self) -> dict:
        p = self.plan
        return {"source": self.kind, "recording": self.path.name, "kinds": list(self.kinds),
                "loop": self.loop, "speed": self.speed, "start_at": self.start_at,
                "period_s": p.period,
                "seq_periods": {f"{k}/{n}": v for (k, n), v in sorted(p.seq_periods.items())}, "records": p.records,
                "streams": p.names, "sensor": self.sensor or ",".join(self.found),
                "encoding": self.encoding}

    def stats(self) -> dict:
        start = self.start
        return {"start": start, "shift_s": None if start is None else start - self.plan.t_first,
                "repetition": self.repetition, "replayed": self.tally.snapshot(),
                "messages": self.rejects.snapshot()}
