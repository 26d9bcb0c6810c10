"""Every fusepose message (DESIGN §5): build, encode, validate, decode.

On the wire a message is a msgpack map with string keys, ``v`` (schema
version) and ``type``.  Versions only grow: a reader accepts any integer
``v >= 1`` and ignores keys it does not know, so newer senders may add keys.

The message classes validate and normalise whatever they are built from, so
decoding a payload and building a message in code share one set of checks.
Any problem raises ``SchemaError`` with a short machine-readable ``reason``;
``decode`` lets nothing else escape, whatever the bytes.  Callers own a
``RejectCounter`` and pass it in to have accepted/rejected messages counted.
"""
from __future__ import annotations

import math
import threading
import zlib
from collections import Counter
from dataclasses import dataclass, field

import msgpack
import numpy as np

from common.camera import Intrinsics

SCHEMA_VERSION = 1
MAX_DIM = 4096          # pixels per image side: bounds every depth allocation
QUAT_NORM_TOL = 1e-2    # accepted |‖q‖ − 1|; such quaternions are normalised
ZLIB_LEVEL = 1          # speed over ratio: depth goes out at camera rate
DEPTH_ENCODINGS = ("u16", "u16+zlib")
POSE_TYPES = ("pose", "truth")
STATES = ("init", "tracking", "imu_only", "lost")
LOOKUPS = ("optical", "inertial", "none")
BODY_PARTS = ("larm", "rarm", "lleg", "rleg", "body")
_IDENTITY = (1.0, 0.0, 0.0, 0.0)

REASONS = ("not-msgpack", "not-a-map", "missing-field", "wrong-type", "bad-version",
           "non-finite", "bad-size", "bad-encoding", "bad-quaternion", "bad-value",
           "bad-enum", "wrong-message-type")


class SchemaError(ValueError):
    """A message that fails validation; ``reason`` is one of ``REASONS``."""

    def __init__(self, reason: str, message: str):
        super().__init__(f"{reason}: {message}")
        self.reason = reason


# --- field checks (shared by decoding and by building in code) -------------

def _type_name(x) -> str:
    return type(x).__name__


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _is_bool(x) -> bool:
    return isinstance(x, (bool, np.bool_))


def _as_str(what: str, x) -> str:
    if not isinstance(x, str):
        raise SchemaError("wrong-type", f"{what} must be a string, got {_type_name(x)}")
    if not x:
        raise SchemaError("bad-value", f"{what} must not be empty")
    return x


def _as_int(what: str, x) -> int:
    if not _is_int(x):
        raise SchemaError("wrong-type", f"{what} must be an integer, got {_type_name(x)}")
    return int(x)


def _as_float(what: str, x) -> float:
    if not _is_number(x):
        raise SchemaError("wrong-type", f"{what} must be a number, got {_type_name(x)}")
    try:
        value = float(x)
    except OverflowError:
        value = math.inf
    if not math.isfinite(value):
        raise SchemaError("non-finite", f"{what} is {value}")
    return value


def _as_positive(what: str, x) -> float:
    value = _as_float(what, x)
    if value <= 0.0:
        raise SchemaError("bad-value", f"{what} must be > 0, got {value}")
    return value


def _as_share(what: str, x) -> float:
    value = _as_float(what, x)
    if not 0.0 <= value <= 1.0:
        raise SchemaError("bad-value", f"{what} must be in [0, 1], got {value}")
    return value


def _as_seq(what: str, x) -> int:
    value = _as_int(what, x)
    if value < 0:
        raise SchemaError("bad-value", f"{what} must be >= 0, got {value}")
    return value


def _as_choice(what: str, x, choices: tuple[str, ...], reason: str = "bad-enum") -> str:
    if not isinstance(x, str):
        raise SchemaError("wrong-type", f"{what} must be a string, got {_type_name(x)}")
    if x not in choices:
        raise SchemaError(reason, f"{what} must be one of {', '.join(choices)}; got {x!r}")
    return x


def _as_names(what: str, x) -> tuple[str, ...]:
    if not isinstance(x, (list, tuple)):
        raise SchemaError("wrong-type", f"{what} must be a list of strings, got {_type_name(x)}")
    names = tuple(x)
    if not (set(map(type, names)) <= {str} and all(names)):
        names = tuple(_as_str(f"{what}[{i}]", n) for i, n in enumerate(x))
    if not names:
        raise SchemaError("bad-size", f"{what} is empty")
    if len(set(names)) != len(names):
        raise SchemaError("bad-value", f"{what} has duplicate names")
    return names


# Per element kind: dtype, ndarray kinds accepted, the exact Python types of a
# wire list (checked in one C-level pass), and the full check for other lists.
_ELEMENTS = {
    "number": (np.float64, "fiu", frozenset({int, float}), _is_number),
    "integer": (np.int64, "iu", frozenset({int}), _is_int),
    "bool": (np.bool_, "b", frozenset({bool}), _is_bool),
}


def _as_array(what: str, x, element: str) -> np.ndarray:
    """A fresh array from an ndarray of the right kind or a flat list of scalars
    (the wire form; nested lists are not accepted, pass an array instead)."""
    dtype, kinds, wire_types, is_element = _ELEMENTS[element]
    if isinstance(x, np.ndarray):
        if x.dtype.kind not in kinds:
            raise SchemaError("wrong-type", f"{what} has dtype {x.dtype}")
    elif isinstance(x, (list, tuple)):
        if not wire_types.issuperset(map(type, x)):
            bad = next((i for i, e in enumerate(x) if not is_element(e)), None)
            if bad is not None:
                raise SchemaError("wrong-type", f"{what}[{bad}] is a {_type_name(x[bad])}")
    else:
        raise SchemaError("wrong-type", f"{what} must be a list, got {_type_name(x)}")
    try:
        return np.array(x, dtype=dtype)
    except OverflowError:
        raise SchemaError("bad-value", f"{what} holds a value out of range") from None


def _as_rows(what: str, x, width: int, count: int | None = None) -> np.ndarray:
    """(n, width) float64 from an (n, width) array or the flat list of the wire."""
    arr = _as_array(what, x, "number")
    if arr.ndim == 1 and arr.size % width == 0:
        arr = arr.reshape(-1, width)
    if arr.ndim != 2 or arr.shape[1] != width or (count is not None and arr.shape[0] != count):
        expected = f"{count}×{width}" if count is not None else f"n×{width}"
        raise SchemaError("bad-size", f"{what} has shape {arr.shape}, expected {expected}")
    if not np.isfinite(arr).all():
        raise SchemaError("non-finite", f"{what} holds NaN or Inf")
    return arr


def _as_unit_quats(what: str, q: np.ndarray) -> np.ndarray:
    """Normalise (in place) quaternions whose norms are within QUAT_NORM_TOL of 1."""
    norms = np.sqrt(np.einsum("ij,ij->i", q, q))  # inf for absurd components, no warning
    off = np.abs(norms - 1.0)
    worst = off.max(initial=0.0)
    if worst > QUAT_NORM_TOL:
        bad = int(np.argmax(off))
        raise SchemaError("bad-quaternion", f"{what}[{bad}] has norm {norms[bad]:.6g}, not 1")
    # All unit to rounding already: left as they are, so that re-encoding is exact.
    if worst > 1e-12:
        q /= norms[:, None]
    return q


def _as_bytes(what: str, x) -> bytes:
    if not isinstance(x, (bytes, bytearray, memoryview)):
        raise SchemaError("wrong-type", f"{what} must be bytes, got {_type_name(x)}")
    return bytes(x)


def _check_dims(width: int, height: int) -> None:
    for name, n in (("width", width), ("height", height)):
        if not 1 <= n <= MAX_DIM:
            raise SchemaError("bad-size", f"depth {name} {n} outside 1..{MAX_DIM}")


def _read_only(arr: np.ndarray) -> np.ndarray:
    arr.flags.writeable = False
    return arr


def _coerce(obj, name: str, check, *args) -> None:
    """Replace field ``name`` of a frozen dataclass by its checked value."""
    what = f"{type(obj).__name__}.{name}"
    object.__setattr__(obj, name, check(what, getattr(obj, name), *args))


# --- messages ---------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class DepthFrame:
    """One depth image.  ``data`` always holds the raw pixels (little-endian
    uint16, row-major, 0 = no measurement); ``encoding`` is how they go on
    the wire."""
    sensor: str
    seq: int
    t: float
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    scale: float
    data: bytes
    encoding: str = "u16"

    def __post_init__(self):
        _coerce(self, "sensor", _as_str)
        _coerce(self, "seq", _as_seq)
        _coerce(self, "t", _as_float)
        _coerce(self, "width", _as_int)
        _coerce(self, "height", _as_int)
        _check_dims(self.width, self.height)
        for name in ("fx", "fy", "scale"):
            _coerce(self, name, _as_positive)
        _coerce(self, "cx", _as_float)
        _coerce(self, "cy", _as_float)
        _coerce(self, "encoding", _as_choice, DEPTH_ENCODINGS, "bad-encoding")
        _coerce(self, "data", _as_bytes)
        expected = self.width * self.height * 2
        if len(self.data) != expected:
            raise SchemaError("bad-size", f"depth data has {len(self.data)} bytes, "
                                          f"{self.width}×{self.height} u16 needs {expected}")

    @classmethod
    def from_image(cls, image: np.ndarray, *, sensor: str, seq: int, t: float,
                   fx: float, fy: float, cx: float, cy: float, scale: float = 0.001,
                   encoding: str = "u16") -> "DepthFrame":
        """From a uint16 image (units of ``scale``) or a float image in metres.

        Metres are rounded to units; NaN, Inf, values <= 0 and depths beyond
        the uint16 range become 0 (no measurement), as a sensor reports them."""
        image = np.asarray(image)
        if image.ndim != 2:
            raise SchemaError("bad-size", f"depth image must be 2-D, got shape {image.shape}")
        if image.dtype.kind == "f":
            scale = _as_positive("depth scale", scale)
            with np.errstate(invalid="ignore", over="ignore"):
                image = np.rint(image / scale)
            image[~((image > 0) & (image <= np.iinfo(np.uint16).max))] = 0.0  # NaN compares False
        elif image.dtype != np.uint16:
            raise SchemaError("wrong-type", f"depth image must be uint16 or float, got {image.dtype}")
        data = np.ascontiguousarray(image, dtype="<u2").tobytes()
        return cls(sensor=sensor, seq=seq, t=t, width=image.shape[1], height=image.shape[0],
                   fx=fx, fy=fy, cx=cx, cy=cy, scale=scale, data=data, encoding=encoding)

    def image_u16(self) -> np.ndarray:
        """(height, width) uint16 view of the pixels (read-only)."""
        return np.frombuffer(self.data, dtype="<u2").reshape(self.height, self.width)

    def metres(self) -> np.ndarray:
        """(height, width) float64 depth in metres; 0 = no measurement."""
        return self.image_u16() * self.scale

    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def to_map(self) -> dict:
        data = zlib.compress(self.data, ZLIB_LEVEL) if self.encoding == "u16+zlib" else self.data
        return {"v": SCHEMA_VERSION, "type": "depth", "sensor": self.sensor, "seq": self.seq,
                "t": self.t, "width": self.width, "height": self.height,
                "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "scale": self.scale, "encoding": self.encoding, "data": data}


@dataclass(frozen=True, eq=False)
class ImuBundle:
    """All IMU readings of one body at one time.  ``quat`` is (n, 4) w x y z
    (or the flat wire list); a reading that is not ``ok`` carries no
    orientation and is stored as the identity, unchecked."""
    sensor: str
    seq: int
    t: float
    names: tuple[str, ...]
    quat: np.ndarray
    ok: np.ndarray

    def __post_init__(self):
        _coerce(self, "sensor", _as_str)
        _coerce(self, "seq", _as_seq)
        _coerce(self, "t", _as_float)
        _coerce(self, "names", _as_names)
        n = len(self.names)
        _coerce(self, "ok", _as_array, "bool")
        if self.ok.shape != (n,):
            raise SchemaError("bad-size", f"ImuBundle.ok has shape {self.ok.shape}, expected ({n},)")
        quat = _as_array("ImuBundle.quat", self.quat, "number")
        # A failed sensor may report anything (zeros, NaN): drop it before the checks.
        if quat.ndim == 1 and quat.size == 4 * n:
            quat = quat.reshape(n, 4)
        if quat.shape == (n, 4):
            quat[~self.ok] = _IDENTITY
        quat = _as_rows("ImuBundle.quat", quat, 4, n)
        object.__setattr__(self, "quat", _read_only(_as_unit_quats("ImuBundle.quat", quat)))
        _read_only(self.ok)

    def to_map(self) -> dict:
        return {"v": SCHEMA_VERSION, "type": "imu", "sensor": self.sensor, "seq": self.seq,
                "t": self.t, "names": list(self.names), "quat": self.quat.ravel().tolist(),
                "ok": self.ok.tolist()}


@dataclass(frozen=True, eq=False)
class PoseMessage:
    """A tracked ("pose") or ground-truth ("truth") skeleton pose in camera
    space: ``position`` (J, 3) metres, ``rotation`` (J, 4) global w x y z.
    ``in_view`` is required for truth and None for pose.  ``imu_missing`` (pose,
    optional: older senders have none) names the IMUs the frame was tracked without.
    ``velocity`` (J, 3) m/s and ``angular_velocity`` (J, 3) rad/s (pose, optional: None
    from older senders and where the tracker has no previous frame) are each joint's
    rate of change in camera space, the angular one a global rotation vector, for
    clients that extrapolate (``clients.api.Pose.predict``)."""
    type: str
    source: str
    seq: int
    t: float
    t_pub: float
    joints: tuple[str, ...]
    parents: np.ndarray
    position: np.ndarray
    rotation: np.ndarray
    state: str
    lookup: str
    visibility: dict = field(default_factory=dict)
    energy: float | None = None
    in_view: float | None = None
    imu_missing: tuple[str, ...] = ()
    velocity: np.ndarray | None = None
    angular_velocity: np.ndarray | None = None

    def __post_init__(self):
        _coerce(self, "type", _as_choice, POSE_TYPES, "wrong-message-type")
        _coerce(self, "source", _as_str)
        _coerce(self, "seq", _as_seq)
        _coerce(self, "t", _as_float)
        _coerce(self, "t_pub", _as_float)
        _coerce(self, "joints", _as_names)
        n = len(self.joints)
        object.__setattr__(self, "parents", _read_only(_as_parents("PoseMessage.parents", self.parents, n)))
        _coerce(self, "position", _as_rows, 3, n)
        _read_only(self.position)
        rotation = _as_rows("PoseMessage.rotation", self.rotation, 4, n)
        object.__setattr__(self, "rotation", _read_only(_as_unit_quats("PoseMessage.rotation", rotation)))
        _coerce(self, "state", _as_choice, STATES)
        _coerce(self, "lookup", _as_choice, LOOKUPS)
        _coerce(self, "visibility", _as_visibility)
        if self.energy is not None:
            _coerce(self, "energy", _as_float)
        if self.type == "truth":
            _coerce(self, "in_view", _as_share)
        elif self.in_view is not None:
            raise SchemaError("bad-value", "PoseMessage.in_view belongs to truth messages only")
        if self.imu_missing:
            _coerce(self, "imu_missing", _as_names)
        else:
            object.__setattr__(self, "imu_missing", ())
        for name in ("velocity", "angular_velocity"):
            if getattr(self, name) is not None:
                if self.type == "truth":
                    raise SchemaError("bad-value", f"PoseMessage.{name} belongs to poses only")
                _coerce(self, name, _as_rows, 3, n)
                _read_only(getattr(self, name))

    def to_map(self) -> dict:
        m = {"v": SCHEMA_VERSION, "type": self.type, "source": self.source, "seq": self.seq,
             "t": self.t, "t_pub": self.t_pub, "joints": list(self.joints),
             "parents": self.parents.tolist(), "position": self.position.ravel().tolist(),
             "rotation": self.rotation.ravel().tolist(), "state": self.state,
             "lookup": self.lookup, "visibility": dict(self.visibility), "energy": self.energy}
        if self.type == "truth":
            m["in_view"] = self.in_view
        elif self.imu_missing:
            m["imu_missing"] = list(self.imu_missing)
        for name in ("velocity", "angular_velocity"):
            if getattr(self, name) is not None:
                m[name] = getattr(self, name).ravel().tolist()
        return m


def _as_parents(what: str, x, n: int) -> np.ndarray:
    """Parent index per joint; each parent precedes its child, so the joints form a tree."""
    parents = _as_array(what, x, "integer")
    if parents.shape != (n,):
        raise SchemaError("bad-size", f"{what} has shape {parents.shape}, expected ({n},)")
    bad = np.flatnonzero((parents < -1) | (parents >= np.arange(n)))
    if bad.size:
        raise SchemaError("bad-value", f"{what}[{bad[0]}] = {parents[bad[0]]} is not -1 or an "
                                       "earlier joint")
    return parents.astype(np.int32)


def _as_visibility(what: str, x) -> dict[str, float]:
    """Body part → visible share; parts not listed are unknown."""
    if not isinstance(x, dict):
        raise SchemaError("wrong-type", f"{what} must be a map, got {_type_name(x)}")
    return {_as_str(f"{what} key", k): _as_share(f"{what}[{k!r}]", v) for k, v in x.items()}


Message = DepthFrame | ImuBundle | PoseMessage


# --- encode / decode ----------------------------------------------------------

def encode(msg: Message) -> bytes:
    """The msgpack payload to publish."""
    if not isinstance(msg, (DepthFrame, ImuBundle, PoseMessage)):
        raise TypeError(f"not a fusepose message: {_type_name(msg)}")
    return msgpack.packb(msg.to_map(), use_bin_type=True)


def _field(m: dict, name: str):
    try:
        return m[name]
    except KeyError:
        raise SchemaError("missing-field", f"{m.get('type', 'message')} has no '{name}'") from None


def _inflate(data: bytes, size: int) -> bytes:
    """zlib-decompress exactly ``size`` bytes, never more (zip bombs)."""
    inflater = zlib.decompressobj()
    try:
        out = inflater.decompress(data, size)
        if not inflater.eof and inflater.decompress(inflater.unconsumed_tail, 1):
            raise SchemaError("bad-size", f"depth zlib data inflates beyond {size} bytes")
    except zlib.error as exc:
        raise SchemaError("bad-encoding", f"depth zlib data is corrupt ({exc})") from None
    if not inflater.eof:
        raise SchemaError("bad-encoding", "depth zlib data is truncated")
    if inflater.unused_data:
        raise SchemaError("bad-encoding", "depth zlib data has trailing bytes")
    if len(out) != size:
        raise SchemaError("bad-size", f"depth zlib data inflates to {len(out)} bytes, expected {size}")
    return out


def _depth_from_map(m: dict) -> DepthFrame:
    width = _as_int("depth width", _field(m, "width"))
    height = _as_int("depth height", _field(m, "height"))
    _check_dims(width, height)  # before any allocation sized by them
    encoding = _as_choice("depth encoding", _field(m, "encoding"), DEPTH_ENCODINGS, "bad-encoding")
    data = _as_bytes("depth data", _field(m, "data"))
    if encoding == "u16+zlib":
        data = _inflate(data, width * height * 2)
    return DepthFrame(sensor=_field(m, "sensor"), seq=_field(m, "seq"), t=_field(m, "t"),
                      width=width, height=height, fx=_field(m, "fx"), fy=_field(m, "fy"),
                      cx=_field(m, "cx"), cy=_field(m, "cy"), scale=_field(m, "scale"),
                      data=data, encoding=encoding)


def _imu_from_map(m: dict) -> ImuBundle:
    return ImuBundle(**{name: _field(m, name) for name in ("sensor", "seq", "t", "names", "quat", "ok")})


_POSE_FIELDS = ("type", "source", "seq", "t", "t_pub", "joints", "parents", "position",
                "rotation", "state", "lookup", "visibility", "energy")


def _pose_from_map(m: dict) -> PoseMessage:
    fields = {name: _field(m, name) for name in _POSE_FIELDS}
    if fields["type"] == "truth":
        fields["in_view"] = _field(m, "in_view")
    else:
        fields["imu_missing"] = m.get("imu_missing", ())
        fields["velocity"] = m.get("velocity")
        fields["angular_velocity"] = m.get("angular_velocity")
    return PoseMessage(**fields)


_FROM_MAP = {"depth": _depth_from_map, "imu": _imu_from_map,
             "pose": _pose_from_map, "truth": _pose_from_map}


def _unpack(payload) -> dict:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise SchemaError("not-msgpack", f"payload must be bytes, got {_type_name(payload)}")
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    # The parser's own errors (bad format, truncation, bad UTF-8, unhashable keys).
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise SchemaError("not-msgpack", f"payload is not one msgpack object ({exc})") from None
    if not isinstance(m, dict):
        raise SchemaError("not-a-map", f"payload is a msgpack {_type_name(m)}, not a map")
    if not all(isinstance(k, str) for k in m):
        raise SchemaError("not-a-map", "payload map has non-string keys")
    version = _field(m, "v")
    if not _is_int(version) or version < 1:
        raise SchemaError("bad-version", f"v must be an integer >= 1, got {version!r}")
    return m


def _decode(payload, types: tuple[str, ...]) -> Message:
    m = _unpack(payload)
    kind = _field(m, "type")
    if not isinstance(kind, str):
        raise SchemaError("wrong-type", f"type must be a string, got {_type_name(kind)}")
    if kind not in types:
        raise SchemaError("wrong-message-type", f"expected {' or '.join(types)}, got {kind!r}")
    return _FROM_MAP[kind](m)


def _counted(payload, types, counters: "RejectCounter | None", key: str | None) -> Message:
    try:
        msg = _decode(payload, types)
    except SchemaError as exc:
        if counters is not None:
            counters.reject(exc.reason, key)
        raise
    if counters is not None:
        counters.accept(key)
    return msg


def decode(payload: bytes, counters: "RejectCounter | None" = None,
           key: str | None = None) -> Message:
    """Any message; raises SchemaError (counted in ``counters`` under ``key``)."""
    return _counted(payload, tuple(_FROM_MAP), counters, key)


def decode_depth(payload: bytes, counters: "RejectCounter | None" = None,
                 key: str | None = None) -> DepthFrame:
    return _counted(payload, ("depth",), counters, key)


def decode_imu(payload: bytes, counters: "RejectCounter | None" = None,
               key: str | None = None) -> ImuBundle:
    return _counted(payload, ("imu",), counters, key)


def decode_pose(payload: bytes, counters: "RejectCounter | None" = None,
                key: str | None = None) -> PoseMessage:
    """A "pose" or "truth" message."""
    return _counted(payload, POSE_TYPES, counters, key)


# --- counting -----------------------------------------------------------------

class RejectCounter:
    """Accepted and rejected messages by reason, in total and per key.

    Thread-safe: zenoh callbacks decode on their own threads while the info
    queryable takes snapshots."""

    def __init__(self):
        self._lock = threading.Lock()
        self._accepted: Counter = Counter()
        self._rejected: dict[str | None, Counter] = {}

    def accept(self, key: str | None = None) -> None:
        with self._lock:
            self._accepted[None] += 1
            if key is not None:
                self._accepted[key] += 1

    def reject(self, reason: str, key: str | None = None) -> None:
        with self._lock:
            for scope in (None, key) if key is not None else (None,):
                self._rejected.setdefault(scope, Counter())[reason] += 1

    def _tally(self, scope: str | None) -> dict:
        reasons = self._rejected.get(scope, Counter())
        return {"accepted": self._accepted[scope], "rejected": sum(reasons.values()),
                "reasons": dict(sorted(reasons.items()))}

    def snapshot(self) -> dict:
        """JSON-ready: ``{"accepted", "rejected", "reasons", "keys": {key: {...}}}``."""
        with self._lock:
            keys = sorted({k for k in self._accepted if k is not None}
                          | {k for k in self._rejected if k is not None})
            return {**self._tally(None), "keys": {k: self._tally(k) for k in keys}}
