"""What the viewer sends a browser: JSON text frames and one binary depth frame.

Text frames are JSON maps with a ``type``:

- ``hello`` (once, on connect): viewer name, version, prefix, tracker filter,
  depth rate, the body parts in display order;
- ``pose``: the newest pose (tracker, seq, t, state, lookup, visibility,
  energy, joints, parents, ``parts`` = body part per joint, ``positions`` =
  [[x, y, z], ...] camera space in metres) with this pose's capture → receipt
  ``latency_ms``, the pose ``rate_hz`` and ``latency_p50_ms`` over the last second;
- ``status`` (every second, also without poses): rate, latency, age of the
  last pose, browsers connected.

A depth frame is one binary message (little-endian)::

    uint32 n | n bytes of JSON header | width*height uint16: depth in mm, 0 = none

padded so that the pixels start at an even offset (a Uint16Array view in the
browser).  The header holds sensor, seq, t, width, height, the intrinsics
fx, fy, cx, cy of the downsampled image, and near/far (m): the 2nd and 98th
percentile of the measured depths, the range the page colours.
"""
from __future__ import annotations

import functools
import json
import math
import struct
import threading
import time
from collections import deque

import numpy as np

from common import skeleton
from common.wire import schema

DEPTH_MAX_SIZE = (160, 120)       # width, height a browser gets at most
_HEADER_LEN = struct.Struct("<I")


def text(obj: dict) -> str:
    """A compact JSON text frame (no NaN: browsers' JSON.parse rejects it)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


# The body part of every joint of a message (its joints and parents as tuples), as the
# body model assigns them; one skeleton per tracker, so a small cache.
joint_parts = functools.lru_cache(maxsize=8)(skeleton.joint_parts)


class RecentLatency:
    """Capture → receipt latencies of the last ``window_s`` seconds (thread-safe)."""

    def __init__(self, window_s: float = 1.0, clock=time.time):
        self.window_s = window_s
        self._clock = clock
        self._items: deque[tuple[float, float]] = deque()
        self._lock = threading.Lock()

    def add(self, t_recv: float, latency_s: float) -> None:
        with self._lock:
            self._items.append((t_recv, latency_s))

    def p50_ms(self) -> float | None:
        """Median in milliseconds, None when nothing arrived in the window."""
        horizon = self._clock() - self.window_s
        with self._lock:
            while self._items and self._items[0][0] < horizon:
                self._items.popleft()
            values = [lat for _, lat in self._items]
        return float(np.median(values)) * 1e3 if values else None


def _finite(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


def _rounded(x: float | None, digits: int) -> float | None:
    return None if x is None else round(x, digits)


def pose_frame(msg: schema.PoseMessage, t_recv: float, *, rate_hz: float,
               latency_p50_ms: float | None) -> str:
    """The ``pose`` text frame of a received pose."""
    parents = tuple(int(p) for p in msg.parents)
    return text({
        "type": "pose", "tracker": msg.source, "seq": msg.seq, "t": msg.t,
        "state": msg.state, "lookup": msg.lookup,
        "visibility": {k: round(v, 3) for k, v in msg.visibility.items()},
        "energy": _finite(msg.energy), "joints": list(msg.joints), "parents": list(parents),
        "parts": list(joint_parts(msg.joints, parents)),
        "positions": np.round(msg.position, 4).tolist(),      # 0.1 mm
        "latency_ms": round((t_recv - msg.t) * 1e3, 2), "rate_hz": round(rate_hz, 2),
        "latency_p50_ms": _rounded(latency_p50_ms, 2)})


def depth_frame(frame: schema.DepthFrame, max_size: tuple[int, int] = DEPTH_MAX_SIZE) -> bytes:
    """The binary depth frame: ``frame`` subsampled by an integer step to fit ``max_size``."""
    step = max(1, math.ceil(frame.width / max_size[0]), math.ceil(frame.height / max_size[1]))
    image = frame.image_u16()[::step, ::step]
    mm = np.rint(image * (frame.scale * 1e3)).clip(0, np.iinfo(np.uint16).max).astype("<u2")
    measured = mm[mm > 0]
    near, far = (np.percentile(measured, (2, 98)) / 1e3) if measured.size else (0.0, 0.0)
    header = text({"type": "depth", "sensor": frame.sensor, "seq": frame.seq, "t": frame.t,
                   "width": int(mm.shape[1]), "height": int(mm.shape[0]),
                   "fx": frame.fx / step, "fy": frame.fy / step,
                   "cx": frame.cx / step, "cy": frame.cy / step,
                   "near": round(float(near), 3), "far": round(float(far), 3)}).encode()
    header += b" " * (len(header) % 2)       # even offset for the uint16 pixels
    return _HEADER_LEN.pack(len(header)) + header + mm.tobytes()


def parse_depth_frame(data: bytes) -> tuple[dict, np.ndarray]:
    """(header, (height, width) uint16 mm) of a binary depth frame."""
    (n,) = _HEADER_LEN.unpack_from(data)
    header = json.loads(data[4:4 + n])
    pixels = np.frombuffer(data, dtype="<u2", offset=4 + n)
    return header, pixels.reshape(header["height"], header["width"])
