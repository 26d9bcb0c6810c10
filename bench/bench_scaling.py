"""Cost as the work grows: two trackers on one host, and many clients on one tracker.

Runs on loopback (every process a client of one ``fusepose router``):

1. two persons: two recordings replayed as cameras ``kinect0``/``kinect1`` and
   IMU sets ``body0``/``body1``, each tracked by its own tracker (``--camera``,
   ``--body``), for ``--seconds``: each tracker's pose rate and CPU share;
2. one tracker and 1 or 16 clients (zenoh sessions in this process, one of the
   16 slow: it sleeps 50 ms on every pose), in turns (three rounds of each,
   ``--seconds`` in all per count): the other clients' capture -> client
   latency, median and p99.

Run: .venv/bin/python bench/bench_scaling.py [--seconds S] [--variant V]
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

ROOT = Path(__file__).resolve().parents[1]
RECORDINGS = config.cache_dir() / "benchmark-base/recordings"
ROUNDS = 3   # of each client count, alternating
REPLAY_LEAD_S = 3.0   # the replay gateways play from this long after their start, all at once
PERSONS = (("kinect0", "body0", RECORDINGS / "d5_pirouette.rec"),
           ("kinect1", "body1", RECORDINGS / "d6_circle.rec"))


def start(logs: Path, name: str, *argv: str) -> subprocess.Popen:
    """``fusepose ARGV`` as a child process, its output in ``logs/NAME.log``."""
    log = open(logs / f"{name}.log", "w")
    return subprocess.Popen([sys.executable, "-m", "services.cli", *argv], cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def wait_ready(session, prefix: str, names) -> None:
    while not all(query_json(session, f"{prefix}/info/{n}") for n in names):
        time.sleep(0.5)


def cpu_s(session, prefix: str, name: str) -> float:
    return query_json(session, f"{prefix}/info/{name}")[f"{prefix}/info/{name}"]["stats"][
        "process"]["cpu_s"]


def two_trackers(logs: Path, prefix: str, net: list[str], port: int, args) -> None:
    procs, counts = [], {}
    conf = loopback_config(connect=[port], mode="client", shared_memory=False)
    try:
        for k, (camera, body, rec) in enumerate(PERSONS):
            procs.append(start(logs, f"trk{k}", "tracker", "--id", f"trk{k}", "--camera", camera,
                               "--body", body, "--variant", args.variant, "--actor-from",
                               str(rec), *net))
        with zenoh.open(conf) as session:
            wait_ready(session, prefix, ["trk0", "trk1"])
            start_at = repr(time.time() + REPLAY_LEAD_S)   # one clock shift for all streams
            for camera, body, rec in PERSONS:
                for kind, sensor in (("depth", camera), ("imu", body)):
                    procs.append(start(logs, f"{kind}-{sensor}", "gateway", kind, "--source",
                                       "replay", "--recording", str(rec), "--loop", "--sensor",
                                       sensor, "--start-at", start_at, "--name",
                                       f"gw-{sensor}", *net))
            for k in range(2):
                counts[k] = []
                session.declare_subscriber(f"{prefix}/pose/trk{k}",
                                           lambda s, k=k: counts[k].append(time.time()))
            time.sleep(args.warm)
            cpu0 = [cpu_s(session, prefix, f"trk{k}") for k in range(2)]
            t0 = time.time()
            time.sleep(args.seconds)
            t1 = time.time()
            cpu1 = [cpu_s(session, prefix, f"trk{k}") for k in range(2)]
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=30)
    print("| tracker | person | poses/s | CPU, % of a core |")
    print("|---|---|---|---|")
    for k, (camera, _, rec) in enumerate(PERSONS):
        rate = sum(t0 <= t < t1 for t in counts[k]) / (t1 - t0)
        print(f"| trk{k} | {camera}: {rec.stem} | {rate:.1f} | "
              f"{100 * (cpu1[k] - cpu0[k]) / (t1 - t0):.0f} |")


def many_clients(logs: Path, prefix: str, net: list[str], port: int, args) -> None:
    camera, body, rec = PERSONS[0]
    procs = [start(logs, "trk", "tracker", "--id", "trk", "--variant", args.variant,
                   "--actor-from", str(rec), *net)]
    rows = []
    try:
        conf = loopback_config(connect=[port], mode="client", shared_memory=False)
        with zenoh.open(conf) as probe:
            wait_ready(probe, prefix, ["trk"])
            start_at = repr(time.time() + REPLAY_LEAD_S)
            for kind in ("depth", "imu"):
                procs.append(start(logs, f"{kind}-1", "gateway", kind, "--source", "replay",
                                   "--recording", str(rec), "--loop", "--start-at", start_at,
                                   *net))
            time.sleep(args.warm)
            # 1 and 16 clients taken in turns, so the machine's drift hits both alike
            runs = {1: [], 16: []}
            for _ in range(ROUNDS):
                for n in runs:
                    runs[n].append(_clients(conf, prefix, n, args.seconds / ROUNDS))
            rows = [(n, (np.concatenate([lat for lat, _ in r]),
                         float(np.sum([each for _, each in r])))) for n, r in runs.items()]
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=30)
    print("| clients | slow one | others: capture -> client median ms | p99 ms | poses each |")
    print("|---|---|---|---|---|")
    for n, (lat, each) in rows:
        print(f"| {n} | {'yes' if n > 1 else 'no'} | {np.median(lat) * 1e3:.1f} | "
              f"{np.percentile(lat, 99) * 1e3:.1f} | {each:.0f} |")


def _clients(conf, prefix: str, n: int, seconds: float):
    """n sessions on the tracker's poses (with n > 1 the last one slow); the capture ->
    receive delays of the others, and how many poses each of them got."""
    lat, lock, sessions, got = [], threading.Lock(), [], [0] * n

    def fast(sample, k):
        t = time.time()
        msg = schema.decode_pose(sample.payload.to_bytes())
        with lock:
            lat.append(t - msg.t)
            got[k] += 1

    try:
        for k in range(n):
            session = zenoh.open(conf)
            sessions.append(session)
            slow = n > 1 and k == n - 1
            session.declare_subscriber(f"{prefix}/pose/trk", (lambda s: time.sleep(0.05))
                                       if slow else (lambda s, k=k: fast(s, k)))
        time.sleep(seconds)
    finally:
        for session in sessions:
            session.close()
    others = got[:-1] if n > 1 else got
    return np.array(lat), float(np.mean(others))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--warm", type=float, default=5.0)
    ap.add_argument("--variant", default=DEFAULT_VARIANT)
    args = ap.parse_args()
    for part in (two_trackers, many_clients):
        port, prefix = free_port(), f"fpscale{os.getpid()}{part.__name__[:3]}"
        net = ["--prefix", prefix, *loopback_args(connect=[port], mode="client",
                                                  shared_memory=False)]
        with tempfile.TemporaryDirectory() as tmp:
            router = start(Path(tmp), "router", "router", "--prefix", prefix,
                           *loopback_args(listen=port, shared_memory=False))
            try:
                part(Path(tmp), prefix, net, port, args)
            finally:
                router.terminate()
                router.wait(timeout=30)


if __name__ == "__main__":
    main()
