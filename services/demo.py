"""``fusepose demo``: the whole stack on one machine, live, with the embedded default.

Starts, as separate processes on loopback (explicit ``tcp/127.0.0.1`` ports,
multicast off, every process listening on its own port and connecting to the
others'): the synthetic depth gateway and the synthetic IMU gateway (same
clip, same seed), and the tracker.  The demo process itself is the console
view: it subscribes to poses and truth and prints, every second, the pose
rate, the capture → pose latency, the mean joint error against truth
(poses matched with truth by ``t``), the state and the lookups used.

Set-up is waited for and shown, never measured: the pose database (built on
the first run), then the tracker's own set-up (actor, database, factory and
the warm-up that compiles every kernel: its log's "set-up:" lines are echoed
while the demo waits), then the first "tracking" pose (the t0 alignment).
Only then do the ``--seconds`` of the measuring window start.  It stops after
them or on Ctrl-C, terminates its children and waits for them.  Exit status
1 only when something failed: a child exited, the tracker was not ready or
not tracking within its bound, or a child did not exit cleanly.  The
children's logs go to the cache folder's ``demo/logs``.

``fusepose demo --offline`` is the former demo: synthesise a recording of the
default clip and summarise it, without network.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from common import config
from common.config import DEFAULT_CLIP
from common.net.service import LatencyWindow, Service, ServiceStopped
from common.net.transport import (Keys, TransportError, free_port, loopback_args, loopback_config,
                                  query_json)
from common.sim.synthesis import SynthError, synthesize
from common.tracker.metrics import joint_errors
from common.tracker.variants import DEFAULT_VARIANT, NAMES as VARIANTS
from common.wire import schema
from common.wire.rec_info import summarize

LIVE_SECONDS = 20.0
OFFLINE_SECONDS = 5.0
SEED = 0
TRACKER_ID = "tracker0"
# A fresh machine builds the database and compiles every kernel before the tracker is
# ready (minutes on two cores); the demo waits that long, saying what it waits for.
READY_BOUND_S = 900.0
TRACKING_BOUND_S = 30.0  # ready -> the first "tracking" pose (the t0 alignment)
POLL_S = 0.5
STOP_BOUND_S = 10.0      # a child still running this long after SIGTERM is killed
TRUTH_KEEP_S = 5.0       # truth messages kept for matching with poses
CHILDREN = ("depth", "imu", "tracker")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("demo", help="the whole stack live on one machine (synthetic "
                                           "sensors from bundled mocap), with live stats")
    p.add_argument("--seconds", type=float, default=None,
                   help=f"live: seconds of poses to show (default: {LIVE_SECONDS:g}; 0: until "
                        f"Ctrl-C); --offline: recording length (default: {OFFLINE_SECONDS:g})")
    p.add_argument("--offline", action="store_true",
                   help="synthesise a recording of the default clip and summarise it instead")
    p.add_argument("--output", help="--offline: where to keep the recording "
                                    "(default: cache folder)")
    p.add_argument("--variant", choices=VARIANTS, default=DEFAULT_VARIANT,
                   help=f"live: the tracker's variant (default: {DEFAULT_VARIANT}, the tracker's)")
    p.add_argument("--data", help="data folder (default: $FUSEPOSE_DATA or ../shared/data)")
    return p


def main(args: argparse.Namespace) -> int:
    if args.seconds is not None and not args.seconds >= 0:
        print(f"fusepose demo: --seconds must be >= 0, got {args.seconds}", file=sys.stderr)
        return 2
    return offline(args) if args.offline else live(args)


# --- offline ----------------------------------------------------------------------------------

def offline(args: argparse.Namespace) -> int:
    data = config.data_dir(args.data)
    seconds = OFFLINE_SECONDS if args.seconds is None else args.seconds
    out = Path(args.output) if args.output else config.cache_dir() / "demo" / "demo.rec"
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"synthesising {seconds:.1f} s of {DEFAULT_CLIP} -> {out}")
    try:
        report = synthesize(config.resolve_bvh(DEFAULT_CLIP, data), out, data=data, seed=1,
                            seconds=seconds, preview=out.parent / "preview")
    except SynthError as exc:
        print(f"fusepose demo: {exc}", file=sys.stderr)
        return 2
    print(report.format())
    print(summarize(out).format())
    print(f"preview frames: {out.parent / 'preview'}")
    return 0


# --- live ---------------------------------------------------------------------------------------

class Children:
    """The demo's child processes, each in its own session (a Ctrl-C on the terminal
    reaches the demo only, which then stops each child once with SIGTERM)."""

    def __init__(self, logs: Path):
        self.logs = logs
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, argv: list[str]) -> None:
        log = open(self.logs / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "services.cli", *argv],
                                            stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, start_new_session=True)
        log.close()

    def failed(self) -> str | None:
        """The name of a child that exited, if any."""
        return next((n for n, p in self.procs.items() if p.poll() is not None), None)

    def last_line(self, name: str, containing: str) -> str:
        """The newest line of a child's log holding ``containing``, from there on."""
        for line in reversed(self._lines(name)):
            at = line.find(containing)
            if at >= 0:
                return line[at:]
        return ""

    def _lines(self, name: str) -> list[str]:
        return (self.logs / f"{name}.log").read_text(errors="replace").splitlines()

    def log_tail(self, name: str, lines: int = 15) -> str:
        return "\n".join(self._lines(name)[-lines:])

    def stop(self) -> dict[str, int]:
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        codes = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout=STOP_BOUND_S)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
        return codes


def _child_argv(ports: dict[str, int], data: Path, db: Path,
                variant: str = DEFAULT_VARIANT) -> dict[str, list[str]]:
    def net(name: str) -> list[str]:
        return loopback_args(listen=ports[name], connect=[p for n, p in ports.items() if n != name])
    common = ["--data", str(data)]
    return {
        # Raw u16: on one host zlib only costs time (~2 ms per frame, both ends).
        "depth": ["gateway", "depth", "--source", "synthetic", "--bvh", DEFAULT_CLIP,
                  "--encoding", "u16", "--seed", str(SEED), *common, *net("depth")],
        "imu": ["gateway", "imu", "--source", "synthetic", "--bvh", DEFAULT_CLIP,
                "--seed", str(SEED), *common, *net("imu")],
        "tracker": ["tracker", "--id", TRACKER_ID, "--actor-clip", DEFAULT_CLIP, "--db", str(db),
                    "--variant", variant, *common, *net("tracker")],
    }


class Console:
    """Poses and truth of the last second -> one line of figures."""

    def __init__(self):
        self.truth: dict[float, schema.PoseMessage] = {}
        self.latency_all = LatencyWindow(size=100_000)
        self.errors_all: list[float] = []
        self.poses_all = 0

    def line(self, elapsed: float, poses: list, truths: list, span: float) -> str:
        for d in truths:
            self.truth[round(d.msg.t, 6)] = d.msg
        if truths:
            newest = max(self.truth)
            self.truth = {t: m for t, m in self.truth.items() if t > newest - TRUTH_KEEP_S}
        if not poses:
            return f"{elapsed:6.1f} s  waiting for poses"
        lat = LatencyWindow(size=len(poses))
        for d in poses:
            lat.add(d.t_recv - d.msg.t)
            self.latency_all.add(d.t_recv - d.msg.t)
        self.poses_all += len(poses)
        pairs = [(d.msg, self.truth.get(round(d.msg.t, 6))) for d in poses]
        pairs = [(p, t) for p, t in pairs if t is not None and p.state != "lost"]
        error = "  error    - mm"
        if pairs:
            cam, _ = joint_errors(np.stack([p.position for p, _ in pairs]),
                                  np.stack([t.position for _, t in pairs]))
            per_frame = cam.mean(axis=1) * 1e3
            self.errors_all.extend(per_frame.tolist())
            error = f"  error {per_frame.mean():4.0f} mm"
        s = lat.snapshot()
        states = Counter(d.msg.state for d in poses).most_common(1)[0][0]
        lookups = Counter(d.msg.lookup for d in poses)
        shares = " ".join(f"{k} {100 * v / len(poses):3.0f}%" for k, v in sorted(lookups.items()))
        return (f"{elapsed:6.1f} s  {len(poses) / span:5.1f} poses/s  latency p50 "
                f"{s['p50_ms']:5.1f} p95 {s['p95_ms']:5.1f} ms{error}  {states:<8}  {shares}")

    def summary(self, seconds: float) -> str:
        s = self.latency_all.snapshot()
        if not s["n"]:
            return "no poses received"
        error = f"{np.mean(self.errors_all):.0f} mm" if self.errors_all else "-"
        return (f"{self.poses_all} poses in {seconds:.1f} s ({self.poses_all / seconds:.1f}/s); "
                f"capture -> pose latency p50 {s['p50_ms']:.1f} p95 {s['p95_ms']:.1f} "
                f"p99 {s['p99_ms']:.1f} max {s['max_ms']:.1f} ms; mean joint error {error}")


def _tracker_info(svc: Service) -> dict:
    key = svc.keys.info(TRACKER_ID)
    try:
        return query_json(svc.session, key, timeout=2.0).get(key, {})
    except TransportError:
        return {}


def _tracker_stats(svc: Service) -> dict:
    reply = _tracker_info(svc)
    return {**reply.get("stats", {}), "uptime_s": reply.get("uptime_s")} if reply else {}


def _tracker_summary(stats: dict, start: dict) -> str:
    if not stats:
        return "tracker info: no reply"
    proc, proc0 = stats.get("process", {}), start.get("process", {})
    cpu = ""
    if proc0.get("cpu_s") is not None and stats["uptime_s"] > start["uptime_s"]:
        share = (proc["cpu_s"] - proc0["cpu_s"]) / (stats["uptime_s"] - start["uptime_s"])
        cpu = f", {100 * share:.0f} % of a core while tracking"
    stages = ", ".join(f"{k} {v['mean_ms']:.1f}" for k, v in stats.get("stages_ms", {}).items())
    inside = stats.get("receive_to_publish", {})
    return (f"tracker: {stats.get('frames_tracked')} frames tracked, {stats.get('frames_dropped')}"
            f" dropped (newest wins), {stats.get('rejected')} rejected; receive -> publish "
            f"p50 {inside.get('p50_ms') or 0:.1f} p99 {inside.get('p99_ms') or 0:.1f} ms; "
            f"stages (mean ms): {stages}; RSS {proc.get('rss_mb')} MB "
            f"(peak {proc.get('peak_rss_mb')}), CPU {proc.get('cpu_s')} s{cpu}")


def live(args: argparse.Namespace) -> int:
    from common.tracker.database import DatabaseError, PoseDatabase, default_path
    data = config.data_dir(args.data)
    seconds = LIVE_SECONDS if args.seconds is None else args.seconds
    began = time.monotonic()
    try:
        PoseDatabase.load_or_build(data=data)  # once here, with a progress bar, not in the tracker
    except DatabaseError as exc:
        print(f"fusepose demo: {exc}", file=sys.stderr)
        return 2
    print(f"set-up: pose database ready after {time.monotonic() - began:.1f} s")
    logs = config.cache_dir() / "demo" / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    ports = {name: free_port() for name in ("view", *CHILDREN)}
    children = Children(logs)
    for name, argv in _child_argv(ports, data, default_path(), args.variant).items():
        children.start(name, argv)
    print(f"started depth gateway, IMU gateway and tracker on 127.0.0.1 ports "
          f"{', '.join(str(ports[n]) for n in CHILDREN)} (logs: {logs})")
    view = loopback_config(listen=ports["view"], connect=[ports[n] for n in CHILDREN])
    try:
        with Service("demo", "demo", view) as svc:
            status = _watch(svc, children, seconds, began)
    except ServiceStopped:
        status = 0
    finally:
        codes = children.stop()
    bad = {n: c for n, c in codes.items() if c != 0}
    print(f"stopped: {'all children exited cleanly' if not bad else bad}")
    return status if not bad else max(status, 1)


class StackFailed(RuntimeError):
    """A child died, or the stack did not come up within its bound."""


def _watch(svc: Service, children: Children, seconds: float, began: float) -> int:
    keys: Keys = svc.keys
    poses = svc.subscribe(keys.pose(TRACKER_ID), capacity=4096, decode=schema.decode_pose)
    truths = svc.subscribe(keys.truth("*"), capacity=4096, decode=schema.decode_pose)
    try:
        ready = _wait_ready(svc, children, began)
        print(_setup_line(ready, time.monotonic() - began))
        _wait_tracking(svc, children, poses, began)
        truths.drain()
        return _measure(svc, children, poses, truths, seconds)
    except StackFailed as exc:
        print(f"fusepose demo: {exc}", file=sys.stderr)
        return 1


def _check_children(children: Children) -> None:
    dead = children.failed()
    if dead is not None:
        raise StackFailed(f"the {dead} process exited; its log ends with:\n"
                          f"{children.log_tail(dead)}")


def _wait_ready(svc: Service, children: Children, began: float) -> dict:
    """The tracker's info once it announced itself (set-up done, kernels compiled),
    printing what it is doing every few seconds meanwhile."""
    shown = ""
    while svc.sleep(POLL_S):
        _check_children(children)
        info = _tracker_info(svc)
        if info:
            return info
        step = children.last_line("tracker", "set-up:")
        waited = time.monotonic() - began
        if step and step != shown:
            shown = step
            print(f"{waited:6.1f} s  waiting for the tracker: {step}", flush=True)
        if waited > READY_BOUND_S:
            raise StackFailed(f"the tracker was not ready within {READY_BOUND_S:.0f} s")
    raise ServiceStopped("interrupted")


def _wait_tracking(svc: Service, children: Children, poses, began: float) -> None:
    """Until the first pose in state "tracking" (t0 done)."""
    since = time.monotonic()
    while svc.sleep(POLL_S):
        _check_children(children)
        got = poses.drain()
        if any(d.msg.state == "tracking" for d in got):
            print(f"{time.monotonic() - began:6.1f} s  first tracking pose on "
                  f"{svc.keys.pose(TRACKER_ID)}: measuring", flush=True)
            return
        if time.monotonic() - since > TRACKING_BOUND_S:
            states = Counter(d.msg.state for d in got)
            raise StackFailed(f"no tracking pose within {TRACKING_BOUND_S:.0f} s of the "
                              f"tracker being ready (last second: {dict(states) or 'no poses'})")
    raise ServiceStopped("interrupted")


def _setup_line(info: dict, waited: float) -> str:
    setup = info.get("config", {}).get("setup_s", {})
    warm = info.get("config", {}).get("warm_up", {})
    steps = ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in setup.items())
    return (f"{waited:6.1f} s  tracker ready (set-up: {steps}; warm-up tracked "
            f"{warm.get('frames', 0)} frames, every kernel compiled)")


def _measure(svc: Service, children: Children, poses, truths, seconds: float) -> int:
    console = Console()
    first = tick = time.monotonic()
    start = _tracker_stats(svc)
    while svc.sleep(max(0.0, tick + 1.0 - time.monotonic())):
        now = time.monotonic()
        span, tick = now - tick, now
        _check_children(children)
        print(console.line(now - first, poses.drain(), truths.drain(), span), flush=True)
        if seconds > 0 and now - first >= seconds:
            break
    print(console.summary(time.monotonic() - first))
    print(_tracker_summary(_tracker_stats(svc), start))
    return 0
