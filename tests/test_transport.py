"""Transport helpers and the service frame over real zenoh sessions on loopback
(explicit tcp/127.0.0.1 endpoints, multicast scouting off, free ports).

Run as a script, this file is the child process the tests start:
``python tests/test_transport.py {pub|sub|idle} NAME [zenoh options]``.
"""
from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import signal
import sys
import threading
import time

import msgpack
import pytest
import zenoh

from helpers import ScriptChild, imu_message, poll_until, publish_imu, receive_imu
from common.net.service import (LatencyWindow, RateMeter, Service, ServiceStopped, Timings,
                                subscribe)
from common.net.transport import (Keys, TransportError, add_zenoh_args, alive_services,
                                  config_from_args, describe_config, free_port, loopback_args,
                                  loopback_config, open_session, query_json)
from common.wire import schema

HANG_BOUND_S = 5.0   # a bound on a hang, not a performance figure
_prefixes = itertools.count()


def unique_prefix() -> str:
    return f"fpt{os.getpid()}n{next(_prefixes)}"


def parse(argv):
    return add_zenoh_args(argparse.ArgumentParser()).parse_args(argv)


def get(config, key):
    return json.loads(config.get_json(key))


def until(condition, timeout=HANG_BOUND_S, step=0.05):
    return poll_until(condition, timeout, step)


# --- keys ---------------------------------------------------------------------------

def test_keys_cover_the_key_space_with_wildcards():
    k = Keys("lab/fp")
    assert [k.depth("cam0"), k.imu("body"), k.truth("cam0"), k.pose("trk")] == [
        "lab/fp/depth/cam0", "lab/fp/imu/body", "lab/fp/truth/cam0", "lab/fp/pose/trk"]
    assert [k.info("trk"), k.alive("trk"), k.calibrate("trk")] == [
        "lab/fp/info/trk", "lab/fp/alive/trk", "lab/fp/calibrate/trk"]
    assert k.depth("*") == "lab/fp/depth/*" and k.everything() == "lab/fp/**"
    assert Keys().pose("*") == "fusepose/pose/*"
    assert zenoh.KeyExpr(k.depth("*")).includes(k.depth("cam0"))
    assert k.name_of("lab/fp/alive/trk") == "trk"


@pytest.mark.parametrize("prefix", ["", "/fp", "fp/", "a//b", "fp/*", "fp/**", "f$p", "f?p", " fp"])
def test_keys_reject_a_bad_prefix(prefix):
    with pytest.raises(TransportError, match="prefix"):
        Keys(prefix)


@pytest.mark.parametrize("name", ["", "a/b", "a*", "**", "x#", None])
def test_keys_reject_a_bad_name(name):
    with pytest.raises(TransportError, match="name"):
        Keys().depth(name)


def test_a_service_name_may_not_be_a_wildcard():
    with pytest.raises(TransportError, match="service name"):
        Service("test", "*", zenoh.Config())


# --- configuration --------------------------------------------------------------------

def test_config_from_args_applies_every_option():
    args = parse(["--mode", "client", "--connect", "tcp/127.0.0.1:7000",
                  "--connect", "tcp/[::1]:7001", "--listen", "tcp/127.0.0.1:7002",
                  "--no-multicast-scouting", "--cfg", "transport/shared_memory/enabled:false",
                  "--prefix", "lab"])
    config = config_from_args(args)
    assert get(config, "mode") == "client"
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:7000", "tcp/[::1]:7001"]
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:7002"]
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "transport/shared_memory/enabled") is False
    assert get(config, "connect/timeout_ms") == -1   # a client waits for its router
    assert args.prefix == "lab"


def test_defaults_leave_zenoh_defaults():
    args = parse([])
    config = config_from_args(args)
    assert args.prefix == "fusepose"
    assert get(config, "mode") is None and get(config, "connect/timeout_ms") is None
    assert describe_config(config)["multicast_scouting"] is True


def test_config_file_comes_first_and_options_override_it(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{\n  // a router-backed client\n  mode: "client",\n'
                    '  connect: { endpoints: ["tcp/10.0.0.1:7447"], timeout_ms: 250 },\n}\n')
    config = config_from_args(parse(["--config", str(path), "--connect", "tcp/10.0.0.2:7447"]))
    assert get(config, "mode") == "client"
    assert get(config, "connect/endpoints") == ["tcp/10.0.0.2:7447"]
    assert get(config, "connect/timeout_ms") == 250   # set by the file: kept
    config = config_from_args(parse(["--config", str(path), "--mode", "peer",
                                     "--cfg", "connect/timeout_ms:1000"]))
    assert get(config, "mode") == "peer" and get(config, "connect/timeout_ms") == 1000


@pytest.mark.parametrize("argv, match", [
    (["--connect", "127.0.0.1:7447"], "PROTOCOL/ADDRESS"),
    (["--connect", "tcp/localhost"], "HOST:PORT"),
    (["--listen", "tcp/127.0.0.1:99999"], "outside 0..65535"),
    (["--connect", "tcp/"], "PROTOCOL/ADDRESS"),
    (["--cfg", "transport/shared_memory/enabled"], "KEY:VALUE"),
    (["--cfg", ":false"], "KEY:VALUE"),
    (["--cfg", "transport/shared_memory/enabled:maybe"], "shared_memory"),
    (["--cfg", "no/such/key:1"], "unknown key"),
    (["--cfg", "mode:\"sometimes\""], "unknown variant"),
])
def test_bad_options_raise_transport_error(argv, match):
    with pytest.raises(TransportError, match=match):
        config_from_args(parse(argv))


def test_bad_config_files_raise_transport_error(tmp_path):
    with pytest.raises(TransportError, match="not found"):
        config_from_args(parse(["--config", str(tmp_path / "missing.json5")]))
    broken = tmp_path / "broken.json5"
    broken.write_text('{ mode: "cli')
    with pytest.raises(TransportError, match="broken.json5"):
        config_from_args(parse(["--config", str(broken)]))
    unknown = tmp_path / "unknown.json5"
    unknown.write_text("{ no_such_field: 1 }")
    with pytest.raises(TransportError, match="no_such_field"):
        config_from_args(parse(["--config", str(unknown)]))


def test_zenoh_error_text_loses_the_rust_location():
    with pytest.raises(TransportError) as info:
        config_from_args(parse(["--cfg", "no/such/key:1"]))
    assert ".rs:" not in str(info.value)


def test_open_session_errors_are_transport_errors():
    port = free_port()
    with open_session(loopback_config(listen=port)):
        with pytest.raises(TransportError, match="cannot open zenoh session"):
            open_session(loopback_config(listen=port))          # port taken
    no_wait = parse(loopback_args(mode="client", connect=[free_port()])
                    + ["--cfg", "connect/timeout_ms:0"])
    with pytest.raises(TransportError, match="Unable to connect"):
        open_session(config_from_args(no_wait))


def test_a_waiting_client_connects_once_its_router_is_up():
    port = free_port()
    client = loopback_config(mode="client", connect=[port])
    opened = []
    opener = threading.Thread(target=lambda: opened.append(open_session(client)))
    opener.start()
    time.sleep(0.6)                       # at least one failed attempt
    assert not opened
    with open_session(loopback_config(mode="router", listen=port)):
        opener.join(HANG_BOUND_S * 2)
        assert opened and opened[0] is not None
        opened[0].close()
    assert get(client, "connect/timeout_ms") == -1   # the config is left as it was


def test_loopback_config_is_explicit_and_local():
    config = loopback_config(listen=7100, connect=[7101, 7102], shared_memory=False)
    assert describe_config(config) == {
        "mode": "peer", "connect": ["tcp/127.0.0.1:7101", "tcp/127.0.0.1:7102"],
        "listen": ["tcp/127.0.0.1:7100"], "multicast_scouting": False, "shared_memory": False}
    assert "--mode" not in loopback_args(listen=1)


# --- statistics -----------------------------------------------------------------------

class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_rate_meter_counts_a_sliding_window():
    clock = FakeClock()
    meter = RateMeter(window=2.0, clock=clock)
    for _ in range(10):          # 10 Hz for one second: younger than the window
        clock.now += 0.1
        meter.tick()
    assert meter.rate() == pytest.approx(10.0)
    for _ in range(60):          # then 30 Hz for two seconds
        clock.now += 1 / 30
        meter.tick()
    assert meter.rate() == pytest.approx(30.0, abs=0.6)
    clock.now += 5.0             # silence empties the window
    assert meter.rate() == 0.0
    with pytest.raises(ValueError):
        RateMeter(window=0)


def test_latency_window_percentiles_over_the_last_values():
    window = LatencyWindow(size=100)
    assert window.snapshot()["n"] == 0 and window.snapshot()["p99_ms"] is None
    for ms in range(1000, 1100):    # pushed out by the next 100
        window.add(ms / 1e3)
    for ms in range(1, 101):
        window.add(ms / 1e3)
    snap = window.snapshot()
    assert snap["n"] == 100 and snap["max_ms"] == pytest.approx(100.0)
    assert snap["p50_ms"] == pytest.approx(50.5)
    assert snap["p95_ms"] == pytest.approx(95.05) and snap["p99_ms"] == pytest.approx(99.01)


def test_timings_per_stage():
    timings = Timings()
    timings.add("segment", 0.004)
    with timings.stage("fit"):
        time.sleep(0.002)
    snap = timings.snapshot()
    assert set(snap) == {"segment", "fit"}
    assert snap["segment"]["p50_ms"] == pytest.approx(4.0) and snap["fit"]["p50_ms"] >= 2.0


# --- inboxes in one process -------------------------------------------------------------

@pytest.fixture
def service():
    with Service("test", "local", loopback_config(listen=free_port()), unique_prefix(),
                 handle_signals=False) as svc:
        yield svc


def publish(svc, key, seqs, extra=()):
    pub = svc.publisher(key)
    for seq in seqs:
        pub.put(schema.encode(imu_message(seq)))
    for payload in extra:
        pub.put(payload)


def test_capacity_one_keeps_only_the_newest_for_a_slow_consumer(service):
    inbox = service.subscribe(service.keys.imu("*"), capacity=1, decode=schema.decode_imu)
    publish(service, service.keys.imu("body"), range(20))
    assert until(lambda: inbox.stats()["received"] == 20)
    got = inbox.get(timeout=1.0)
    assert got.msg.seq == 19 and got.key == service.keys.imu("body")
    assert inbox.stats()["dropped"] == 19
    assert inbox.get(timeout=0.05) is None


def test_bounded_fifo_keeps_order_drops_oldest_and_counts_rejects(service):
    inbox = service.subscribe(service.keys.imu("*"), capacity=4, decode=schema.decode_imu)
    publish(service, service.keys.imu("body"), range(6), extra=[b"\xc1 not msgpack"])
    assert until(lambda: inbox.stats()["received"] == 7)
    assert [d.msg.seq for d in inbox.drain()] == [3, 4, 5]   # the reject is skipped
    assert inbox.stats()["dropped"] == 3
    messages = service.rejects.snapshot()
    assert messages["accepted"] == 3 and messages["reasons"] == {"not-msgpack": 1}


def test_per_key_inbox_keeps_the_newest_of_each_key_against_a_flood(service):
    inbox = service.subscribe(service.keys.imu("*"), capacity=3, decode=schema.decode_imu,
                              per_key=True)
    body, junk = service.keys.imu("body"), service.keys.imu("junk")
    publish(service, body, range(5))
    publish(service, junk, (), extra=[b"\xc1"] * 50)   # a flood on another key
    assert until(lambda: inbox.stats()["received"] == 55)
    got = inbox.drain()              # the junk slot is decoded, rejected and skipped
    assert [(d.key, d.msg.seq) for d in got] == [(body, 4)]
    assert inbox.stats()["dropped"] == 4 + 49 and service.rejects.snapshot()["rejected"] == 1
    # More keys than slots: the key heard from least recently gives way.
    for name in ("a", "b", "c", "d"):
        publish(service, service.keys.imu(name), [7])
    assert until(lambda: inbox.stats()["received"] == 59)
    assert [d.key.rsplit("/", 1)[1] for d in inbox.drain()] == ["b", "c", "d"]
    assert inbox.stats()["per_key"] is True


def test_raw_inbox_and_a_bare_session():
    with zenoh.open(loopback_config(listen=free_port())) as session:
        inbox = subscribe(session, "fpt/raw", capacity=8)
        session.put("fpt/raw", b"abc")
        got = inbox.get(timeout=HANG_BOUND_S)
    assert got.payload == b"abc" and got.msg is None and got.t_recv <= time.time()
    assert inbox.get() is None   # the closed session closed the inbox: no wait


def test_stop_wakes_a_waiting_consumer(service):
    inbox = service.subscribe(service.keys.depth("*"))
    result = []
    waiter = threading.Thread(target=lambda: result.append(inbox.get()))
    waiter.start()
    time.sleep(0.1)
    service.stop("test")
    waiter.join(HANG_BOUND_S)
    assert not waiter.is_alive() and result == [None]
    assert service.stop_reason == "test" and not service.running and not service.sleep(10)


def test_wait_input_watches_every_inbox(service):
    depth = service.subscribe(service.keys.depth("*"))
    imu = service.subscribe(service.keys.imu("*"), capacity=16)
    assert service.wait_input(timeout=0.05) is False
    publish(service, service.keys.imu("body"), [1])
    assert service.wait_input(timeout=HANG_BOUND_S) is True
    assert len(imu) == 1 and len(depth) == 0


def test_info_reply_includes_the_service_figures(service):
    service._info_fn = lambda: {"frames": 3, "timings": Timings().snapshot()}
    service.subscribe(service.keys.imu("*"))
    info = query_json(service.session, service.keys.info("*"))[service.info_key]
    assert info["kind"] == "test" and info["name"] == "local" and info["stats"]["frames"] == 3
    assert info["inputs"][service.keys.imu("*")]["received"] == 0
    assert info["zenoh"]["mode"] == "peer" and info["version"]
    assert alive_services(service.session, service.keys) == {"local"}


def test_a_failing_info_fn_gives_an_error_reply(service):
    service._info_fn = lambda: 1 / 0
    with pytest.raises(TransportError, match="ZeroDivisionError"):
        query_json(service.session, service.info_key)


def test_serve_json_answers_on_its_key(service):
    calls = []
    key = service.keys.calibrate("local")
    service.serve_json(key, lambda q: calls.append(str(q.parameters)) or {"ok": True})
    assert query_json(service.session, key + "?now") == {key: {"ok": True}}
    assert calls == ["now"]


def test_using_a_service_outside_with_is_a_clear_error():
    with pytest.raises(TransportError, match="inside 'with'"):
        Service("test", "x", zenoh.Config()).subscribe("fpt/x")


# --- real processes -----------------------------------------------------------------------

def Child(role: str, name: str, prefix: str, zenoh_argv: list[str]) -> ScriptChild:
    """A child process of this file in ``role`` (see the ``__main__`` part at the end)."""
    return ScriptChild(__file__, role, name, "--prefix", prefix, *zenoh_argv,
                       bound=HANG_BOUND_S * 2)


class Tokens:
    """Liveliness events of ``{prefix}/alive/*`` seen by ``session``: (name, PUT|DELETE)."""

    def __init__(self, session, keys):
        self._sub = session.liveliness().declare_subscriber(
            keys.alive("*"), zenoh.handlers.FifoChannel(64), history=True)
        self.events: list[tuple[str, str]] = []

    def seen(self, *events) -> bool:
        while (sample := self._sub.try_recv()) is not None:
            kind = "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"
            self.events.append((str(sample.key_expr).rsplit("/", 1)[-1], kind))
        return all(e in self.events for e in events)


def _topology(kind):
    """zenoh options of the test's session, the publisher and the subscriber."""
    ports = [free_port() for _ in range(2)]
    if kind == "router":
        return (loopback_args(mode="router", listen=ports[0]),
                loopback_args(mode="client", connect=[ports[0]]),
                loopback_args(mode="client", connect=[ports[0]]))
    return (loopback_args(listen=ports[0], shared_memory=False),
            loopback_args(listen=ports[1], connect=[ports[0]], shared_memory=False),
            loopback_args(connect=[ports[0], ports[1]], shared_memory=False))


@pytest.mark.parametrize("kind, stop_pub, stop_sub", [
    ("peer", signal.SIGINT, signal.SIGTERM),
    ("router", signal.SIGKILL, signal.SIGINT),
], ids=["peer-mesh", "clients-via-router"])
def test_two_processes_exchange_messages(kind, stop_pub, stop_sub):
    prefix = unique_prefix()
    keys = Keys(prefix)
    mine, pub_argv, sub_argv = _topology(kind)
    children = [Child("pub", "pub0", prefix, pub_argv), Child("sub", "sub0", prefix, sub_argv)]
    pub, sub = children
    try:
        if kind == "router":   # clients started first wait for their router
            assert all(c.wait_line("waiting for a zenoh router") for c in children)
        with zenoh.open(config_from_args(parse(mine))) as session:
            tokens = Tokens(session, keys)
            assert until(lambda: tokens.seen(("pub0", "PUT"), ("sub0", "PUT")), timeout=15), \
                f"no liveliness tokens; stderr: {pub.stderr} {sub.stderr}"

            def sub_info():
                return query_json(session, keys.info("sub0")).get(keys.info("sub0"), {})
            assert until(lambda: sub_info().get("stats", {}).get("got", 0) >= 20)
            session.put(keys.imu("bogus"), msgpack.packb([1, 2, 3]))
            info = until(lambda: (i := sub_info()) and i["messages"]["rejected"] == 1 and i)
            assert info["kind"] == "test-sub" and info["name"] == "sub0"
            assert info["messages"]["reasons"] == {"not-a-map": 1}
            assert info["messages"]["keys"][keys.imu("pub0")]["accepted"] >= 20
            assert info["inputs"][keys.imu("*")]["received"] >= 21
            assert info["config"] == {"role": "sub"}
            assert info["zenoh"]["mode"] == ("client" if kind == "router" else "peer")

            code, out = sub.stop(stop_sub)
            assert code == 0, sub.stderr
            summary = json.loads(out)
            assert summary["got"] >= 20 and summary["in_order"]
            assert until(lambda: tokens.seen(("sub0", "DELETE")))

            code, _ = pub.stop(stop_pub)
            assert code == (-signal.SIGKILL if stop_pub == signal.SIGKILL else 0), pub.stderr
            assert until(lambda: tokens.seen(("pub0", "DELETE")))
            assert alive_services(session, keys) == set()
    finally:
        for child in children:
            child.kill()


def test_a_client_waiting_for_its_router_stops_on_sigterm():
    child = Child("idle", "waiter", unique_prefix(),
                  loopback_args(mode="client", connect=[free_port()]))
    try:
        assert child.wait_line("waiting for a zenoh router"), child.stderr
        time.sleep(0.3)   # inside the connection attempts
        code, _ = child.stop(signal.SIGTERM)
        assert code == 0, child.stderr
    finally:
        child.kill()


# --- the child processes ----------------------------------------------------------------

def child_main(argv) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    parser = add_zenoh_args(argparse.ArgumentParser())
    parser.add_argument("role", choices=("pub", "sub", "idle"))
    parser.add_argument("name")
    args = parser.parse_args(argv)
    counts = {"got": 0, "in_order": True}
    try:
        with Service(f"test-{args.role}", args.name, config_from_args(args), args.prefix,
                     info_fn=lambda: dict(counts), summary={"role": args.role}) as svc:
            if args.role == "pub":
                result = publish_imu(svc, 0.005)
            elif args.role == "sub":
                result = receive_imu(svc, counts)
            else:
                while svc.sleep(1.0):
                    pass
                result = {}
    except ServiceStopped:
        return 0
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(child_main(sys.argv[1:]))
