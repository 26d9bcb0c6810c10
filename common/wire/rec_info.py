"""What a recording holds: streams, rates, duration, sequence gaps.

``SeqGaps`` is the one rule for lost, duplicate and out-of-order samples,
shared by ``fusepose info`` (over a file) and ``fusepose record`` (live), so
both report the same figures for the same stream.
"""
from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from common.wire import schema
from common.wire.recording import RecordingReader

# A seq this far below the highest seen is a sender that started again (a
# restarted gateway counts from 0), not a late sample; also how many missing
# numbers are remembered for a late arrival.
REORDER_WINDOW = 100


class SeqGaps:
    """Sequence numbers of one stream, in arrival order.

    A seq above the highest so far makes every number between them lost; a
    lost one that arrives later is out of order (and no longer lost); one at
    or below the highest that is not missing is a duplicate.  A drop of more
    than REORDER_WINDOW below the highest is a restart: counted, and the
    stream goes on from there.  Memory stays bounded whatever the gaps: only
    the newest REORDER_WINDOW missing numbers can still arrive late."""

    def __init__(self):
        self.count = self.lost = self.duplicates = self.out_of_order = self.restarts = 0
        self.highest: int | None = None
        self._missing: set[int] = set()
        self._order: deque[int] = deque()   # the missing numbers, ascending

    def add(self, seq: int) -> None:
        self.count += 1
        top = self.highest
        if top is None or seq < top - REORDER_WINDOW:
            if top is not None:
                self.restarts += 1
                self._missing.clear()
                self._order.clear()
            self.highest = seq
        elif seq > top:
            if seq > top + 1:
                self.lost += seq - top - 1
                gap = range(max(top + 1, seq - REORDER_WINDOW), seq)
                self._missing.update(gap)
                self._order.extend(gap)
            self.highest = seq
            while self._order and self._order[0] < seq - REORDER_WINDOW:
                self._missing.discard(self._order.popleft())
        elif seq in self._missing:
            self._missing.remove(seq)
            self.lost -= 1
            self.out_of_order += 1
        else:
            self.duplicates += 1

    def snapshot(self) -> dict:
        return {"count": self.count, "lost": self.lost, "duplicates": self.duplicates,
                "out_of_order": self.out_of_order, "restarts": self.restarts,
                "last_seq": self.highest}


@dataclass
class StreamSummary:
    key: str
    type: str
    count: int = 0
    seqs: SeqGaps = field(default_factory=SeqGaps, repr=False)
    times: list[float] = field(default_factory=list, repr=False)
    bytes: int = 0

    @property
    def duration(self) -> float:
        return max(self.times) - min(self.times) if len(self.times) > 1 else 0.0

    @property
    def rate(self) -> float:
        return (len(self.times) - 1) / self.duration if self.duration > 0 else 0.0

    @property
    def missing(self) -> int:
        """Sequence numbers never seen between the first and the highest (lost samples)."""
        return self.seqs.lost

    @property
    def duplicates(self) -> int:
        return self.seqs.duplicates

    @property
    def out_of_order(self) -> int:
        return self.seqs.out_of_order


@dataclass
class RecordingSummary:
    path: Path
    meta: dict
    streams: dict[str, StreamSummary]
    rejected: dict
    truncated: bool
    size: int

    @property
    def duration(self) -> float:
        times = [t for s in self.streams.values() for t in (min(s.times), max(s.times)) if s.times]
        return max(times) - min(times) if times else 0.0

    def format(self) -> str:
        lines = [f"{self.path}: {self.size / 1e6:.1f} MB, {self.duration:.2f} s"
                 + (", truncated last record" if self.truncated else "")]
        for key in sorted(self.streams):
            s = self.streams[key]
            lines.append(f"  {key:<28} {s.type:<6} {s.count:6d} msgs {s.rate:7.2f} Hz "
                         f"{s.missing:4d} lost {s.duplicates:3d} dup {s.out_of_order:3d} late "
                         f"{s.bytes / 1e6:8.2f} MB" + _restarts(s.seqs.restarts))
        if self.rejected["rejected"]:
            lines.append(f"  rejected payloads: {self.rejected['rejected']} "
                         f"{self.rejected['reasons']}")
            for key, tally in self.rejected["keys"].items():
                if tally["rejected"]:
                    lines.append(f"    {key}: {tally['rejected']} {tally['reasons']}")
        lines += _meta_lines(self.meta)
        return "\n".join(lines)


def _restarts(n: int) -> str:
    return f" {n} restart{'s' if n > 1 else ''}" if n else ""


def _meta_lines(meta: dict) -> list[str]:
    lines = []
    recorded = meta.get("source") == "fusepose record"
    if recorded:
        lines.append(f"  recorded by {meta.get('recorder')} on {meta.get('host')}, prefix "
                     f"{meta.get('prefix')}, keys {_words(meta.get('keys'))}")
        if meta.get("services"):
            lines.append(f"  sources: {_words(meta['services'], ', ')}")
    actor = meta.get("actor")
    if isinstance(actor, dict) and isinstance(actor.get("joints"), list):
        where = f" ({meta['actor_from']})" if meta.get("actor_from") else ""
        lines.append(f"  actor: {len(actor['joints'])} joints{where}")
    elif recorded:
        lines.append("  actor: none (fusepose eval needs one: record with --actor or --actor-from)")
    for name in ("bvh", "bvh_start", "fps", "seed"):
        if name in meta:
            lines.append(f"  {name}: {meta[name]}")
    return lines


def _words(items, sep: str = " ") -> str:
    """A list's (or a map's keys') items; a malformed meta value as it is."""
    return sep.join(sorted(map(str, items))) if isinstance(items, (list, dict)) else str(items)


def summarize(path: str | os.PathLike) -> RecordingSummary:
    reader = RecordingReader(path)
    counters = schema.RejectCounter()
    streams: dict[str, StreamSummary] = {}
    for key, _t_recv, payload in reader:
        try:
            msg = schema.decode(payload, counters, key=key)
        except schema.SchemaError:
            continue
        s = streams.setdefault(key, StreamSummary(key=key, type=_kind(msg)))
        s.count += 1
        s.seqs.add(msg.seq)
        s.times.append(msg.t)
        s.bytes += len(payload)
    return RecordingSummary(path=Path(path), meta=reader.meta, streams=streams,
                            rejected=counters.snapshot(), truncated=reader.truncated,
                            size=Path(path).stat().st_size)


def _kind(msg) -> str:
    if isinstance(msg, schema.DepthFrame):
        return "depth"
    if isinstance(msg, schema.ImuBundle):
        return "imu"
    return msg.type
