"""Serial IMU gateways: the Xbus and text codecs, sensor maps, bundling, and
both protocols end to end over real pseudo-terminals with a simulated device
that corrupts, truncates and garbles its stream, disappears and comes back.

Run as a script, this file is the simulated device the end-to-end tests start:
``python tests/test_serial_imu.py {xsens|text} LINK TICKS1 GAP_S TICKS2``.
"""
from __future__ import annotations

import functools
import json
import math
import os
import queue
import select
import struct
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from helpers import poll_until
from common.sources import SourceError
from common.sources import textproto as tp
from common.sources import xsens as xb
from common.sources.imu import (BundleAssembler, ImuMap, TEXT_DEFAULT_MAP, XSENS_DEFAULT_MAP,
                                text_key, unit_quaternion, xsens_key)

ROOT = Path(__file__).resolve().parent.parent
HANG_BOUND_S = 20.0   # a bound on a hang, not a performance figure
NAMES = ("root", "larm", "rarm", "lleg", "rleg", "head")


# --- Xbus framing -----------------------------------------------------------------------

def test_known_commands_match_the_protocol_bytes():
    assert xb.goto_measurement() == bytes([0xFA, 0xFF, 0x10, 0x00, 0xF1])
    assert xb.encode_message(0xFF, xb.MID_GOTO_CONFIG) == bytes([0xFA, 0xFF, 0x30, 0x00, 0xD1])


@pytest.mark.parametrize("size", [0, 1, 254, 255, 300, xb.MAX_PAYLOAD])
def test_every_byte_after_the_preamble_sums_to_zero(size):
    data = bytes(np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8))
    frame = xb.encode_message(3, xb.MID_MTDATA2, data)
    assert frame[0] == 0xFA and sum(frame[1:]) % 256 == 0
    assert xb.XbusDecoder().feed(frame) == [xb.XbusMessage(3, xb.MID_MTDATA2, data)]


def test_extended_length_from_255_bytes():
    frame = xb.encode_message(1, 0x36, bytes(255))
    assert frame[3] == 0xFF and frame[4:6] == bytes([0x00, 0xFF]) and len(frame) == 255 + 7
    assert xb.encode_message(1, 0x36, bytes(254))[3] == 254
    with pytest.raises(xb.XbusError, match="exceeds"):
        xb.encode_message(1, 0x36, bytes(xb.MAX_PAYLOAD + 1))


def test_decoder_accepts_a_stream_cut_anywhere():
    frames = [xb.encode_message(b, 0x36, bytes(i % 256 for i in range(b * 40))) for b in range(1, 9)]
    stream = b"".join(frames)
    dec = xb.XbusDecoder()
    got = [m for i in range(len(stream)) for m in dec.feed(stream[i:i + 1])]
    assert [m.bid for m in got] == list(range(1, 9)) and dec.pending() == 0
    assert dec.garbage_bytes == 0 and dec.bad_checksum == 0


def test_decoder_resyncs_after_garbage_bad_checksums_and_partial_frames():
    good = [xb.encode_message(b, 0x36, struct.pack(">HBH", 0x1020, 2, b)) for b in range(1, 5)]
    corrupt = bytearray(good[1])
    corrupt[-1] ^= 0x55
    partial = good[2][:5]
    garbage = b"\x00\x13\xfa\xfa\x01 noise \xff"
    stream = garbage + good[0] + bytes(corrupt) + partial + good[2] + good[3]
    dec = xb.XbusDecoder()
    got = dec.feed(stream)
    assert [m.bid for m in got] == [1, 3, 4]
    assert dec.bad_checksum >= 2            # the corrupt frame and the cut one
    # every byte that is not part of a decoded frame is counted as garbage
    assert dec.garbage_bytes == len(stream) - sum(len(good[i]) for i in (0, 2, 3))
    assert dec.pending() == 0


def test_an_impossible_extended_length_is_a_false_preamble():
    dec = xb.XbusDecoder()
    frame = xb.encode_message(2, 0x36, b"\x01\x02")
    got = dec.feed(bytes([0xFA, 0x01, 0x36, 0xFF, 0x7F, 0xFF]) + frame)
    assert [m.data for m in got] == [b"\x01\x02"] and dec.bad_length == 1


# --- MTData2 --------------------------------------------------------------------------------

def _hand_made_mtdata2() -> bytes:
    """Packet counter 42, sample time fine 4200, float32 ENU quaternion, built
    field by field from the protocol description (no encoder involved)."""
    q = (0.5, -0.5, 0.5, 0.5)
    payload = (bytes([0x10, 0x20, 2]) + (42).to_bytes(2, "big")
               + bytes([0x10, 0x60, 4]) + (4200).to_bytes(4, "big")
               + bytes([0x20, 0x10, 16]) + b"".join(struct.pack(">f", v) for v in q)
               + bytes([0x40, 0x20, 12]) + bytes(12))        # an acceleration packet, skipped
    body = bytes([0xFF, 0x36, len(payload)]) + payload
    return bytes([0xFA]) + body + bytes([(256 - sum(body) % 256) % 256])


def test_a_hand_made_mtdata2_frame_decodes():
    (msg,) = xb.XbusDecoder().feed(_hand_made_mtdata2())
    assert (msg.bid, msg.mid) == (0xFF, 0x36)
    d = xb.parse_mtdata2(msg.data)
    assert (d.packet_counter, d.sample_time_fine, d.device_id) == (42, 4200, None)
    assert d.quaternion == (0.5, -0.5, 0.5, 0.5) and d.coord == "ENU" and d.skipped == 1


def test_fixed_point_16_32_layout():
    # 1.5 = integer part 1, fraction 0x80000000; -0.25 = integer -1, fraction 0xC0000000
    raw = struct.pack(">Ih", 0x80000000, 1) + struct.pack(">Ih", 0xC0000000, -1) \
        + struct.pack(">Ih", 0, 0) + struct.pack(">Ih", 0, 1)
    packet = bytes([0x20, 0x12, 24]) + raw
    assert xb.parse_mtdata2(packet).quaternion == (1.5, -0.25, 0.0, 1.0)
    assert xb.encode_mtdata2(quaternion=(1.5, -0.25, 0.0, 1.0), fmt=xb.FP1632) == packet


@pytest.mark.parametrize("fmt, tol", [(xb.FLOAT32, 1e-7), (xb.FP1220, 1e-6),
                                      (xb.FP1632, 1e-9), (xb.FLOAT64, 0.0)])
@pytest.mark.parametrize("coord", ["ENU", "NED", "NWU"])
def test_mtdata2_round_trip(fmt, tol, coord):
    q = (0.18257418583505536, 0.3651483716701107, -0.5477225575051661, 0.7302967433402214)
    data = xb.encode_mtdata2(packet_counter=65535, sample_time_fine=123456789, quaternion=q,
                             fmt=fmt, coord=coord, device_id=0x00B41234)
    d = xb.parse_mtdata2(data)
    assert (d.packet_counter, d.sample_time_fine, d.device_id) == (65535, 123456789, 0x00B41234)
    assert np.abs(np.subtract(d.quaternion, q)).max() <= tol and d.coord == coord


@pytest.mark.parametrize("data, match", [
    (bytes([0x10, 0x20]), "stray"),
    (bytes([0x10, 0x20, 4, 0, 1]), "claims 4"),
    (bytes([0x10, 0x20, 3, 0, 1, 2]), "has 3 bytes"),
    (bytes([0x20, 0x10, 12]) + bytes(12), "expected 16"),
    (bytes([0x20, 0x1C, 16]) + bytes(16), "coordinate"),
])
def test_broken_mtdata2_packets_are_errors(data, match):
    with pytest.raises(xb.XbusError, match=match):
        xb.parse_mtdata2(data)


# --- text protocol ----------------------------------------------------------------------------

def test_text_line_format_and_checksum():
    line = tp.encode_line(1234, [("root", (1.0, 0.0, 0.0, 0.0)), ("3", None)])
    body = b"FPQ,1234,root,1.000000,0.000000,0.000000,0.000000,3,,,,"
    cs = functools.reduce(lambda a, b: a ^ b, body, 0)
    assert line == b"$" + body + b"*" + f"{cs:02X}".encode() + b"\r\n"
    got = tp.parse_sentence(line.rstrip())
    assert got == tp.ReadingSet(1234, (("root", (1.0, 0.0, 0.0, 0.0)), ("3", None)))


def test_the_documented_example_line_parses():
    line = (b"$FPQ,123450,0,0.998750,0.049979,0.000000,0.000000,"
            b"1,1.000000,0.000000,0.000000,0.000000*6A")
    assert tp.parse_sentence(line) == tp.ReadingSet(
        123450, (("0", (0.99875, 0.049979, 0.0, 0.0)), ("1", (1.0, 0.0, 0.0, 0.0))))
    assert tp.parse_sentence(line[:-2] + b"6a").t_ms == 123450   # hex digits in either case


@pytest.mark.parametrize("t_ms, readings, match", [
    (-1, [("a", None)], "t_ms"), (1, [("bad id", None)], "sensor id"),
    (1, [("a", (math.nan, 0, 0, 1))], "finite")])
def test_text_encoding_refuses_bad_input(t_ms, readings, match):
    with pytest.raises(tp.TextProtocolError, match=match):
        tp.encode_line(t_ms, readings)


def _sentence(body: bytes) -> bytes:
    return b"$" + body + b"*%02X" % tp.line_checksum(body)


@pytest.mark.parametrize("line, reason", [
    (b"$FPQ,1,root,1,0,0,0*00", "bad_checksum"),
    (b"$FPQ,1,root,1,0,0,0*G1", "bad_checksum"),
    (b"$FPQ,1,root,1,0,0,0* 1", "bad_checksum"),
    (_sentence(b"FPQ,1,root,1,0,0"), "bad_line"),
    (_sentence(b"FPQ,x,root,1,0,0,0"), "bad_line"),
    (_sentence(b"FPQ,1,root,1,0,zero,0"), "bad_line"),
    (_sentence(b"FPQ,1,ro ot,1,0,0,0"), "bad_line"),
    (_sentence(b"GPQ,1,root,1,0,0,0"), "bad_line"),
])
def test_malformed_sentences_are_refused_with_a_reason(line, reason):
    with pytest.raises(tp.TextProtocolError) as err:
        tp.parse_sentence(line)
    assert err.value.reason == reason


def test_line_decoder_resyncs_and_counts():
    a = tp.encode_line(10, [("root", (1, 0, 0, 0))])
    b = tp.encode_line(20, [("root", (0, 1, 0, 0))])
    c = tp.encode_line(30, [("root", (0, 0, 1, 0))])
    bad = bytearray(tp.encode_line(40, [("root", (0, 0, 0, 1))]))
    bad[6] ^= 1
    stream = (b"boot v1.0\r\n" + a + a + b"xx" + b[:9] + b + bytes(bad) + b"\x00\xff" + c
              + b"z" * (tp.MAX_LINE + 1))
    dec = tp.LineDecoder()
    got = [s.t_ms for i in range(0, len(stream), 7) for s in dec.feed(stream[i:i + 7])]
    assert got == [10, 20, 30]
    assert dec.drops["duplicate"] == 1 and dec.drops["bad_checksum"] == 1
    assert dec.drops["too_long"] == 1
    assert dec.drops["garbage_bytes"] >= len(b"boot v1.0") + 2 + 9 + 2


# --- maps and bundles ------------------------------------------------------------------------

def test_xsens_map_keys_are_bus_ids_or_device_ids():
    assert [xsens_key(k) for k in ("1", "0x0A", "255", "00b41234")] == ["1", "10", "255", "00B41234"]
    for bad in ("256", "-1", "bus1", "00B4123"):
        with pytest.raises(SourceError, match="bus id"):
            xsens_key(bad)
    with pytest.raises(SourceError, match="text-protocol"):
        text_key("a b")


def test_imu_map_from_arguments_and_file(tmp_path):
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"1": "root", "2": "head"}))
    m = ImuMap.from_args(["00B40002=head", "3=larm"], str(path), xsens_key, XSENS_DEFAULT_MAP)
    assert m.names == ("root", "larm", "head")      # IMU_NAMES order
    assert m.name(["00B40002", "2"]) == "head" and m.name(["00B40001", "1"]) == "root"
    assert m.name(["2"]) is None and m.name(["7"]) is None   # --map took head from the file
    assert ImuMap.from_args([], None, text_key, TEXT_DEFAULT_MAP).names == NAMES


@pytest.mark.parametrize("items, match", [
    (["1=hand"], "not an IMU name"), (["1=root", "2=root"], "already mapped"),
    (["1root"], "DEVICE_ID=NAME"), (["=root"], "DEVICE_ID=NAME")])
def test_bad_maps_are_clear_errors(items, match):
    with pytest.raises(SourceError, match=match):
        ImuMap.from_args(items, None, xsens_key, XSENS_DEFAULT_MAP)


def test_bad_map_files_are_clear_errors(tmp_path):
    with pytest.raises(SourceError, match="map-file"):
        ImuMap.from_args([], str(tmp_path / "missing.json"), xsens_key, XSENS_DEFAULT_MAP)
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(SourceError, match="JSON object"):
        ImuMap.from_args([], str(tmp_path / "list.json"), xsens_key, XSENS_DEFAULT_MAP)


def test_bundles_group_by_key_and_emit_incomplete_ones_early():
    asm = BundleAssembler(("root", "larm", "rarm"))
    assert asm.add("root", "q0", 7, 1.0) == [] and asm.add("larm", "q1", 7, 1.1) == []
    assert asm.add("rarm", "q2", 7, 1.2) == [(1.0, {"root": "q0", "larm": "q1", "rarm": "q2"})]
    assert asm.add("root", "a", 8, 2.0) == []
    assert asm.add("larm", "b", 9, 3.0) == [(2.0, {"root": "a"})]   # a new key: 8 is done
    assert asm.add("larm", "c", 9, 3.1) == [(3.0, {"larm": "b"})]   # larm twice: a new sample
    assert asm.flush() == [(3.1, {"larm": "c"})] and asm.flush() == []


def test_unit_quaternion_normalises_near_unit_and_refuses_garbage():
    assert unit_quaternion((1.005, 0, 0, 0)) == (1.0, 0.0, 0.0, 0.0)
    assert unit_quaternion((0, 0, 0, 0)) is None and unit_quaternion((2, 0, 0, 0)) is None
    assert unit_quaternion((math.nan, 0, 0, 1)) is None


# --- the simulated device -----------------------------------------------------------------------

RATE_HZ = 100.0
UNMAPPED_BUS = 7
FORMATS = (xb.FLOAT32, xb.FLOAT32, xb.FLOAT32, xb.FP1632, xb.FLOAT64, xb.FP1220)
_AXES = np.array([[1.0, i + 1.0, 2.0 - i] for i in range(6)])
AXES = _AXES / np.linalg.norm(_AXES, axis=1, keepdims=True)


def device_quat(i: int, c: int) -> np.ndarray:
    """Sensor i's orientation at counter c: its own axis, an angle that encodes c."""
    angle = 0.1 + 0.004 * (c % 500) + 0.2 * i   # never 0: the axis stays defined
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * AXES[i]])


def counter_of(i: int, q) -> tuple[int, float]:
    """(c, axis error) recovered from sensor i's reading."""
    q = np.asarray(q)
    v = np.linalg.norm(q[1:])
    angle = 2.0 * math.atan2(v, q[0])
    return round((angle - 0.1 - 0.2 * i) / 0.004), float(np.linalg.norm(q[1:] / v - AXES[i]))


# Deterministic faults, by counter c (both protocols):
def corrupt_sensor(c):   # the frame/line fails its checksum
    return c % 6 if c % 13 == 3 else None


def cut_sensor(c):       # xsens: a frame cut in half, then the stream goes on
    return (c + 1) % 6 if c % 19 == 7 else None


def failed_sensor(c):    # text: the board reports no reading for this sensor
    return c % 6 if c % 7 == 2 else None


def xsens_tick(c: int) -> bytes:
    out = b""
    if c % 17 == 5:      # garbage with false preambles, one with an impossible length
        out += b"\x00\xfa\x01\x36\xff\x7f\xff noise \xfa\xfa\xff"
    for i in list(range(6)) + [UNMAPPED_BUS - 1]:
        data = xb.encode_mtdata2(packet_counter=c, sample_time_fine=c * 100,
                                 quaternion=device_quat(i % 6, c), fmt=FORMATS[i % 6],
                                 device_id=0x00B40001 + i)
        frame = bytearray(xb.encode_message(i + 1, xb.MID_MTDATA2, data))
        if i == corrupt_sensor(c):
            frame[-1] ^= 0x55
        if i == cut_sensor(c):
            frame = frame[:len(frame) // 2]
        out += bytes(frame)
    return out


def text_tick(c: int) -> bytes:
    readings = [(str(i), None if i == failed_sensor(c) else tuple(device_quat(i, c)))
                for i in range(6)] + [("9", (1.0, 0.0, 0.0, 0.0))]
    line = bytearray(tp.encode_line(c * 10, readings))
    if corrupt_sensor(c) is not None:
        line[8] ^= 1
    if c % 17 == 5:
        line = bytearray(b"\x00\xff garbage \xfa") + line
    if c % 19 == 7:
        line = line[:len(line) // 2] + line     # a cut line, then the whole one
    return bytes(line)


def _open_link(link: Path) -> tuple[int, int]:
    master, slave = os.openpty()
    tty.setraw(slave)        # no echo, no line discipline, before anyone opens it
    os.set_blocking(master, False)
    tmp = link.with_suffix(".tmp")
    os.symlink(os.ttyname(slave), tmp)
    os.replace(tmp, link)
    return master, slave


def _await_goto_measurement(master: int, timeout: float) -> bool:
    dec, deadline = xb.XbusDecoder(), time.monotonic() + timeout
    while time.monotonic() < deadline:
        if select.select([master], [], [], 0.05)[0]:
            try:
                data = os.read(master, 4096)
            except OSError:   # no reader on the other side yet
                time.sleep(0.05)
                continue
            if any(m.mid == xb.MID_GOTO_MEASUREMENT for m in dec.feed(data)):
                return True
    return False


def _stream(master: int, tick, first: int, count: int) -> None:
    t0 = time.monotonic()
    for k in range(count):
        try:
            os.write(master, tick(first + k))
        except BlockingIOError:
            pass   # nobody reading: the device drops its output as a UART would
        time.sleep(max(0.0, t0 + (k + 1) / RATE_HZ - time.monotonic()))


def device_main(argv: list[str]) -> int:
    """Session 1 waits for GoToMeasurement (xsens) or a line on stdin (text),
    session 2 streams at once (a device already measuring); between them the
    device is gone."""
    protocol, link, ticks1, gap, ticks2 = argv[0], Path(argv[1]), int(argv[2]), float(argv[3]), int(argv[4])
    tick = xsens_tick if protocol == "xsens" else text_tick
    first = 0
    for session, count in enumerate((ticks1, ticks2)):
        master, slave = _open_link(link)
        print(f"ready {session}", flush=True)
        if session == 0 and protocol == "xsens":
            if not _await_goto_measurement(master, HANG_BOUND_S):
                print("no GoToMeasurement", flush=True)
                return 1
            print("measuring", flush=True)
        elif session == 0:  # a text board has no command: the test says when to start
            sys.stdin.readline()
        _stream(master, tick, first, count)
        first += count
        link.unlink()
        os.close(master)
        os.close(slave)
        print(f"gone {session}", flush=True)
        if session == 0:
            time.sleep(gap)
    return 0


# --- end to end over pseudo-terminals -------------------------------------------------------------

TICKS1, GAP_S, TICKS2 = 150, 1.5, 200
LATENCY_MS = 8.0


class Lines:
    """A child's stdout lines, read by a thread."""

    def __init__(self, proc):
        self.q: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [self.q.put(line.strip()) for line in proc.stdout],
                         daemon=True).start()

    def wait(self, text: str, timeout: float = HANG_BOUND_S) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if self.q.get(timeout=0.1) == text:
                    return True
            except queue.Empty:
                pass
        return False


def _run_serial_gateway(tmp_path, protocol: str, gateway_args: list[str]):
    import zenoh
    from common.wire import schema
    from common.net.transport import free_port, loopback_args, loopback_config, query_json

    link = tmp_path / "ttyIMU"
    prefix = f"fpser{os.getpid()}{protocol}"
    device = subprocess.Popen([sys.executable, __file__, protocol, str(link), str(TICKS1),
                               str(GAP_S), str(TICKS2)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    lines = Lines(device)
    port = free_port()
    bundles, seen_disconnected, infos = [], False, []
    gateway = None
    log = open(tmp_path / "gateway.log", "w")
    try:
        assert lines.wait("ready 0")
        with zenoh.open(loopback_config(listen=port)) as session:
            session.declare_subscriber(f"{prefix}/imu/body0", lambda s: bundles.append(
                (time.time(), schema.decode_imu(s.payload.to_bytes()))))
            gateway = subprocess.Popen(
                [sys.executable, "-m", "services.gateway", "imu", "--source", protocol,
                 "--port", str(link), "--baud", "921600", "--name", "gw", "--prefix", prefix,
                 "--latency-ms", str(LATENCY_MS),
                 *gateway_args, *loopback_args(connect=[port])],
                cwd=ROOT, stderr=log)
            if protocol == "xsens":
                assert lines.wait("measuring"), "the gateway sent no GoToMeasurement"
            else:
                assert _until(lambda: query_json(session, f"{prefix}/info/gw"))
                device.stdin.write("go\n")
                device.stdin.flush()
            assert lines.wait("gone 0")
            deadline = time.monotonic() + GAP_S
            while time.monotonic() < deadline and not seen_disconnected:
                info = query_json(session, f"{prefix}/info/gw")
                seen_disconnected = info and not info[f"{prefix}/info/gw"]["stats"]["connected"]
            n_before = len(bundles)
            assert lines.wait("ready 1")
            _until(lambda: len(bundles) > n_before + 50)
            infos.append(query_json(session, f"{prefix}/info/gw")[f"{prefix}/info/gw"])
            assert lines.wait("gone 1")
    finally:
        if gateway is not None:
            gateway.terminate()
            gateway.wait(timeout=HANG_BOUND_S)
        device.kill()
        device.wait()
        log.close()
    assert gateway.returncode == 0, (tmp_path / "gateway.log").read_text()
    return bundles, n_before, seen_disconnected, infos[0]


def _until(condition, timeout=HANG_BOUND_S, step=0.05):
    return poll_until(condition, timeout, step)


def _check_bundles(bundles, names, expected_missing):
    """Every reading in a bundle has its sensor's axis and the bundle's counter;
    deliberately damaged readings are never ok.  Returns the counters seen."""
    counters, ok_expected, ok_seen = [], 0, 0
    index = {name: NAMES.index(name) for name in names}
    for t_local, b in bundles:
        assert b.names == names
        # stamped with the gateway's receive time minus the latency, on this host's clock
        assert b.t + LATENCY_MS / 1e3 <= t_local < b.t + 5.0
        got = [counter_of(index[n], q) for n, q, ok in zip(b.names, b.quat, b.ok) if ok]
        assert got, "a bundle without any valid reading"
        cs = {c for c, _ in got}
        assert len(cs) == 1, f"readings of different samples in one bundle: {cs}"
        assert max(err for _, err in got) < 1e-3, "a reading under the wrong name"
        (c,) = cs
        counters.append(c)
        for n, q, ok in zip(b.names, b.quat, b.ok):
            missing = index[n] in expected_missing(c)
            if missing:
                assert not ok, f"counter {c}: damaged reading of {n} reported ok"
            else:
                ok_expected += 1
                ok_seen += bool(ok)
            if ok:
                assert np.abs(q - device_quat(index[n], c)).max() < 1e-5
    assert ok_seen >= 0.95 * ok_expected
    return counters


def _check_session_split(counters, n_before):
    assert n_before >= 50 and len(counters) - n_before >= 30, (n_before, len(counters))
    assert max(counters[:n_before]) < TICKS1 <= min(counters[n_before:])
    assert counters == sorted(counters)


def test_xsens_end_to_end_over_a_pty(tmp_path):
    # root..rarm by bus id, lleg/rleg/head by device id; bus 7 (00B40007) unmapped
    args = ["--map", "1=root", "--map", "2=larm", "--map", "3=rarm",
            "--map", "00B40004=lleg", "--map", "00b40005=rleg", "--map", "00B40006=head"]
    bundles, n_before, seen_disconnected, info = _run_serial_gateway(tmp_path, "xsens", args)
    counters = _check_bundles(bundles, NAMES, lambda c: {corrupt_sensor(c), cut_sensor(c)})
    _check_session_split(counters, n_before)
    assert seen_disconnected
    stats = info["stats"]
    assert stats["connected"] and stats["reconnects"] >= 1
    drops = stats["device"]["drops"]
    assert drops["bad_checksum"] > 0 and drops["garbage_bytes"] > 0 and drops["bad_length"] > 0
    assert stats["device"]["unmapped"].get("00B40007", 0) > 0
    assert stats["device"]["incomplete_bundles"] > 0


def test_text_protocol_end_to_end_over_a_pty(tmp_path):
    args = [arg for i, name in enumerate(NAMES) for arg in ("--map", f"{i}={name}")]
    bundles, n_before, seen_disconnected, info = _run_serial_gateway(tmp_path, "serial", args)
    counters = _check_bundles(bundles, NAMES, lambda c: {failed_sensor(c)})
    _check_session_split(counters, n_before)
    assert not any(corrupt_sensor(c) is not None for c in counters), "a corrupt line was used"
    assert seen_disconnected
    stats = info["stats"]
    assert stats["connected"] and stats["reconnects"] >= 1
    drops = stats["device"]["drops"]
    assert drops["bad_checksum"] > 0 and drops["garbage_bytes"] > 0
    assert stats["device"]["unmapped"].get("9", 0) > 0


if __name__ == "__main__":
    sys.exit(device_main(sys.argv[1:]))
