"""One frame's way from capture to a client, step by step (docs/tracker_service.md).

Runs the live stack as separate processes: the two replay gateways playing REC
in a loop, the tracker (default variant, the recording's actor) and a client
that subscribes to its poses.  After ``--warm`` seconds the client measures for
``--seconds``, then the median and p99 of each step are printed:

- capture -> tracker receive: the gateway's publishing and zenoh's transport
  (the replay publishes each frame at its capture stamp);
- receive -> start: the frame waiting in the tracker's inbox for the main loop;
- tracking: the pipeline and the pose message;
- encode and put: the pose's encoding and publishing;
- publish -> client: zenoh's transport of the pose to the client;
- capture -> client: all of it, from the stamps of each received pose.

The first four come from the tracker's info (``frame_way_ms``, its last 1000
frames); every "host" is this machine, so raw stamps compare.

``--topology`` says how the processes reach each other (several, comma
separated, run in turns ``--rounds`` times, so they are compared in the
same minutes of this noisy machine):

- ``router``: on loopback, every process a client of ``fusepose router``;
- ``peers``: on loopback, no router: each process listens on a port of its
  own and connects to every other's;
- ``hosts``: the gateways on a sensor host, the tracker on a tracker host and
  the client on a client host (network namespaces, tests/netns.py; needs
  root), every one a client of the router on the router host, so each
  message crosses two veth links and the router.

``--threads 1,2`` runs the tracker with each ``--threads`` in turns too (the
dense stage's starts one after another, or at once).

Shared memory is off in every topology (payloads travel over TCP as between
hosts).  Run: .venv/bin/python bench/bench_latency.py [REC] [--seconds S]
    [--warm S] [--variant V] [--topology router,peers,hosts] [--rounds N] [--threads 1,2]
    [--tracker-cpus 1 --other-cpus 0]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

import netns  # noqa: E402  (tests/ is not a package)

from common import config  # noqa: E402
from common.net.transport import (add_zenoh_args, config_from_args, free_port,  # noqa: E402
                                  loopback_args, query_json)
from common.tracker.pipeline import TrackerSettings  # noqa: E402
from common.tracker.variants import DEFAULT_VARIANT  # noqa: E402
from common.wire import schema  # noqa: E402

STEPS = (("capture -> tracker receive", "capture_to_receive"),
         ("receive -> start", "receive_to_start"), ("tracking", "tracking"),
         ("encode and put", "encode_and_put"))
TOPOLOGIES = ("router", "peers", "hosts")
ROLES = ("depth", "imu", "tracker", "client")
HOST_OF = {"depth": "sensor", "imu": "sensor", "tracker": "tracker", "client": "client"}
ROUTER_PORT = 7447
NO_SHM = ["--cfg", "transport/shared_memory/enabled:false"]
READY_TIMEOUT_S = 300.0   # the tracker's start-up: database, actor, warm-up (a bound on a hang)
REPLAY_LEAD_S = 3.0   # the replay gateways play from this long after their start, both at once


class Layout:
    """Where each process runs and the zenoh options it gets, for one topology."""

    def __init__(self, topology: str, prefix: str, net: netns.Net | None):
        self.topology, self.prefix, self.net = topology, prefix, net
        if topology == "peers":
            self.ports = {role: free_port() for role in ROLES}
        else:
            self.router_port = free_port() if topology == "router" else ROUTER_PORT

    def zenoh(self, role: str) -> list[str]:
        """The zenoh options of ``role`` (or of ``"router"``)."""
        base = ["--prefix", self.prefix]
        if self.topology == "peers":
            others = [p for r, p in self.ports.items() if r != role]
            return base + loopback_args(listen=self.ports[role], connect=others,
                                        shared_memory=False)
        if self.topology == "router":
            if role == "router":
                return base + loopback_args(listen=self.router_port, shared_memory=False)
            return base + loopback_args(connect=[self.router_port], mode="client",
                                        shared_memory=False)
        endpoint = f"tcp/{netns.ROUTER_ADDR}:{ROUTER_PORT}"
        if role == "router":
            return base + ["--no-multicast-scouting", "--listen", endpoint, *NO_SHM]
        return base + ["--no-multicast-scouting", "--mode", "client", "--connect", endpoint,
                       *NO_SHM]

    def argv(self, role: str, argv: list[str], cpus: str | None) -> list[str]:
        """``argv`` run as ``role``: pinned to ``cpus``, in its host's namespace."""
        pin = ["taskset", "-c", cpus] if cpus else []
        if self.net is None:
            return pin + argv
        host = netns.ROUTER if role == "router" else HOST_OF[role]
        return self.net.argv(host, *pin, *argv)


def run_once(layout: Layout, args, logs: Path, threads: int) -> dict:
    """One measurement in ``layout``: the client's figures (see :func:`client_main`)."""
    procs: list[subprocess.Popen] = []
    cli = [sys.executable, "-m", "services.cli"]

    def start(role: str, argv: list[str], cpus: str | None, **kw) -> subprocess.Popen:
        log = open(logs / f"{layout.topology}-{role}.log", "a")
        proc = subprocess.Popen(layout.argv(role, argv, cpus), cwd=ROOT, stderr=log,
                                stdout=kw.pop("stdout", log), stdin=subprocess.DEVNULL, **kw)
        procs.append(proc)
        return proc

    other = args.other_cpus
    try:
        if layout.topology != "peers":
            start("router", [*cli, "router", *layout.zenoh("router")], other)
        start("tracker", [*cli, "tracker", "--id", "trk", "--variant", args.variant,
                          "--threads", str(threads), "--actor-from", args.recording,
                          *layout.zenoh("tracker")],
              args.tracker_cpus)
        client = start("client", [sys.executable, __file__, "client", "--seconds",
                                  str(args.seconds), "--warm", str(args.warm),
                                  *layout.zenoh("client")], other, stdout=subprocess.PIPE,
                       text=True)
        if client.stdout.readline().strip() != "ready":
            raise RuntimeError(f"{layout.topology}: the tracker did not get ready "
                               f"(logs: {logs})")
        start_at = repr(time.time() + REPLAY_LEAD_S)   # one clock shift for both streams
        for kind in ("depth", "imu"):
            start(kind, [*cli, "gateway", kind, "--source", "replay", "--recording",
                         args.recording, "--loop", "--start-at", start_at,
                         *layout.zenoh(kind)], other)
        out, _ = client.communicate(timeout=args.warm + args.seconds + 60)
        return json.loads(out)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()


def client_main(argv: list[str]) -> None:
    """The client role: waits for the tracker's info, prints "ready", measures, then
    prints one JSON line: the received poses' steps and the tracker's ``stats``."""
    ap = add_zenoh_args(argparse.ArgumentParser())
    ap.add_argument("--seconds", type=float, required=True)
    ap.add_argument("--warm", type=float, required=True)
    args = ap.parse_args(argv)
    prefix = args.prefix
    received: list[tuple[float, float, float]] = []   # (t_recv, t_pub, t capture)
    lock = threading.Lock()

    def on_pose(sample) -> None:
        t_recv = time.time()
        msg = schema.decode_pose(sample.payload.to_bytes())
        with lock:
            received.append((t_recv, msg.t_pub, msg.t))

    with zenoh.open(config_from_args(args)) as session:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not query_json(session, f"{prefix}/info/trk"):
            if time.monotonic() > deadline:
                sys.exit(1)
            time.sleep(0.5)
        session.declare_subscriber(f"{prefix}/pose/trk", on_pose)
        print("ready", flush=True)
        time.sleep(args.warm)
        with lock:
            received.clear()
        time.sleep(args.seconds)
        stats = query_json(session, f"{prefix}/info/trk")[f"{prefix}/info/trk"]["stats"]
    with lock:
        got = np.array(received)
    print(json.dumps({"poses": len(got), "seconds": args.seconds,
                      "publish_to_client": summary(got[:, 0] - got[:, 1]),
                      "capture_to_client": summary(got[:, 0] - got[:, 2]),
                      "frame_way_ms": stats["frame_way_ms"],
                      "cpu_s": stats["process"]["cpu_s"]}))


def summary(seconds: np.ndarray) -> dict:
    return {"p50_ms": float(np.median(seconds) * 1e3),
            "p99_ms": float(np.percentile(seconds, 99) * 1e3)}


def table(runs: list[tuple[str, dict]]) -> str:
    """Median / p99 ms of each step, one column per run."""
    head = "| step | " + " | ".join(name for name, _ in runs) + " |"
    lines = [head, "|---" * (len(runs) + 1) + "|"]
    rows = [(label, lambda r, k=key: r["frame_way_ms"][k]) for label, key in STEPS]
    rows += [("publish -> client", lambda r: r["publish_to_client"]),
             ("**capture -> client**", lambda r: r["capture_to_client"])]
    for label, get in rows:
        cells = [f"{get(r)['p50_ms']:.1f} / {get(r)['p99_ms']:.1f}" for _, r in runs]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("| poses/s | " + " | ".join(f"{r['poses'] / r['seconds']:.1f}"
                                             for _, r in runs) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", nargs="?",
                    default=str(config.cache_dir() / "benchmark-base/recordings/d5_pirouette.rec"))
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--warm", type=float, default=5.0)
    ap.add_argument("--variant", default=DEFAULT_VARIANT)
    ap.add_argument("--topology", default="router",
                    help=f"comma-separated, run in turns: {', '.join(TOPOLOGIES)}")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--threads", default=str(TrackerSettings.threads), metavar="LIST",
                    help="the tracker's --threads, comma-separated values run in turns")
    ap.add_argument("--tracker-cpus", metavar="LIST",
                    help="run the tracker on these CPUs (taskset -c), the rest on the others")
    ap.add_argument("--other-cpus", metavar="LIST", help="... and the other processes here")
    args = ap.parse_args()
    topologies = args.topology.split(",")
    if bad := set(topologies) - set(TOPOLOGIES):
        ap.error(f"unknown topology {', '.join(sorted(bad))} (choose from {TOPOLOGIES})")
    if "hosts" in topologies and (reason := netns.unavailable()):
        ap.error(f"topology hosts: {reason}")
    threads = [int(n) for n in args.threads.split(",")]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.rounds):
            for topology, n in ((t, n) for t in topologies for n in threads):
                prefix = f"fplat{os.getpid()}r{k}"
                label = topology if len(threads) == 1 else f"{topology} threads {n}"
                if topology == "hosts":
                    netns.remove_stale()
                    with netns.Net(list(dict.fromkeys(HOST_OF.values()))) as net:
                        result = run_once(Layout(topology, prefix, net), args, Path(tmp), n)
                else:
                    result = run_once(Layout(topology, prefix, None), args, Path(tmp), n)
                runs.append((f"{label} {k + 1}", result))
                r = result["capture_to_client"]
                print(f"{label} round {k + 1}: {result['poses']} poses, capture -> client "
                      f"p50 {r['p50_ms']:.1f} p99 {r['p99_ms']:.1f} ms, tracker CPU "
                      f"{result['cpu_s']:.0f} s", flush=True)
    print(f"variant {args.variant}, {args.seconds:.0f} s windows; median / p99 ms")
    print(table(runs))


if __name__ == "__main__":
    if sys.argv[1:2] == ["client"]:
        client_main(sys.argv[2:])
    else:
        main()
