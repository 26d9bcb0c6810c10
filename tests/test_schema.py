"""Message schema (DESIGN §5): round trips, and every kind of bad payload."""
from __future__ import annotations

import math
import tracemalloc
import zlib

import msgpack
import numpy as np
import pytest

from common.skeleton import JOINTS, PARENTS
from common.wire import schema
from common.wire.schema import (DepthFrame, ImuBundle, PoseMessage, RejectCounter, SchemaError,
                                decode, decode_depth, decode_imu, decode_pose, encode)

IMU_NAMES = ("root", "larm", "rarm", "lleg", "rleg", "head")


def random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def make_depth(encoding="u16", width=8, height=6, seed=0):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 5000, size=(height, width), dtype=np.uint16)
    return DepthFrame.from_image(image, sensor="cam0", seq=7, t=1700000000.25, fx=287.5,
                                 fy=287.5, cx=159.5, cy=119.5, encoding=encoding)


def make_imu(seed=0):
    rng = np.random.default_rng(seed)
    return ImuBundle(sensor="body0", seq=3, t=1700000000.5, names=IMU_NAMES,
                     quat=random_quats(rng, 6), ok=np.array([True] * 5 + [False]))


def make_pose(kind="pose", seed=0):
    rng = np.random.default_rng(seed)
    n = len(JOINTS)
    return PoseMessage(type=kind, source="tracker0", seq=11, t=1700000000.75,
                       t_pub=1700000000.76, joints=JOINTS, parents=PARENTS,
                       position=rng.normal(size=(n, 3)), rotation=random_quats(rng, n),
                       state="tracking", lookup="optical",
                       visibility={"larm": 1.0, "rarm": 0.25, "lleg": 0.0, "rleg": 1, "body": 0.9},
                       energy=0.125 if kind == "pose" else None,
                       in_view=0.95 if kind == "truth" else None)


MAKERS = {"depth": make_depth, "depth-zlib": lambda: make_depth("u16+zlib"),
          "imu": make_imu, "pose": make_pose, "truth": lambda: make_pose("truth")}


def pack(m: dict) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


def wire(name: str) -> dict:
    """The wire map of a valid message, to be spoiled by a test."""
    return msgpack.unpackb(encode(MAKERS[name]()), raw=False)


def reason(payload, decoder=decode) -> str:
    with pytest.raises(SchemaError) as info:
        decoder(payload)
    return info.value.reason


# --- round trips ----------------------------------------------------------------

@pytest.mark.parametrize("encoding", schema.DEPTH_ENCODINGS)
def test_depth_round_trip(encoding):
    sent = make_depth(encoding, width=320, height=240)
    got = decode_depth(encode(sent))
    for name in ("sensor", "seq", "t", "width", "height", "fx", "fy", "cx", "cy", "scale",
                 "encoding", "data"):
        assert getattr(got, name) == getattr(sent, name), name
    assert got.image_u16().shape == (240, 320)
    np.testing.assert_array_equal(got.image_u16(), sent.image_u16())
    assert got.intrinsics().fx == 287.5


def test_depth_zlib_is_smaller_for_a_smooth_image():
    image = np.full((240, 320), 2000, dtype=np.uint16)
    plain = DepthFrame.from_image(image, sensor="c", seq=0, t=0.0, fx=1, fy=1, cx=0, cy=0)
    packed = DepthFrame.from_image(image, sensor="c", seq=0, t=0.0, fx=1, fy=1, cx=0, cy=0,
                                   encoding="u16+zlib")
    assert len(encode(packed)) < len(encode(plain)) / 10


def test_depth_from_metres_rounds_to_units_and_blanks_invalid_pixels():
    metres = np.array([[1.2344, 1.2346, 0.0, -1.0], [np.nan, np.inf, 70.0, 65.535]])
    frame = DepthFrame.from_image(metres, sensor="c", seq=0, t=0.0, fx=1, fy=1, cx=0, cy=0)
    np.testing.assert_array_equal(frame.image_u16(), [[1234, 1235, 0, 0], [0, 0, 0, 65535]])
    np.testing.assert_allclose(decode_depth(encode(frame)).metres()[0, :2], [1.234, 1.235])


def test_depth_metres_use_the_scale():
    image = np.array([[100, 0]], dtype=np.uint16)
    frame = DepthFrame.from_image(image, sensor="c", seq=0, t=0.0, fx=1, fy=1, cx=0, cy=0,
                                  scale=0.0125)
    np.testing.assert_allclose(decode_depth(encode(frame)).metres(), [[1.25, 0.0]])


@pytest.mark.parametrize("image, why", [
    (np.zeros((2, 2, 2), dtype=np.uint16), "bad-size"),
    (np.zeros((2, 2), dtype=np.int32), "wrong-type"),
    (np.zeros((0, 4), dtype=np.uint16), "bad-size"),
])
def test_depth_from_bad_image(image, why):
    with pytest.raises(SchemaError) as info:
        DepthFrame.from_image(image, sensor="c", seq=0, t=0.0, fx=1, fy=1, cx=0, cy=0)
    assert info.value.reason == why


def test_imu_round_trip_keeps_names_order_and_flags():
    sent = make_imu()
    got = decode_imu(encode(sent))
    assert got.names == IMU_NAMES and (got.sensor, got.seq, got.t) == ("body0", 3, sent.t)
    np.testing.assert_array_equal(got.ok, [True] * 5 + [False])
    np.testing.assert_array_equal(got.quat[:5], sent.quat[:5])
    np.testing.assert_array_equal(got.quat[5], [1, 0, 0, 0])


def test_imu_failed_reading_may_hold_anything():
    quats = random_quats(np.random.default_rng(1), 6)
    quats[2] = np.nan
    ok = np.array([True, True, False, True, True, True])
    got = decode_imu(encode(ImuBundle("b", 0, 0.0, IMU_NAMES, quats, ok)))
    np.testing.assert_array_equal(got.quat[2], [1, 0, 0, 0])
    m = wire("imu")
    m["quat"][20:24] = [0, 0, 0, 0]  # sensor 5 is not ok
    assert decode_imu(pack(m)).quat[5, 0] == 1.0


@pytest.mark.parametrize("kind", schema.POSE_TYPES)
def test_pose_round_trip(kind):
    sent = make_pose(kind)
    got = decode_pose(encode(sent))
    for name in ("type", "source", "seq", "t", "t_pub", "joints", "state", "lookup",
                 "visibility", "energy", "in_view"):
        assert getattr(got, name) == getattr(sent, name), name
    for name in ("parents", "position", "rotation"):
        np.testing.assert_array_equal(getattr(got, name), getattr(sent, name))
    assert got.position.shape == (23, 3) and got.rotation.shape == (23, 4)


def test_pose_in_view_is_truth_only():
    assert "in_view" not in msgpack.unpackb(encode(make_pose("pose")))
    m = wire("pose")
    m["in_view"] = "ignored: unknown key for a pose"
    assert decode_pose(pack(m)).in_view is None
    with pytest.raises(SchemaError):
        PoseMessage(**{**vars(make_pose("pose")), "in_view": 0.5})


def test_decoded_arrays_are_read_only():
    pose = decode_pose(encode(make_pose()))
    with pytest.raises(ValueError):
        pose.position[0, 0] = 1.0
    with pytest.raises(ValueError):
        decode_depth(encode(make_depth())).image_u16()[0, 0] = 1


def test_encode_refuses_other_objects():
    with pytest.raises(TypeError):
        encode({"v": 1, "type": "imu"})


# --- arbitrary bytes --------------------------------------------------------------

def assert_decodes_or_rejects(payload):
    try:
        msg = decode(payload)
    except SchemaError as exc:
        assert exc.reason in schema.REASONS
        return None
    assert isinstance(msg, (DepthFrame, ImuBundle, PoseMessage))
    return msg


def test_random_bytes_are_rejected_cleanly():
    rng = np.random.default_rng(1234)
    for _ in range(3000):
        assert_decodes_or_rejects(rng.bytes(int(rng.integers(0, 80))))


def test_mutated_messages_are_rejected_or_valid():
    rng = np.random.default_rng(99)
    valid = [encode(make()) for name, make in MAKERS.items()]
    accepted = 0
    for i in range(3000):
        data = bytearray(valid[i % len(valid)])
        for _ in range(int(rng.integers(1, 4))):
            pos = int(rng.integers(0, len(data)))
            action = rng.integers(0, 3)
            if action == 0:
                data[pos] = int(rng.integers(0, 256))
            elif action == 1:
                del data[pos]
            else:
                data.insert(pos, int(rng.integers(0, 256)))
        accepted += assert_decodes_or_rejects(bytes(data)) is not None
    assert 0 < accepted < 3000  # both paths were exercised


@pytest.mark.parametrize("name", MAKERS)
def test_every_truncation_is_not_msgpack(name):
    payload = encode(MAKERS[name]())
    for cut in range(len(payload)):
        assert reason(payload[:cut]) == "not-msgpack", cut
    assert reason(payload + b"\x00") == "not-msgpack"  # trailing bytes


@pytest.mark.parametrize("payload", ["text", None, 12, [b"x"]])
def test_non_bytes_payload(payload):
    assert reason(payload) == "not-msgpack"


@pytest.mark.parametrize("obj", [[1, 2], 3, "depth", None, {1: 2, "v": 1, "type": "imu"}])
def test_not_a_map(obj):
    assert reason(pack(obj)) == "not-a-map"


# --- fields -------------------------------------------------------------------------

REQUIRED = {
    "depth": ("v", "type", "sensor", "seq", "t", "width", "height", "fx", "fy", "cx", "cy",
              "scale", "encoding", "data"),
    "imu": ("v", "type", "sensor", "seq", "t", "names", "quat", "ok"),
    "pose": ("v", "type", "source", "seq", "t", "t_pub", "joints", "parents", "position",
             "rotation", "state", "lookup", "visibility", "energy"),
    "truth": ("in_view",),
}


@pytest.mark.parametrize("name, key", [(n, k) for n, ks in REQUIRED.items() for k in ks])
def test_missing_field(name, key):
    m = wire(name)
    del m[key]
    assert reason(pack(m)) == "missing-field"


STRING, INT, FLOAT, BYTES, LIST = (
    [1, None, b"x", [], True], [1.5, "1", None, True, []], ["1", True, [], b"", {}],
    ["x", 1, None, []], [None, "x", 1, {}])
WRONG_TYPES = {
    "depth": {"type": STRING, "sensor": STRING, "seq": INT, "t": FLOAT + [None], "width": INT,
              "height": INT, "fx": FLOAT, "fy": FLOAT, "cx": FLOAT, "cy": FLOAT,
              "scale": FLOAT, "encoding": STRING, "data": BYTES},
    "imu": {"sensor": STRING, "seq": INT, "t": FLOAT, "names": LIST + [[1] * 6],
            "quat": LIST + [["1"] * 24, [None] * 24, [True] * 24, [[1, 0, 0, 0]] * 6],
            "ok": LIST + [[1] * 6, [None] * 6]},
    "pose": {"source": STRING, "seq": INT, "t": FLOAT, "t_pub": FLOAT, "joints": LIST,
             "parents": LIST + [[-1] + [0.0] * 22, [True] * 23],
             "position": LIST + [[b"0"] * 69], "rotation": LIST + [[{}] * 92],
             "state": STRING, "lookup": STRING, "visibility": [None, [], "x", {"larm": "1"}],
             "energy": FLOAT},
    "truth": {"in_view": FLOAT + [None]},
}


@pytest.mark.parametrize("name, key, value", [
    (n, k, v) for n, fields in WRONG_TYPES.items() for k, vs in fields.items() for v in vs])
def test_wrong_type(name, key, value):
    m = wire(name)
    m[key] = value
    assert reason(pack(m)) == "wrong-type"


NUMERIC = {
    "depth": ("t", "fx", "fy", "cx", "cy", "scale"),
    "imu": ("t", "quat"),
    "pose": ("t", "t_pub", "energy", "position", "rotation", "visibility"),
    "truth": ("in_view",),
}


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name, key", [(n, k) for n, ks in NUMERIC.items() for k in ks])
def test_non_finite(name, key, bad):
    m = wire(name)
    if isinstance(m[key], list):
        m[key][1] = bad
    elif isinstance(m[key], dict):
        m[key]["rarm"] = bad
    else:
        m[key] = bad
    assert reason(pack(m)) == "non-finite"


@pytest.mark.parametrize("name, key, value, why", [
    ("depth", "encoding", "png", "bad-encoding"),
    ("depth", "seq", -1, "bad-value"),
    ("depth", "fx", 0.0, "bad-value"),
    ("depth", "scale", -0.001, "bad-value"),
    ("depth", "sensor", "", "bad-value"),
    ("depth", "width", 0, "bad-size"),
    ("depth", "width", -8, "bad-size"),
    ("depth", "width", schema.MAX_DIM + 1, "bad-size"),
    ("depth", "width", 2 ** 64 - 1, "bad-size"),
    ("depth", "height", 7, "bad-size"),          # data no longer matches
    ("depth", "data", b"\x00" * 95, "bad-size"),
    ("imu", "names", list(IMU_NAMES[:5]), "bad-size"),
    ("imu", "names", [], "bad-size"),
    ("imu", "names", ["root"] * 6, "bad-value"),
    ("imu", "quat", [1.0, 0.0, 0.0, 0.0] * 5, "bad-size"),
    ("imu", "quat", [1.0, 0.0, 0.0, 0.0] * 6 + [1.0], "bad-size"),
    ("imu", "ok", [True] * 7, "bad-size"),
    ("imu", "quat", [0.0, 0.0, 0.0, 0.0] * 6, "bad-quaternion"),
    ("imu", "quat", [1.5, 0.0, 0.0, 0.0] * 6, "bad-quaternion"),
    ("pose", "parents", [-1] + [0] * 21, "bad-size"),
    ("pose", "parents", [-1] + [23] * 22, "bad-value"),
    ("pose", "parents", [-1, 1] + [0] * 21, "bad-value"),   # own parent: no tree
    ("pose", "parents", [-2] + [0] * 22, "bad-value"),
    ("pose", "parents", [-1] + [2 ** 64 - 1] * 22, "bad-value"),
    ("pose", "position", [0.0] * 66, "bad-size"),
    ("pose", "rotation", [0.0, 0.0, 0.0, 0.0] * 23, "bad-quaternion"),
    ("pose", "joints", list(JOINTS[:-1]), "bad-size"),
    ("pose", "state", "sleeping", "bad-enum"),
    ("pose", "lookup", "both", "bad-enum"),
    ("pose", "visibility", {"larm": 1.5}, "bad-value"),
    ("pose", "visibility", {"larm": -0.1}, "bad-value"),
    ("truth", "in_view", 1.01, "bad-value"),
    ("pose", "type", "telemetry", "wrong-message-type"),
])
def test_bad_value(name, key, value, why):
    m = wire(name)
    m[key] = value
    assert reason(pack(m)) == why


def test_quaternions_within_tolerance_are_normalised():
    m = wire("imu")
    m["quat"][0:4] = [1.004, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(decode_imu(pack(m)).quat[0], [1, 0, 0, 0], atol=1e-15)
    m["quat"][0:4] = [1.0 + 2 * schema.QUAT_NORM_TOL, 0.0, 0.0, 0.0]
    assert reason(pack(m)) == "bad-quaternion"


def test_energy_may_be_null_and_visibility_empty():
    m = wire("pose")
    m["energy"], m["visibility"] = None, {}
    got = decode_pose(pack(m))
    assert got.energy is None and got.visibility == {}


# --- sizes and zlib ----------------------------------------------------------------------

def reason_and_peak_memory(payload: bytes) -> tuple[str, int]:
    """The rejection reason of ``payload`` and the peak bytes allocated finding it."""
    tracemalloc.start()
    try:
        return reason(payload), tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("encoding", schema.DEPTH_ENCODINGS)
def test_huge_depth_header_is_rejected_before_allocating(encoding):
    m = wire("depth-zlib" if encoding == "u16+zlib" else "depth")
    m["width"] = m["height"] = 2 ** 30
    reason_, peak = reason_and_peak_memory(pack(m))
    assert reason_ == "bad-size"
    assert peak < 1 << 20


def zlib_stream(chunks: list[bytes]) -> bytes:
    packer = zlib.compressobj(9)
    return b"".join(packer.compress(c) for c in chunks) + packer.flush()


def test_zlib_bomb_is_rejected_with_bounded_memory():
    m = wire("depth-zlib")
    m["width"], m["height"] = 320, 240
    m["data"] = zlib_stream([bytes(1 << 20)] * 32)   # 32 MiB of zeros in ~32 KB
    reason_, peak = reason_and_peak_memory(pack(m))
    assert reason_ == "bad-size"
    assert peak < 8 << 20


@pytest.mark.parametrize("spoil, why", [
    (lambda z: z + b"garbage", "bad-encoding"),
    (lambda z: z[:-6], "bad-encoding"),                         # truncated stream
    (lambda z: z[:2] + bytes(b ^ 0x5A for b in z[2:]), "bad-encoding"),
    (lambda z: b"not zlib at all", "bad-encoding"),
    (lambda z: zlib.compress(bytes(95)), "bad-size"),           # one byte short
    (lambda z: zlib.compress(bytes(97)), "bad-size"),           # one byte long
    (lambda z: zlib_stream([bytes(48), bytes(48)]), None),      # multi-chunk stream is fine
])
def test_zlib_payload_problems(spoil, why):
    m = wire("depth-zlib")   # 8×6: 96 bytes of pixels
    m["data"] = spoil(m["data"])
    if why is None:
        assert decode_depth(pack(m)).image_u16().sum() == 0
    else:
        assert reason(pack(m)) == why


# --- versions and message types -------------------------------------------------------------

@pytest.mark.parametrize("name", MAKERS)
def test_future_version_with_unknown_keys_is_accepted(name):
    m = wire(name)
    m.update(v=7, colour="blue", extra={"nested": [1, 2]})
    assert isinstance(decode(pack(m)), type(MAKERS[name]()))


@pytest.mark.parametrize("v", [0, -1, "1", 1.0, True, None, [1]])
def test_bad_version(v):
    m = wire("imu")
    m["v"] = v
    assert reason(pack(m)) == "bad-version"


@pytest.mark.parametrize("decoder, wrong", [
    (decode_depth, "imu"), (decode_depth, "pose"), (decode_imu, "depth"),
    (decode_imu, "truth"), (decode_pose, "depth"), (decode_pose, "imu"),
])
def test_typed_decoders_check_the_type(decoder, wrong):
    assert reason(encode(MAKERS[wrong]()), decoder) == "wrong-message-type"


def test_typed_pose_decoder_takes_truth():
    assert decode_pose(encode(make_pose("truth"))).type == "truth"


def test_unknown_type_is_rejected():
    m = wire("imu")
    m["type"] = "weather"
    assert reason(pack(m)) == "wrong-message-type"


# --- counting ---------------------------------------------------------------------------------

def one_payload_per_reason() -> dict[str, bytes]:
    def spoiled(name, **changes):
        m = wire(name)
        m.update(changes)
        return pack({k: v for k, v in m.items() if v is not ...})
    return {
        "not-msgpack": b"\xc1",
        "not-a-map": pack([1]),
        "missing-field": spoiled("imu", ok=...),
        "wrong-type": spoiled("imu", seq="3"),
        "bad-version": spoiled("imu", v=0),
        "non-finite": spoiled("depth", fx=math.nan),
        "bad-size": spoiled("depth", width=2 ** 30),
        "bad-encoding": spoiled("depth", encoding="jpeg"),
        "bad-quaternion": spoiled("imu", quat=[0.0] * 24),
        "bad-value": spoiled("pose", seq=-5),
        "bad-enum": spoiled("pose", state="asleep"),
        "wrong-message-type": spoiled("imu", type="weather"),
    }


def test_counter_counts_each_reason_overall_and_per_key():
    payloads = one_payload_per_reason()
    assert set(payloads) == set(schema.REASONS)
    counters = RejectCounter()
    for why, payload in payloads.items():
        with pytest.raises(SchemaError) as info:
            decode(payload, counters, key="fusepose/bad")
        assert info.value.reason == why
    for _ in range(3):
        decode(encode(make_imu()), counters, key="fusepose/imu/body0")
    decode_depth(encode(make_depth()), counters)  # no key: totals only
    snap = counters.snapshot()
    assert snap["accepted"] == 4 and snap["rejected"] == len(schema.REASONS)
    assert snap["reasons"] == {why: 1 for why in schema.REASONS}
    assert snap["keys"] == {
        "fusepose/bad": {"accepted": 0, "rejected": len(schema.REASONS),
                         "reasons": {why: 1 for why in schema.REASONS}},
        "fusepose/imu/body0": {"accepted": 3, "rejected": 0, "reasons": {}},
    }


def test_typed_decoder_counts_a_wrong_type():
    counters = RejectCounter()
    with pytest.raises(SchemaError):
        decode_imu(encode(make_depth()), counters)
    assert counters.snapshot()["reasons"] == {"wrong-message-type": 1}


def test_counters_are_independent():
    first, second = RejectCounter(), RejectCounter()
    decode(encode(make_imu()), first)
    assert second.snapshot() == {"accepted": 0, "rejected": 0, "reasons": {}, "keys": {}}
