"""``fusepose router`` with real processes on loopback: clients that know only
the router (deploy/zenoh/client.json5, explicit tcp/127.0.0.1 endpoint,
multicast off) exchange messages through it.

Run as a script, this file is the child process the tests start:
``python tests/test_router.py {router|pub|sub} [NAME] [options]``.
"""
from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from helpers import ScriptChild, poll_until, publish_imu, receive_imu
from common.net.service import Service, ServiceStopped
from common.net.transport import (Keys, TransportError, add_zenoh_args, alive_services,
                                  config_from_args, free_port, open_session, query_json)
from services import router

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"
ROUTER_CONFIG = DEPLOY / "router.json5"
CLIENT_CONFIG = DEPLOY / "client.json5"
HANG_BOUND_S = 10.0   # a bound on a hang, not a performance figure
MILESTONE = 20        # a subscriber logs when it has this many messages
_prefixes = itertools.count()


def unique_prefix() -> str:
    return f"fpr{os.getpid()}n{next(_prefixes)}"


def until(condition, timeout=HANG_BOUND_S, step=0.05):
    return poll_until(condition, timeout, step)


def router_argv(port: int, prefix: str) -> list[str]:
    return ["--config", str(ROUTER_CONFIG), "--listen", f"tcp/127.0.0.1:{port}",
            "--prefix", prefix]


def client_argv(port: int, prefix: str) -> list[str]:
    return ["--config", str(CLIENT_CONFIG), "--connect", f"tcp/127.0.0.1:{port}",
            "--prefix", prefix]


def parse_router(argv: list[str]) -> argparse.Namespace:
    """``argv`` parsed as ``fusepose router`` parses it."""
    parser = argparse.ArgumentParser(prog="fusepose")
    router.add_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(["router", *argv])


def Child(*argv: str, launcher: tuple[str, ...] = ()) -> ScriptChild:
    """A child process of this file (see the ``__main__`` part at the end)."""
    return ScriptChild(__file__, *argv, bound=HANG_BOUND_S, launcher=launcher)


def stats_of(session, keys: Keys, name: str) -> dict:
    """The ``stats`` of service ``name``'s info reply ({} while it does not answer)."""
    try:
        return query_json(session, keys.info(name), timeout=1.0).get(keys.info(name), {}).get(
            "stats", {})
    except TransportError:
        return {}


# --- configuration, in this process -------------------------------------------------

def test_router_listens_on_7447_of_every_interface_by_default():
    config = router.router_config(parse_router([]))
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]


def test_listen_option_and_config_file_choose_the_endpoints():
    config = router.router_config(parse_router(["--listen", "tcp/127.0.0.1:7600"]))
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7600"]
    config = router.router_config(parse_router(["--config", str(ROUTER_CONFIG)]))
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize("argv", [["--mode", "client"], ["--mode", "peer"],
                                  ["--config", str(CLIENT_CONFIG)],
                                  ["--cfg", 'mode:"peer"']])
def test_a_router_in_another_mode_is_refused(argv, capsys):
    with pytest.raises(TransportError, match="router mode"):
        router.router_config(parse_router(argv))
    assert router.main(parse_router(argv)) == 2
    assert "fusepose router: " in capsys.readouterr().err


def test_a_taken_port_exits_with_status_2(capsys):
    port = free_port()
    with zenoh.open(config_from_args(parse_router(router_argv(port, "fpr")))):
        assert router.main(parse_router(router_argv(port, "fpr"))) == 2
    assert "cannot open zenoh session" in capsys.readouterr().err


# --- real processes ---------------------------------------------------------------------

def test_clients_exchange_messages_only_through_the_router():
    port, prefix = free_port(), unique_prefix()
    keys = Keys(prefix)
    clients = [Child("pub", "pub0", *client_argv(port, prefix)),
               Child("sub", "sub0", *client_argv(port, prefix))]
    pub, sub = clients
    routers = []
    try:
        # Started before the router, the clients wait for it.
        assert all(c.wait_line("waiting for a zenoh router") for c in clients), \
            [c.stderr for c in clients]
        routers.append(Child("router", *router_argv(port, prefix)))
        assert routers[0].wait_line("router router up"), routers[0].stderr
        args = add_zenoh_args(argparse.ArgumentParser()).parse_args(client_argv(port, prefix))
        with open_session(config_from_args(args)) as session:
            assert until(lambda: alive_services(session, keys) == {"router", "pub0", "sub0"}), \
                [c.stderr for c in clients]
            assert until(lambda: stats_of(session, keys, "sub0").get("got", 0) >= 20)

            info = query_json(session, keys.info("router"))[keys.info("router")]
            assert info["kind"] == "router" and info["name"] == "router"
            assert info["zenoh"]["mode"] == "router"
            assert info["zenoh"]["listen"] == [f"tcp/127.0.0.1:{port}"]
            assert info["zenoh"]["multicast_scouting"] is False
            whatami = sorted(s["whatami"] for s in info["stats"]["sessions"])
            assert whatami == ["client"] * 3 and info["stats"]["connected"] == 3
            # The clients listen nowhere: the router is their only way to each other.
            pub_info = query_json(session, keys.info("pub0"))[keys.info("pub0")]
            assert pub_info["zenoh"]["mode"] == "client" and pub_info["zenoh"]["listen"] == []

            before = stats_of(session, keys, "sub0")["got"]
            code, _ = routers[0].stop(signal.SIGTERM)
            assert code == 0, routers[0].stderr
            assert any("router router down" in line for line in routers[0].stderr)
            assert pub.proc.poll() is None and sub.proc.poll() is None

            # A restarted router on the same port: the clients reconnect by themselves.
            routers.append(Child("router", *router_argv(port, prefix)))
            assert until(lambda: stats_of(session, keys, "sub0").get("got", 0) >= before + 20,
                         timeout=HANG_BOUND_S * 2), routers[1].stderr

        code, out = sub.stop(signal.SIGTERM)
        assert code == 0, sub.stderr
        summary = json.loads(out)
        assert summary["got"] >= 40 and summary["in_order"]
        assert pub.stop(signal.SIGTERM)[0] == 0, pub.stderr
        assert routers[1].stop(signal.SIGINT)[0] == 0, routers[1].stderr
    finally:
        for child in clients + routers:
            child.kill()


def doc_scripts() -> dict[str, str]:
    """The Python scripts of docs/operations.md, by the file name on their first line."""
    text = (Path(__file__).resolve().parent.parent / "docs" / "operations.md").read_text()
    return {m[1]: m[2] for m in re.finditer(r"```python\n# (\S+\.py):[^\n]*\n(.*?)```", text,
                                           re.S)}


def test_the_documented_status_scripts_work(tmp_path):
    scripts = doc_scripts()
    assert sorted(scripts) == ["alive.py", "info.py"]
    port, prefix = free_port(), unique_prefix()
    routed = Child("router", *router_argv(port, prefix))
    try:
        assert routed.wait_line("router router up"), routed.stderr
        out = {}
        for name, code in scripts.items():
            (tmp_path / name).write_text(code)
            done = subprocess.run([sys.executable, str(tmp_path / name),
                                   *client_argv(port, prefix)],
                                  capture_output=True, text=True, timeout=HANG_BOUND_S * 3)
            assert done.returncode == 0, done.stderr
            out[name] = done.stdout
        assert out["alive.py"].split() == ["router"]
        info = json.loads(out["info.py"])[Keys(prefix).info("router")]
        assert info["kind"] == "router" and info["stats"]["connected"] == 1
        assert routed.stop(signal.SIGTERM)[0] == 0
    finally:
        routed.kill()


# --- the child processes ----------------------------------------------------------------

def _milestone(svc: Service):
    def log(counts: dict) -> None:
        if counts["got"] == MILESTONE:
            logging.info("%s got %d messages", svc.name, MILESTONE)
    return log


def client_main(argv: list[str]) -> int:
    """A publisher or subscriber service; prints a JSON summary on exit."""
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    parser = add_zenoh_args(argparse.ArgumentParser())
    parser.add_argument("role", choices=("pub", "sub"))
    parser.add_argument("name")
    args = parser.parse_args(argv)
    counts = {"got": 0, "in_order": True}
    try:
        with Service(f"test-{args.role}", args.name, config_from_args(args), args.prefix,
                     info_fn=lambda: dict(counts)) as svc:
            result = publish_imu(svc, 0.01, names=("root",)) if args.role == "pub" \
                else receive_imu(svc, counts, _milestone(svc))
    except ServiceStopped:
        return 0
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["router"]:   # exactly as the CLI runs it
        sys.exit(router.main(parse_router(sys.argv[2:])))
    sys.exit(client_main(sys.argv[1:]))
