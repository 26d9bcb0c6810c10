"""One frame's way from capture to a client, step by step (docs/tracker_service.md).

Runs the live stack on loopback as separate processes: ``fusepose router``, the
two replay gateways playing REC in a loop, the tracker (default variant, the
recording's actor), and subscribes here as a client.  After ``--warm`` seconds
it measures for ``--seconds``, then prints the median and p99 of each step:

- capture -> tracker receive: the gateway's publishing and zenoh's transport
  (the replay publishes each frame at its capture stamp);
- receive -> start: the frame waiting in the tracker's inbox for the main loop;
- tracking: the pipeline and the pose message;
- encode and put: the pose's encoding and publishing;
- publish -> client: zenoh's transport of the pose to this process;
- capture -> client: all of it, from the stamps of each received pose.

The first four come from the tracker's info (``frame_way_ms``, its last 1000
frames); all hosts are this one, so raw stamps compare.

Run: .venv/bin/python bench/bench_latency.py [REC] [--seconds S] [--warm S] [--variant V]
                                             [--tracker-cpus 1 --other-cpus 0]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from common import config
from common.net.transport import free_port, loopback_args, loopback_config, query_json
from common.tracker.variants import DEFAULT_VARIANT
from common.wire import schema

ROOT = Path(__file__).resolve().parent.parent
STEPS = (("capture -> tracker receive", "capture_to_receive"),
         ("receive -> start", "receive_to_start"), ("tracking", "tracking"),
         ("encode and put", "encode_and_put"))


def start(logs: Path, name: str, *argv: str, cpus: str | None = None) -> subprocess.Popen:
    log = open(logs / f"{name}.log", "w")
    pin = ["taskset", "-c", cpus] if cpus else []
    return subprocess.Popen([*pin, sys.executable, "-m", "services.cli", *argv], cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("recording", nargs="?",
                    default=str(config.cache_dir() / "benchmark-base/recordings/d5_pirouette.rec"))
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--warm", type=float, default=5.0)
    ap.add_argument("--variant", default=DEFAULT_VARIANT)
    ap.add_argument("--tracker-cpus", metavar="LIST",
                    help="run the tracker on these CPUs (taskset -c), the rest on the others")
    ap.add_argument("--other-cpus", metavar="LIST", help="... and the other processes here")
    args = ap.parse_args()
    port, prefix = free_port(), f"fplat{os.getpid()}"
    net = ["--prefix", prefix, *loopback_args(connect=[port], mode="client",
                                              shared_memory=False)]
    received: list[tuple[float, float, float]] = []   # (t_recv, t_pub, t capture)
    lock = threading.Lock()

    def on_pose(sample) -> None:
        t_recv = time.time()
        msg = schema.decode_pose(sample.payload.to_bytes())
        with lock:
            received.append((t_recv, msg.t_pub, msg.t))

    with tempfile.TemporaryDirectory() as tmp:
        logs = Path(tmp)
        other = args.other_cpus
        procs = [start(logs, "router", "router", "--prefix", prefix,
                       *loopback_args(listen=port, shared_memory=False), cpus=other)]
        procs.append(start(logs, "tracker", "tracker", "--id", "trk", "--variant", args.variant,
                           "--actor-from", args.recording, *net, cpus=args.tracker_cpus))
        try:
            conf = loopback_config(connect=[port], mode="client", shared_memory=False)
            with zenoh.open(conf) as session:
                while not query_json(session, f"{prefix}/info/trk"):
                    time.sleep(0.5)
                for kind in ("depth", "imu"):
                    procs.append(start(logs, kind, "gateway", kind, "--source", "replay",
                                       "--recording", args.recording, "--loop", *net,
                                       cpus=other))
                session.declare_subscriber(f"{prefix}/pose/trk", on_pose)
                time.sleep(args.warm)
                with lock:
                    received.clear()
                time.sleep(args.seconds)
                info = query_json(session, f"{prefix}/info/trk")[f"{prefix}/info/trk"]["stats"]
        finally:
            for p in reversed(procs):
                p.terminate()
                p.wait(timeout=30)
    with lock:
        got = np.array(received)
    way = info["frame_way_ms"]
    print(f"{len(got)} poses in {args.seconds:.0f} s ({len(got) / args.seconds:.1f}/s), "
          f"variant {args.variant}, tracker CPU {info['process']['cpu_s']:.0f} s")
    print("| step | median ms | p99 ms |")
    print("|---|---|---|")
    for label, key in STEPS:
        print(f"| {label} | {way[key]['p50_ms']:.1f} | {way[key]['p99_ms']:.1f} |")
    for label, d in (("publish -> client", got[:, 0] - got[:, 1]),
                     ("**capture -> client**", got[:, 0] - got[:, 2])):
        print(f"| {label} | {np.median(d) * 1e3:.1f} | {np.percentile(d, 99) * 1e3:.1f} |")


if __name__ == "__main__":
    main()
