"""The SlimeVR source: the protocol codec against hand-built datagrams, the server's
side against fake trackers over real UDP sockets on loopback, and the gateway
process publishing their bundles over zenoh."""
from __future__ import annotations

import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common import quat
from common.sensors import IMU_NAMES
from common.sources import SourceError
from common.sources import slimevr as proto
from common.sources.slimevr_imu import SILENT_S, SlimeVrImu, parse_assign
from common.wire import schema
from helpers import poll_until
from slimevr_fake import (FakeTracker, handshake_body, header, rotation_body,
                          sensor_info_body)

ROOT = Path(__file__).resolve().parent.parent
HANG_BOUND_S = 30.0
# One tracker per IMU, announcing the body position the IMU name stands for.
BODY = {"head": 1, "root": 6, "lleg": 9, "rleg": 10, "larm": 13, "rarm": 14}


def mac(k: int) -> bytes:
    return bytes([0x3C, 0x71, 0xBF, 0x00, 0x00, k])


def mac_text(k: int) -> str:
    return ":".join(f"{b:02X}" for b in mac(k))


def reading(name: str, k: int) -> np.ndarray:
    """A distinct unit quaternion per IMU and sample."""
    return quat.from_axis_angle([0.3, 0.2, 1.0], 0.01 * k + IMU_NAMES.index(name))


# --- the codec ---------------------------------------------------------------------------

def test_a_handshake_parses_field_by_field():
    kind, number, (hello,) = proto.parse(header(3, 0) + handshake_body(mac(7), b"0.6.1", 21))
    assert (kind, number) == (3, 0)
    assert (hello.board, hello.imu, hello.mcu, hello.protocol) == (4, 11, 2, 21)
    assert hello.firmware == "0.6.1" and hello.mac == "3C:71:BF:00:00:07"
    # an old tracker's shorter handshake: what is there
    _, _, (short,) = proto.parse(header(3, 0) + struct.pack(">ii", 1, 2))
    assert (short.board, short.imu, short.mcu, short.mac) == (1, 2, None, None)


def test_rotation_sensor_info_battery_ping_and_bundles():
    q = quat.from_axis_angle([0, 0, 1], 0.5)
    _, _, (rot,) = proto.parse(header(17, 5) + rotation_body(2, q))
    assert rot.sensor == 2 and rot.data_type == 1 and rot.accuracy == 3
    np.testing.assert_allclose(rot.quat, q, atol=1e-7)          # x y z w on the wire
    _, _, (info,) = proto.parse(header(15, 6) + sensor_info_body(1, 13))
    assert (info.sensor, info.status, info.position) == (1, 1, 13)
    _, _, (old,) = proto.parse(header(15, 6) + struct.pack(">BB", 0, 1))
    assert old.position is None
    _, _, (b2,) = proto.parse(header(12, 7) + struct.pack(">ff", 3.9, 0.8))
    _, _, (b1,) = proto.parse(header(12, 7) + struct.pack(">f", 0.5))
    assert b2.voltage == pytest.approx(3.9) and b2.level == pytest.approx(0.8)
    assert b1.voltage is None and b1.level == 0.5
    assert proto.parse(header(10, 8) + struct.pack(">i", 42))[2] == [proto.Ping(42)]
    assert proto.parse(header(20, 9) + b"\0\0\0\0\0")[2] == [proto.Other(20)]
    bodies = [rotation_body(s, q) for s in (0, 1)]
    full = b"".join(struct.pack(">hi", 4 + len(b), 17) + b for b in bodies)
    compact = b"".join(struct.pack(">BB", 1 + len(b), 17) + b for b in bodies)
    for kind, body in ((100, full), (101, compact)):
        _, _, packets = proto.parse(header(kind, 10) + body)
        assert [p.sensor for p in packets] == [0, 1]


@pytest.mark.parametrize("datagram", [
    b"", b"\0\0\0\x11" + b"\0" * 7,                              # shorter than a header
    header(17, 1) + rotation_body(0, quat.IDENTITY)[:-3],         # rotation cut off
    header(100, 1) + struct.pack(">hi", 40, 17) + b"\0" * 10,     # bundle packet overruns
    header(101, 1) + b"\x05",                                      # compact length, no data
    header(10, 1) + b"\0\0",                                       # ping id cut off
])
def test_cut_off_datagrams_are_protocol_errors(datagram):
    with pytest.raises(proto.ProtocolError):
        proto.parse(datagram)


def test_what_the_server_sends_has_the_protocols_layout():
    reply = proto.HANDSHAKE_REPLY
    assert reply[0] == 3 and reply[1:13] == b"Hey OVR =D 5" and len(reply) == 64
    assert proto.heartbeat() == struct.pack(">iq", 1, 0)
    assert proto.ping(77) == struct.pack(">iqi", 10, 0, 77)
    assert proto.sensor_info_ack(2, 1) == struct.pack(">iBB", 15, 2, 1)


def test_assign_keys_are_positions_macs_or_mac_sensors():
    got = parse_assign(["waist=root", "5=root", f"{mac_text(1)}=larm", f"{mac_text(2)}/1=rarm"])
    assert got == {"5": "root", mac_text(1).lower(): "larm", f"{mac_text(2).lower()}/1": "rarm"}
    for bad in ("hip", "hip=arm", "elbow=larm", "zz:zz=head"):
        with pytest.raises(SourceError):
            parse_assign([bad])


# --- the server's side, over real sockets --------------------------------------------------

class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


@pytest.fixture()
def server():
    clock = Clock()
    src = SlimeVrImu(host="127.0.0.1", port=0, clock=clock)
    src.open()
    yield src, clock
    src.close()


def read_for(src, s: float = 0.1) -> list:
    out, end = [], time.monotonic() + s
    while time.monotonic() < end:
        out += [schema.decode_imu(o.payload) for o in src.read(lambda _: True)]
    return out


def connect(src, trackers) -> None:
    for t in trackers:
        t.hello()
    read_for(src)
    for t in trackers:
        got = t.pump()
        assert any(d.startswith(b"\x03Hey OVR =D 5") for d in got), "no handshake reply"
        acks = [d for d in got if d[:4] == struct.pack(">i", 15)]
        assert acks == [proto.sensor_info_ack(s, 1) for s in t.positions]


def test_six_trackers_make_full_bundles_of_what_they_sent(server):
    src, clock = server
    trackers = [FakeTracker(("127.0.0.1", src.port), mac(k), {0: BODY[n]})
                for k, n in enumerate(IMU_NAMES)]
    try:
        connect(src, trackers)
        bundles = []
        for k in range(20):
            clock.t += 0.01
            for t, name in zip(trackers, IMU_NAMES):
                t.rotate({0: reading(name, k)})
            bundles += read_for(src, 0.03)
        full = [b for b in bundles if b.ok.all()]
        assert len(full) >= 15
        for b in full:                 # every reading under its own name, as sent
            ks = {name: round((np.arccos(min(1.0, abs(reading(name, 0) @ q))) * 2) / 0.01)
                  for name, q in zip(b.names, b.quat)}
            for name, q in zip(b.names, b.quat):
                np.testing.assert_allclose(abs(q @ reading(name, ks[name])), 1.0, atol=1e-6)
        stats = src.stats()
        assert {t["tracker"] for t in stats["trackers"]} == {mac_text(k) for k in range(6)}
        assert stats["silent"] == [] and stats["drops"] == {}
    finally:
        for t in trackers:
            t.close()


def test_ordering_garbage_bundles_silence_and_a_return(server):
    src, clock = server
    body = FakeTracker(("127.0.0.1", src.port), mac(1), {0: BODY["root"], 1: BODY["larm"]})
    leg = FakeTracker(("127.0.0.1", src.port), mac(2), {0: BODY["lleg"]})
    stranger = FakeTracker(("127.0.0.1", src.port), mac(3), {0: BODY["head"]})
    try:
        connect(src, [body, leg])
        for k, kind in enumerate(("full", "compact", None)):
            clock.t += 0.01
            body.rotate({0: reading("root", k), 1: reading("larm", k)}, bundle=kind)
            leg.rotate({0: reading("lleg", k)})
            read_for(src, 0.03)
        assert src.stats()["readings"] == 9
        body.send(17, rotation_body(0, reading("root", 9)), number=2)     # stale number
        body.raw(b"\x00\x01")                                           # garbage
        body.raw(header(17, 99) + b"\x00")                              # truncated
        body.send(17, rotation_body(0, (np.nan, 0, 0, 1)))             # NaN quaternion
        stranger.send(17, rotation_body(0, reading("head", 0)))         # no handshake
        read_for(src, 0.05)
        drops = src.stats()["drops"]
        assert drops == {"out_of_order": 1, "malformed": 2, "bad_quaternion": 1,
                         "no_handshake": 1}
        # the leg goes quiet for longer than SILENT_S: named, and not ok
        clock.t += SILENT_S + 0.1
        body.rotate({0: reading("root", 20), 1: reading("larm", 20)})
        body.rotate({0: reading("root", 21), 1: reading("larm", 21)})
        got = read_for(src, 0.05)
        assert got and not got[-1].ok[IMU_NAMES.index("lleg")]
        assert got[-1].ok[IMU_NAMES.index("root")] and got[-1].ok[IMU_NAMES.index("larm")]
        assert src.stats()["silent"] == [mac_text(2)]
        # ... and comes back, numbers going on
        clock.t += 0.01
        leg.rotate({0: reading("lleg", 30)})
        body.rotate({0: reading("root", 30), 1: reading("larm", 30)})
        leg.rotate({0: reading("lleg", 31)})
        got = read_for(src, 0.05)
        assert got[-1].ok[IMU_NAMES.index("lleg")] and src.stats()["silent"] == []
    finally:
        for t in (body, leg, stranger):
            t.close()


def test_keepalive_heartbeats_and_pings_give_the_round_trip(server):
    src, clock = server
    t = FakeTracker(("127.0.0.1", src.port), mac(5), {0: BODY["head"]})
    try:
        connect(src, [t])
        for _ in range(3):
            clock.t += 0.6
            read_for(src, 0.03)
            got = t.pump()
            kinds = [struct.unpack_from(">i", d)[0] for d in got if len(d) >= 12]
            assert 1 in kinds and 10 in kinds     # heartbeat and ping, every 0.5 s
            read_for(src, 0.03)                   # the echo comes back
        (info,) = src.stats()["trackers"]
        assert info["rtt_ms"] is not None and info["rtt_ms"] >= 0.0
    finally:
        t.close()


def test_assign_overrides_the_announced_position(server):
    src, clock = server
    src.assign = parse_assign(["waist=root", f"{mac_text(4)}/1=rarm"])
    t = FakeTracker(("127.0.0.1", src.port), mac(4), {0: proto.POSITIONS["waist"], 1: None})
    try:
        connect(src, [t])
        for k in range(2):
            clock.t += 0.01
            t.rotate({0: reading("root", k), 1: reading("rarm", k)})
        (b,) = read_for(src, 0.05)
        assert list(np.array(b.names)[b.ok]) == ["root", "rarm"]
    finally:
        t.close()


# --- the gateway process --------------------------------------------------------------------

def test_the_gateway_publishes_the_trackers_bundles_and_names_a_silent_one(tmp_path):
    import zenoh
    from common.net.transport import free_port, loopback_args, loopback_config, query_json

    udp, port = free_port(), free_port()
    prefix = f"fpslime{os.getpid()}"
    bundles = []
    log = open(tmp_path / "gateway.log", "w")
    trackers = [FakeTracker(("127.0.0.1", udp), mac(k), {0: BODY[n]})
                for k, n in enumerate(IMU_NAMES)]
    gateway = None
    try:
        with zenoh.open(loopback_config(listen=port)) as session:
            session.declare_subscriber(f"{prefix}/imu/body0", lambda s: bundles.append(
                schema.decode_imu(s.payload.to_bytes())))
            gateway = subprocess.Popen(
                [sys.executable, "-m", "services.gateway", "imu", "--source", "slimevr",
                 "--udp-host", "127.0.0.1", "--udp-port", str(udp), "--name", "gw",
                 "--prefix", prefix, *loopback_args(connect=[port])], cwd=ROOT, stderr=log)
            info_key = f"{prefix}/info/gw"
            assert poll_until(lambda: query_json(session, info_key), HANG_BOUND_S)

            def stream(k0: int, n: int, who) -> None:
                for k in range(k0, k0 + n):
                    for t in who:
                        t.pump()
                        t.rotate({0: reading(IMU_NAMES[trackers.index(t)], k)})
                    time.sleep(0.01)

            for t in trackers:
                t.hello()
            time.sleep(0.2)
            stream(0, 100, trackers)
            assert poll_until(lambda: sum(b.ok.all() for b in bundles) >= 50, HANG_BOUND_S)
            stream(100, 150, trackers[:-1])                  # the head's tracker goes quiet
            stats = query_json(session, info_key)[info_key]["stats"]["device"]
            assert stats["silent"] == [mac_text(5)], stats
            assert bundles[-1].ok.tolist() == [n != "head" for n in IMU_NAMES]
    finally:
        if gateway is not None:
            gateway.terminate()
            gateway.wait(timeout=HANG_BOUND_S)
        for t in trackers:
            t.close()
        log.close()
    assert gateway.returncode == 0, (tmp_path / "gateway.log").read_text()


# --- end to end: fake SlimeVR trackers drive the tracker ---------------------------------------

def test_six_fake_trackers_drive_the_tracker_through_the_gateway(tmp_path):
    """The synthetic IMU gateway's readings (on a prefix of their own) are sent by six
    fake SlimeVR trackers to the SlimeVR gateway, whose bundles the tracker pairs with
    the synthetic depth gateway's frames of the same clip and time."""
    import queue

    import zenoh
    from common import config
    from common.net.transport import free_port, loopback_args, loopback_config, query_json
    from common.tracker.database import PoseDatabase
    from stack import STACK_DB_CLIPS, Processes

    port, udp, pid = free_port(), free_port(), os.getpid()
    main, src = f"fpsv{pid}", f"fpsvsrc{pid}"
    client = loopback_args(connect=[port], mode="client", shared_memory=False)
    db = tmp_path / "db.npz"
    PoseDatabase.build(config.data_dir(), clips=STACK_DB_CLIPS, progress=False).save(db)
    procs = Processes(tmp_path, ["--prefix", main, *client])
    trackers = [FakeTracker(("127.0.0.1", udp), mac(k), {0: BODY[n]})
                for k, n in enumerate(IMU_NAMES)]
    readings: queue.Queue = queue.Queue()
    sent = {n: [] for n in IMU_NAMES}
    published, poses = [], []
    try:
        procs.start("router", "router", net=["--prefix", main, *loopback_args(
            listen=port, shared_memory=False)])
        procs.start("tracker", "tracker", "--id", "trk", "--db", str(db), "--actor-clip",
                    "cmu_mb/05/05_02.bvh.gz")
        procs.start("slimevr", "gateway", "imu", "--source", "slimevr", "--udp-host",
                    "127.0.0.1", "--udp-port", str(udp), "--name", "gws")
        procs.start("depth", "gateway", "depth", "--source", "synthetic", "--name", "gwd")
        procs.start("imu-src", "gateway", "imu", "--source", "synthetic", "--name", "gwi",
                    net=["--prefix", src, *client])
        with zenoh.open(loopback_config(connect=[port], mode="client",
                                        shared_memory=False)) as session:
            session.declare_subscriber(f"{src}/imu/body0", lambda s: readings.put(
                schema.decode_imu(s.payload.to_bytes())))
            session.declare_subscriber(f"{main}/imu/body0", lambda s: published.append(
                schema.decode_imu(s.payload.to_bytes())))
            session.declare_subscriber(f"{main}/pose/trk", lambda s: poses.append(
                schema.decode_pose(s.payload.to_bytes())))
            for t in trackers:
                t.hello()

            def relay(seconds: float) -> None:
                """Each synthetic reading sent by its sensor's fake tracker; a tracker the
                server has not answered yet says hello again first, as the firmware
                repeats its handshake until the server replies."""
                for t in trackers:
                    t.pump()
                    if not t.received:
                        t.hello()
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    try:
                        bundle = readings.get(timeout=0.05)
                    except queue.Empty:
                        continue
                    for t, name, q in zip(trackers, bundle.names, bundle.quat):
                        t.pump()
                        t.rotate({0: q})
                        sent[name].append(q)

            tracking = lambda: sum(p.state == "tracking" for p in poses) >= 30  # noqa: E731
            relay_until = time.monotonic() + HANG_BOUND_S * 2
            while not tracking() and time.monotonic() < relay_until:
                relay(0.5)
            assert tracking(), (f"{sum(map(len, sent.values()))} readings relayed, "
                                f"{len(published)} bundles, {len(poses)} poses; gateway "
                                f"{query_json(session, f'{main}/info/gws')}\n"
                                f"{procs.logs_text()}")
            n0, t0 = len(poses), time.monotonic()
            relay(3.0)
            rate = (len(poses) - n0) / (time.monotonic() - t0)
            window = poses[n0:]
            depth_rate = query_json(session, f"{main}/info/gwd")[f"{main}/info/gwd"]["stats"][
                "rate_hz"]["depth"]
            stats = query_json(session, f"{main}/info/trk")[f"{main}/info/trk"]["stats"]
    finally:
        procs.stop_all()
        for t in trackers:
            t.close()
    # The pose rate is the machine's (seven processes on two cores here; frames the
    # tracker has no time for are dropped, newest wins): printed, not asserted.
    print(f"\n[slimevr] {rate:.1f} poses/s at {depth_rate:.1f} depth frames/s, "
          f"{len(published)} bundles")
    assert window and stats["pipeline_errors"] == 0 and stats["rejected"] == 0
    states = [p.state for p in window]
    assert states.count("tracking") >= 0.9 * len(states)
    assert any(p.lookup == "inertial" for p in window)      # the IMUs are in use
    # What the gateway published is what the trackers sent, in the order sent: so the
    # rotation between successive samples of a sensor is the one the trackers made.
    for k, name in enumerate(IMU_NAMES):
        mine = np.array(sent[name])
        seen = [b.quat[k] for b in published if b.ok[k]]
        assert len(seen) > 100
        at = [int(np.argmax(np.abs(mine @ q))) for q in seen]
        assert all(abs(mine[i] @ q) > 1 - 1e-6 for i, q in zip(at, seen))
        assert at == sorted(at)
        for (i, a), (j, b) in zip(zip(at, seen), zip(at[1:], seen[1:])):
            assert angle(a, b) == pytest.approx(angle(mine[i], mine[j]), abs=1e-5)


def angle(a, b) -> float:
    """The rotation angle (rad) from unit quaternion a to b, exact for small angles."""
    d = quat.mul(quat.conj(np.asarray(a, np.float64)), np.asarray(b, np.float64))
    return 2.0 * float(np.arctan2(np.linalg.norm(d[1:]), abs(d[0])))
