"""The secured profile (deploy/zenoh/secure-*.json5, deploy/tls/make-certs.sh)
across network namespaces (tests/netns.py):

    sensor host  ── both synthetic gateways ─┐
    tracker host ── the tracker ─────────────┤ router host: fusepose router,
    client host  ── probe (PoseClient) ──────┤ mutual TLS only
    stranger host ── strangers ──────────────┘

Certificates are made at test time by the shipped script into a temporary
folder; every credentialed process uses the shipped config with its host's
folder.  Strangers sit on their own host with network access to the router;
each is a peer that keeps trying to connect while it publishes fake depth
frames on ``{prefix}/depth/x`` and subscribes ``{prefix}/pose/*``:

* ``plain``: plain tcp to the router's port;
* ``no-cert``: TLS, trusting the deployment's CA, but without a certificate;
* ``rogue``: TLS with a certificate named ``client`` (the client host's
  name) signed by another CA.

They get nothing in (no pose, no liveliness token) and nothing out (the
tracker never hears of ``depth/x``; the router never had a session from the
stranger host), while the credentialed hosts track.  The same program with
the client host's certificate (``control``) does get poses and is heard,
which shows the strangers would have been.

Run as a script, this file is the stranger:
``python tests/test_secure.py stranger NAME SECONDS [zenoh options]``.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
import zenoh

import netns
from common import config
from common.camera import kinect_v1
from common.net.transport import Keys, add_zenoh_args, config_from_args, describe_config, free_port
from common.tracker.database import PoseDatabase
from common.wire import schema
from services import router
from stack import HANG_BOUND_S, STACK_DB_CLIPS, TRACKER, wait_until
from test_multihost import HostProcesses, Probe, need_netns, report as _report

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
MAKE_CERTS = DEPLOY / "tls" / "make-certs.sh"
INSTALLED_TLS = "/etc/fusepose/tls/"     # where the shipped configs look for certificates
HOSTS = ("sensor", "tracker", "client", "stranger")
ENDPOINT = f"tls/{netns.ROUTER_ADDR}:7447"
STRANGER_S = 5.0      # how long each stranger tries, once started
CONTROL_S = 3.0       # the control needs only to be heard once
BASELINE_S = 3.0      # poses watched before the strangers come
STRANGERS = ("plain", "no-cert", "rogue")
NET = ["--cfg", "transport/shared_memory/enabled:false"]
# A stranger is a peer (its session opens whatever the router says, and it keeps
# trying to connect) that listens nowhere: the secure config allows no tcp listener.
PEER = ["--mode", "peer", "--cfg", "listen/endpoints:[]"]


def report(what: str, **figures) -> None:
    _report(what, tag="secure", **figures)


def make_certs(out: Path, *names: str) -> None:
    done = subprocess.run(["bash", str(MAKE_CERTS), str(out), *names], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def host_config(template: str, folder: Path, out: Path) -> Path:
    """The shipped ``template`` with its certificate folder replaced by ``folder``."""
    text = (DEPLOY / "zenoh" / template).read_text()
    assert text.count(INSTALLED_TLS) == 3, f"{template} names three certificate files"
    out.write_text(text.replace(INSTALLED_TLS, f"{folder}/"))
    return out


# --- configuration, in this process --------------------------------------------------------

def zenoh_args(argv: list[str]):
    return add_zenoh_args(argparse.ArgumentParser()).parse_args(argv)


def test_the_secure_configs_allow_mutual_tls_only():
    def get(config, key):
        return json.loads(config.get_json(key))
    for name, mode in (("secure-router.json5", "router"), ("secure-client.json5", "client")):
        config = config_from_args(zenoh_args(["--config", str(DEPLOY / "zenoh" / name)]))
        assert describe_config(config)["mode"] == mode
        assert get(config, "transport/link/protocols") == ["tls"]
        assert get(config, "transport/link/tls/enable_mtls") is True
        assert get(config, "scouting/multicast/enabled") is False
        endpoints = get(config, "listen/endpoints" if mode == "router" else "connect/endpoints")
        assert [e.split("/")[0] for e in endpoints] == ["tls"]
    client = config_from_args(zenoh_args(["--config",
                                          str(DEPLOY / "zenoh" / "secure-client.json5")]))
    assert get(client, "transport/link/tls/verify_name_on_connect") is True
    assert get(client, "connect/timeout_ms") == -1


def test_a_secure_router_cannot_be_opened_on_plain_tcp(tmp_path):
    """``protocols: ["tls"]``: a --listen tcp/... by mistake fails instead of opening a hole."""
    make_certs(tmp_path / "certs", "router=127.0.0.1")
    conf = host_config("secure-router.json5", tmp_path / "certs" / "router", tmp_path / "r.json5")
    parser = argparse.ArgumentParser(prog="fusepose")
    router.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["router", "--config", str(conf), "--listen",
                              f"tcp/127.0.0.1:{free_port()}", "--prefix", "fps"])
    assert router.main(args) == 2


def test_make_certs_refuses_bad_names_before_writing_anything(tmp_path):
    for bad in (["host name"], ["ok=not_a_name"]):
        done = subprocess.run(["bash", str(MAKE_CERTS), str(tmp_path / "out"), *bad],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and "make-certs.sh: " in done.stderr
    assert not (tmp_path / "out").exists()


def test_make_certs_chains_to_its_ca_with_the_names_given(tmp_path):
    make_certs(tmp_path, "router=10.79.0.1,fusepose-router", "sensor")
    make_certs(tmp_path, "client")            # a second run adds a host under the same CA
    for host in ("router", "sensor", "client"):
        folder = tmp_path / host
        assert (folder / "ca.crt").read_bytes() == (tmp_path / "ca.crt").read_bytes()
        assert oct((folder / "host.key").stat().st_mode & 0o777) == "0o600"
        done = subprocess.run(["openssl", "verify", "-CAfile", str(tmp_path / "ca.crt"),
                               str(folder / "host.crt")], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
    text = subprocess.run(["openssl", "x509", "-in", str(tmp_path / "router" / "host.crt"),
                           "-noout", "-text"], capture_output=True, text=True).stdout
    assert "IP Address:10.79.0.1" in text and "DNS:fusepose-router" in text
    assert "TLS Web Client Authentication" in text and "CN = router" in text


# --- the secured deployment across namespaces ------------------------------------------------

@pytest.fixture(scope="module")
def hosts():
    need_netns()
    netns.remove_stale()
    with netns.Net(HOSTS) as net:
        yield net


def certificates(tmp: Path) -> dict[str, Path]:
    """Certificates made by the shipped script, and a config per host (and for
    the rogue stranger: a certificate named ``client`` from another CA, with
    our CA's public certificate to trust the router)."""
    certs, rogue = tmp / "certs", tmp / "rogue"
    make_certs(certs, f"router={netns.ROUTER_ADDR}", "sensor", "tracker", "client")
    make_certs(rogue, "client")
    (rogue / "client" / "ca.crt").write_bytes((certs / "ca.crt").read_bytes())
    conf = {host: host_config("secure-client.json5", certs / host, tmp / f"{host}.json5")
            for host in ("sensor", "tracker", "client")}
    conf["router"] = host_config("secure-router.json5", certs / "router", tmp / "router.json5")
    conf["rogue"] = host_config("secure-client.json5", rogue / "client", tmp / "rogue.json5")
    conf["ca"] = certs / "ca.crt"
    return conf


def stranger_options(conf: dict[str, Path]) -> dict[str, list[str]]:
    return {"plain": ["--connect", f"tcp/{netns.ROUTER_ADDR}:7447"],
            "no-cert": ["--connect", ENDPOINT,
                        "--cfg", f'transport/link/tls/root_ca_certificate:"{conf["ca"]}"'],
            "rogue": ["--config", str(conf["rogue"]), "--connect", ENDPOINT]}


@pytest.fixture(scope="module")
def secured(hosts, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure")
    conf = certificates(tmp)
    db = PoseDatabase.build(config.data_dir(), clips=STACK_DB_CLIPS, progress=False).save(
        tmp / "db.npz")
    prefix = f"fpsec{os.getpid()}"

    def credentialed(host: str) -> list[str]:
        return ["--config", str(conf[host]), "--connect", ENDPOINT, "--prefix", prefix, *NET]
    procs = HostProcesses(tmp, hosts, [])
    seen: dict = {"prefix": prefix, "stranger_addr": hosts.addr("stranger")}
    probe = None
    try:
        procs.start("router", "router", "--listen", ENDPOINT, host=netns.ROUTER,
                    net=["--config", str(conf["router"]), "--prefix", prefix, *NET])
        probe = Probe(hosts, "client", credentialed("client"), tmp / "probe.log")
        procs.start("tracker", "tracker", "--id", TRACKER, "--db", str(db), host="tracker",
                    net=credentialed("tracker"))
        for kind in ("depth", "imu"):
            procs.start(f"gw-{kind}", "gateway", kind, "--source", "synthetic",
                        "--name", f"gw-{kind}", host="sensor", net=credentialed("sensor"))
        assert wait_until(lambda: sum(p["state"] == "tracking" for p in probe.poses()) >= 30,
                          timeout=HANG_BOUND_S * 2), "the credentialed hosts do not track"
        seen["baseline"] = (time.time(), time.time() + BASELINE_S)
        time.sleep(BASELINE_S)
        seen["window"], seen["strangers"] = run_strangers(
            hosts, {name: [*argv, *PEER, "--prefix", prefix, *NET]
                    for name, argv in stranger_options(conf).items()}, STRANGER_S)
        seen["tracker"] = probe.ask("info", name=TRACKER)
        seen["router"] = probe.ask("info", name="router")
        seen["poses"] = probe.poses()
        _, control = run_strangers(hosts, {"control": [*credentialed("client"), *PEER]},
                                   CONTROL_S)
        seen["control"] = control["control"]
        seen["tracker_after_control"] = probe.ask("info", name=TRACKER)
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{procs.logs_text()}") from None
    finally:
        seen["probe_exit"] = probe.close() if probe else None
        procs.stop_all()
    seen["codes"] = procs.codes
    return seen


def run_strangers(hosts: netns.Net, argvs: dict[str, list[str]], seconds: float
                  ) -> tuple[tuple[float, float], dict[str, dict]]:
    """Every stranger at once on the stranger host, each trying for ``seconds``
    once started: the time window when all were trying, their JSON summaries."""
    children = {name: subprocess.Popen(
        hosts.argv("stranger", sys.executable, __file__, "stranger", name, str(seconds),
                   *argv), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for name, argv in argvs.items()}
    for child in children.values():
        child.stderr.readline()         # "trying" (or the first line of a traceback)
    window = (time.time(), time.time() + seconds - 0.5)
    out = {}
    for name, child in children.items():
        stdout, stderr = child.communicate(timeout=seconds + HANG_BOUND_S)
        assert child.returncode == 0, f"stranger {name}: {stderr}"
        out[name] = json.loads(stdout)
    return window, out


def heard_of(info: dict, key: str) -> bool:
    """Whether a service's info reply names ``key`` among its streams or messages."""
    return key in info["stats"]["clock_offsets"] or key in info["messages"]["keys"]


def test_the_credentialed_hosts_track_while_strangers_try(secured):
    def poses(window):
        return [p for p in secured["poses"] if window[0] <= p["t_recv"] < window[1]]
    t0, t1 = secured["window"]
    got = poses(secured["window"])
    states = Counter(p["state"] for p in got)
    report("secured, strangers trying", rate_hz=round(len(got) / (t1 - t0), 1),
           rate_before_hz=round(len(poses(secured["baseline"])) / BASELINE_S, 1),
           states=dict(states))
    # Their rate is the machine's: the strangers run on its cores too.
    assert got and states["tracking"] >= 0.8 * len(got), states


@pytest.mark.parametrize("name", STRANGERS)
def test_a_stranger_gets_nothing_in(secured, name):
    got = secured["strangers"][name]
    report(f"stranger {name}", **got)
    assert got["sent"] >= 0.5 * 10 * STRANGER_S          # it did try, at 10 Hz
    assert got["poses"] == 0 and got["alive"] == []


def test_a_stranger_gets_nothing_out(secured):
    fake = f"{secured['prefix']}/depth/x"
    assert not heard_of(secured["tracker"], fake), secured["tracker"]["stats"]["clock_offsets"]
    # The router never had a session from the stranger host.
    links = [link for s in secured["router"]["stats"]["sessions"] for link in s["links"]]
    assert links and not any(secured["stranger_addr"] in link for link in links), links
    assert secured["router"]["stats"]["connected"] == 5    # gateways, tracker, probe (2)


def test_the_same_program_with_credentials_is_heard(secured):
    """The control: a stranger that would have got through had it been let in."""
    got = secured["control"]
    report("control (client host's certificate)", **got)
    assert got["poses"] > 0 and TRACKER in got["alive"]
    assert heard_of(secured["tracker_after_control"], f"{secured['prefix']}/depth/x")


def test_every_credentialed_process_exits_0(secured):
    assert secured["codes"] == {"gw-depth": [0], "gw-imu": [0], "tracker": [0],
                                "router": [0]}, secured["codes"]
    assert secured["probe_exit"] == 0


# --- the stranger (a child process) ------------------------------------------------------------

def stranger_main(argv: list[str]) -> int:
    """Once its session is open ("trying" on stderr), for SECONDS: publish fake depth
    frames on {prefix}/depth/x at 10 Hz, count the poses and the liveliness tokens of
    {prefix} that come in; then print a JSON summary."""
    parser = add_zenoh_args(argparse.ArgumentParser())
    parser.add_argument("name")
    parser.add_argument("seconds", type=float)
    args = parser.parse_args(argv)
    keys, intr = Keys(args.prefix), kinect_v1()
    counts = {"sent": 0, "poses": 0}
    alive: set[str] = set()
    with zenoh.open(config_from_args(args)) as session:
        session.declare_subscriber(keys.pose("*"), lambda _s: counts.__setitem__(
            "poses", counts["poses"] + 1))
        pub = session.declare_publisher(keys.depth("x"))
        print("trying", file=sys.stderr, flush=True)
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            frame = schema.DepthFrame(sensor="x", seq=counts["sent"], t=time.time(),
                                      width=intr.width, height=intr.height, fx=intr.fx,
                                      fy=intr.fy, cx=intr.cx, cy=intr.cy, scale=0.001,
                                      data=bytes(intr.width * intr.height * 2),
                                      encoding="u16+zlib")
            pub.put(schema.encode(frame))
            counts["sent"] += 1
            if counts["sent"] % 10 == 0:
                alive |= {keys.name_of(r.ok.key_expr)
                          for r in session.liveliness().get(keys.alive("*"), timeout=0.5)
                          if r.ok is not None}
            time.sleep(0.1)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({**counts, "alive": sorted(alive),
                      "cpu_s": round(usage.ru_utime + usage.ru_stime, 2)}))
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["stranger"]:
        sys.exit(stranger_main(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} stranger NAME SECONDS [zenoh options]")
