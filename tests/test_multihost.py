"""The stack across four "hosts" (network namespaces, tests/netns.py), as real
processes (``python -m services.cli ...`` under ``ip netns exec``):

    sensor host  ── both synthetic gateways ──┐
    tracker host ── the tracker ──────────────┤ router host: fusepose router
    client host  ── recorder, VMC bridge, ───┘ (and IP forwarding between the links)
                    probe (PoseClient; VMC receiver)

Every process is a zenoh client of the router at ``tcp/10.79.0.1:7447``,
multicast and shared memory off (the namespaces share /dev/shm, which zenoh
would otherwise use), with a short lease (``LEASE_MS``) on every process so a
silent link cut is noticed within about a second.  One scenario runs once
(module fixture) and the tests check what it saw:

1. steady state: every pose reaches the client host, one per depth frame;
   capture → receipt latency at the client (all hosts share this machine's
   clock, so the figure is exact; printed, not judged);
2. the sensor host's link is cut for ``CUT_S`` and restored: liveliness seen
   from the client host loses both gateways during the cut and gets them
   back; tracking, the recording and the VMC stream resume by themselves,
   and the recording shows the gap;
3. the gateways restart with their host's clock 0.5 s ahead (libfaketime):
   the tracker's per-stream clock offsets take it up and the poses are
   tracked against truth as before.

Figures are printed (``pytest -s``) and recorded in docs/reliability.md; the checks
are invariants (order, completeness, causality), not rates or latencies.

Run as a script, this file is the client host's probe:
``python tests/test_multihost.py probe [zenoh options]`` answers JSON
requests on stdin (see ``probe_main``).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

import netns
from common import config
from common.tracker.database import PoseDatabase
from common.tracker.metrics import joint_errors
from common.wire.recording import read_messages
from stack import (CALIBRATED_BOUND_S, HANG_BOUND_S, STACK_DB_CLIPS, TRACKER, Processes,
                   wait_until)

ROOT = Path(__file__).resolve().parent.parent
HOSTS = ("sensor", "tracker", "client")
PORT = 7447
LEASE_MS = 1000       # zenoh lease on every process; keep-alives go out every lease/4
CUT_S = 3.0           # how long the sensor host's link stays down
WINDOW_S = 4.0        # poses watched in each steady phase
SKEW_S = 0.5          # the sensor host's clock error in phase 3
# The median joint error of the poses tracked in a steady phase (the database holds the
# tracked clip out; a phase is any 4 s of the looping clip): measured 16-33 mm in six
# phases, 18-38 mm over every 4 s of the clip tracked offline.
ERROR_BOUND_MM = 55.0
RECOVERY_BOUND_S = 20.0   # a bound on a hang after the link returns, not a performance figure
VMC_PORT = 39539
RECORDED = ("pose/*", "imu/*")   # small streams; the IMU bundles' seq shows the gap
EVERYONE = {"router", TRACKER, "gwd", "gwi", "rec", "vmc"}   # services with a token
GATEWAYS = {"gwd": ("gateway", "depth", "--source", "synthetic", "--name", "gwd"),
            "gwi": ("gateway", "imu", "--source", "synthetic", "--name", "gwi")}


def zenoh_opts(prefix: str) -> list[str]:
    """What every process of the test gets: no multicast, no shared memory, short lease."""
    return ["--prefix", prefix, "--no-multicast-scouting",
            "--cfg", "transport/shared_memory/enabled:false",
            "--cfg", f"transport/link/tx/lease:{LEASE_MS}"]


def client_opts(prefix: str) -> list[str]:
    return [*zenoh_opts(prefix), "--mode", "client", "--connect",
            f"tcp/{netns.ROUTER_ADDR}:{PORT}"]


class HostProcesses(Processes):
    """``stack.Processes`` whose children run on a host of ``hosts``, with
    ``env`` (e.g. ``netns.faketime_env``) set for them."""

    def __init__(self, logs: Path, hosts: netns.Net, net: list[str]):
        super().__init__(logs, net)
        self.hosts = hosts

    def start(self, name: str, *argv: str, host: str, net: list[str] | None = None,
              env: dict[str, str] | None = None) -> subprocess.Popen:
        env_argv = ["env", *(f"{k}={v}" for k, v in env.items())] if env else []
        command = self.hosts.argv(host, *env_argv, sys.executable, "-m", "services.cli", *argv,
                                  *(self.net if net is None else net))
        with open(self.logs / f"{name}.log", "a") as log:
            proc = subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        return proc


class Probe:
    """The probe child on a host: ask it questions (see ``probe_main``)."""

    def __init__(self, hosts: netns.Net, host: str, argv: list[str], log: Path):
        self._log = open(log, "a")
        self.proc = subprocess.Popen(hosts.argv(host, sys.executable, __file__, "probe", *argv),
                                     cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._log, text=True)
        self._lock = threading.Lock()

    def ask(self, cmd: str, **kwargs):
        """The answer to one request (see ``probe_main``)."""
        with self._lock:
            self.proc.stdin.write(json.dumps({"cmd": cmd, **kwargs}) + "\n")
            self.proc.stdin.flush()
            line = self.proc.stdout.readline()
        if not line:
            raise AssertionError(f"the probe ended (exit {self.proc.poll()}) "
                                 f"before answering {cmd}")
        return json.loads(line)["answer"]

    def alive(self) -> set[str]:
        return set(self.ask("alive"))

    def poses(self, since: float = 0.0, positions: bool = False) -> list[dict]:
        """Poses received from ``since`` on (with their joint positions if asked)."""
        return self.ask("poses", since=since, positions=positions)

    def close(self) -> int:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=HANG_BOUND_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()
        self._log.close()
        return self.proc.returncode


# --- the harness ----------------------------------------------------------------------------

def need_netns() -> None:
    reason = netns.unavailable()
    if reason:
        pytest.skip(reason)


def test_namespaces_of_a_dead_run_are_removed_and_ours_go_at_the_end():
    need_netns()
    gone = subprocess.Popen(["true"])
    gone.wait()                                      # a pid no process has now
    stale = f"{netns.NAME_PREFIX}{gone.pid}-0-sensor"
    netns.ip("netns", "add", stale)
    try:
        assert stale in netns.remove_stale() and stale not in netns.namespaces()
    finally:
        subprocess.run(["ip", "netns", "del", stale], capture_output=True)
    with netns.Net(["a", "b"]) as net:
        made = {net.ns("a"), net.ns("b"), net.ns(netns.ROUTER)}
        assert made <= netns.namespaces()
        assert not netns.remove_stale()               # a live run's namespaces stay
        route = ("-n", net.ns("a"), "route", "get", netns.ROUTER_ADDR)
        assert "dev eth0" in netns.ip(*route)
        net.cut("a")
        with pytest.raises(netns.NetnsError, match="Network is unreachable"):
            netns.ip(*route)
        net.restore("a")
        assert "dev eth0" in netns.ip(*route)
    assert not made & netns.namespaces()


# --- the scenario ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def hosts():
    need_netns()
    netns.remove_stale()
    with netns.Net(HOSTS) as net:
        yield net


@pytest.fixture(scope="module")
def scenario(hosts, tmp_path_factory):
    try:
        skewed = netns.faketime_env(SKEW_S)
    except netns.NetnsError as exc:
        pytest.fail(f"{exc}; make test installs it")
    tmp = tmp_path_factory.mktemp("multihost")
    db = PoseDatabase.build(config.data_dir(), clips=STACK_DB_CLIPS, progress=False).save(
        tmp / "db.npz")
    prefix = f"fpmh{os.getpid()}"
    procs = HostProcesses(tmp, hosts, client_opts(prefix))
    seen: dict = {"prefix": prefix, "recording": tmp / "client.rec"}
    probe = None
    try:
        procs.start("router", "router", "--listen", f"tcp/{netns.ROUTER_ADDR}:{PORT}",
                    host=netns.ROUTER, net=zenoh_opts(prefix))
        probe = Probe(hosts, "client", [*client_opts(prefix), "--vmc-port", str(VMC_PORT)],
                      tmp / "probe.log")
        procs.start("recorder", "record", "-o", str(seen["recording"]), "--name", "rec",
                    "--keys", *RECORDED, host="client")
        procs.start("vmc", "vmc", "--host", "127.0.0.1", "--port", str(VMC_PORT), host="client")
        procs.start("tracker", "tracker", "--id", TRACKER, "--db", str(db), host="tracker")
        for name, argv in GATEWAYS.items():
            procs.start(name, *argv, host="sensor")
        seen.update(_steady(probe))
        seen.update(_link_cut(hosts, probe))
        seen.update(_clock_skew(procs, probe, skewed))
        seen["poses"] = probe.poses(positions=True)
        seen["vmc"] = probe.ask("vmc")
        seen["recorder_info"] = probe.ask("info", name="rec")
        seen["vmc_info"] = probe.ask("info", name="vmc")
        seen["truth"] = {round(t, 6): pos for t, pos in probe.ask("truth")}
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{procs.logs_text()}\n{(tmp / 'probe.log').read_text()}") \
            from None
    finally:
        seen["probe_exit"] = probe.close() if probe else None
        procs.stop_all()
    seen["codes"] = procs.codes
    return seen


def _first_tracking(probe: Probe, since: float,
                    timeout: float = RECOVERY_BOUND_S * 2) -> dict | None:
    """The first tracking pose received after ``since`` (None within ``timeout``)."""
    def hit():
        return next((p for p in probe.poses(since) if p["state"] == "tracking"), None)
    return wait_until(hit, timeout=timeout, step=0.1)


def _steady(probe: Probe) -> dict:
    first = _first_tracking(probe, 0.0, CALIBRATED_BOUND_S)   # the tracker has no actor
    assert first, "no tracking pose reached the client host"
    t0 = time.time() + 0.5
    time.sleep(WINDOW_S + 0.5)
    return {"window": (t0, t0 + WINDOW_S), "alive_before": _everyone_alive(probe),
            "info_before": probe.ask("info", name=TRACKER)}


def _everyone_alive(probe: Probe) -> set[str] | None:
    # A liveliness query now and then answers nothing at all: ask until all are there.
    return wait_until(lambda: (names := probe.alive()) >= EVERYONE and names)


def _link_cut(hosts: netns.Net, probe: Probe) -> dict:
    seen = {"cut_at": time.time()}
    hosts.cut("sensor")
    time.sleep(CUT_S)
    seen["restored_at"] = time.time()
    hosts.restore("sensor")
    first = _first_tracking(probe, seen["restored_at"])
    assert first, "tracking did not resume after the link came back"
    seen["tracking_after_s"] = first["t_recv"] - seen["restored_at"]
    time.sleep(2.0)   # tracking again for a while
    seen["alive_after"] = _everyone_alive(probe)
    seen["liveliness"] = probe.ask("liveliness")
    return seen


def _clock_skew(procs: HostProcesses, probe: Probe, skewed: dict[str, str]) -> dict:
    seen = {"skew_stop": time.time()}
    for name in GATEWAYS:
        procs.stop(name)
    seen["skew_restart"] = time.time()
    for name, argv in GATEWAYS.items():
        procs.start(name, *argv, host="sensor", env=skewed)
    first = _first_tracking(probe, seen["skew_restart"])
    assert first, "no tracking pose from the gateways with the skewed clock"
    t0 = time.time() + 1.0
    time.sleep(WINDOW_S + 1.0)
    seen["skew_window"] = (t0, t0 + WINDOW_S)
    seen["info_skew"] = probe.ask("info", name=TRACKER)
    return seen


# --- helpers for the checks --------------------------------------------------------------------

def window_poses(seen: dict, window: tuple[float, float]) -> list[dict]:
    return [p for p in seen["poses"] if window[0] <= p["t_recv"] < window[1]]


def errors_mm(seen: dict, poses: list[dict]) -> np.ndarray:
    """Per tracked pose with a truth: its median joint error (mm, 16 evaluation joints)."""
    matched = [p for p in poses if p["state"] == "tracking" and round(p["t"], 6) in seen["truth"]]
    assert matched, "no tracked pose matches a truth message by t"
    tracked = np.array([p["position"] for p in matched]).reshape(len(matched), -1, 3)
    truth = np.array([seen["truth"][round(p["t"], 6)] for p in matched]).reshape(tracked.shape)
    cam, _ = joint_errors(tracked, truth)
    return np.median(cam, axis=1) * 1e3


def report(what: str, *, tag: str = "multihost", **figures) -> None:
    """Print a measured figure (``pytest -s`` shows them)."""
    print(f"\n[{tag}] {what}: " + ", ".join(f"{k} {v}" for k, v in figures.items()))


# --- the checks -------------------------------------------------------------------------------

def one_pose_per_frame(seen: dict, got: list[dict]) -> None:
    """Every pose of ``got`` arrived (consecutive seqs), each of its own depth frame (its
    t is a truth message's, and no two share one)."""
    seqs = [p["seq"] for p in got]
    assert got and seqs == list(range(seqs[0], seqs[0] + len(seqs))), "poses lost on the way"
    stamps = [round(p["t"], 6) for p in got]
    assert set(stamps) <= set(seen["truth"]) and stamps == sorted(set(stamps))


def test_poses_reach_the_client_host_one_per_frame(scenario):
    got = window_poses(scenario, scenario["window"])
    states = Counter(p["state"] for p in got)
    report("steady", rate_hz=round(len(got) / WINDOW_S, 1), states=dict(states))
    # The tracker's rate is the CPU's (2 shared cores); the network owes every pose it
    # published.
    one_pose_per_frame(scenario, got)
    assert states["tracking"] >= 0.9 * len(got), states
    info = scenario["info_before"]
    assert info["zenoh"]["shared_memory"] is False and info["zenoh"]["mode"] == "client"


def test_capture_to_client_latency_is_measured(scenario):
    got = window_poses(scenario, scenario["window"])
    lat = np.array([p["t_recv"] - p["t"] for p in got]) * 1e3
    p50, p99 = np.percentile(lat, [50, 99])
    report("capture -> client host", n=len(lat), p50_ms=round(p50, 1), p99_ms=round(p99, 1),
           max_ms=round(lat.max(), 1))
    # One clock for every namespace: the figure is a true latency, so it is positive.
    assert lat.min() > 0.0


def test_tracking_quality_across_hosts(scenario):
    err = errors_mm(scenario, window_poses(scenario, scenario["window"]))
    report("error against truth", frames=len(err), median_mm=round(float(np.median(err)), 1))
    assert np.median(err) < ERROR_BOUND_MM


def test_liveliness_shows_the_cut_off_gateways_gone_then_back(scenario):
    s = scenario
    assert s["alive_before"] and s["alive_after"], "not every service answered liveliness"
    cut, restored = s["cut_at"], s["restored_at"]
    events = [(t, kind, name) for t, kind, name in s["liveliness"] if t >= cut]
    gone = {name: t - cut for t, kind, name in events if kind == "DELETE" and t < restored}
    # Zenoh may announce a token again that never went (its liveliness is not
    # deduplicated across re-routing); only a PUT after a DELETE is a comeback.
    back = {name: t - restored for t, kind, name in events
            if kind == "PUT" and t >= restored and name in gone}
    repeated = sorted({name for t, kind, name in events if kind == "PUT" and name not in gone})
    report("link cut", gone_after_s={k: round(v, 2) for k, v in sorted(gone.items())},
           back_after_s={k: round(v, 2) for k, v in sorted(back.items())},
           announced_again=repeated, tracking_after_s=round(s["tracking_after_s"], 2))
    # Exactly the cut-off host's services went, within about a lease, and came back.
    assert set(gone) == {"gwd", "gwi"}, events
    assert all(LEASE_MS / 1e3 * 0.5 < t < CUT_S for t in gone.values()), gone
    assert set(back) == {"gwd", "gwi"}, events


def test_tracking_resumes_by_itself_after_the_link_cut(scenario):
    s = scenario
    during = [p for p in s["poses"]
              if s["cut_at"] + LEASE_MS / 1e3 + 0.5 <= p["t_recv"] < s["restored_at"]]
    # Cut off from its sensors the tracker sends "lost" heartbeats (stamped when sent), and
    # they keep reaching the client during the cut, every one of them: the sensor host's
    # dead links hold nobody else up.
    delays = [p["t_recv"] - p["t"] for p in during]
    report("heartbeats during the cut", n=len(during),
           max_delay_ms=round(max(delays) * 1e3) if delays else None)
    assert during and {p["state"] for p in during} == {"lost"}
    assert all(p["t"] >= s["cut_at"] for p in during)          # sent during the cut
    after = [p for p in s["poses"]
             if s["restored_at"] + s["tracking_after_s"] + 1.0 <= p["t_recv"] < s["skew_stop"]]
    states = Counter(p["state"] for p in after)
    report("after the cut", states=dict(states))
    assert after and states["tracking"] >= 0.8 * len(after), states
    seqs = [p["seq"] for p in s["poses"]]
    assert seqs == sorted(seqs)


def test_gateways_with_a_skewed_clock_are_still_tracked(scenario):
    s = scenario
    got = window_poses(s, s["skew_window"])
    states = Counter(p["state"] for p in got)
    # The frames' stamps come from the skewed clock: the client gets them 0.5 s "early",
    # less the latency (the fastest frame shows the skew best; without the skew every
    # frame would arrive after its stamp).
    ahead = max(p["t"] - p["t_recv"] for p in got)
    err = errors_mm(s, got)
    offsets = s["info_skew"]["stats"]["clock_offsets"]
    report("sensor clock +0.5 s", rate_hz=round(len(got) / WINDOW_S, 1), states=dict(states),
           stamps_ahead_ms=round(ahead * 1e3, 1), median_error_mm=round(float(np.median(err)), 1),
           tracker_offsets_ms={k.rsplit("/", 2)[-2]: v["offset_ms"] for k, v in offsets.items()})
    # The fastest frame's latency is positive and far below the skew.
    assert 0.0 < ahead < SKEW_S, ahead
    one_pose_per_frame(s, got)
    assert states["tracking"] >= 0.9 * len(got), states
    assert np.median(err) < ERROR_BOUND_MM
    for key, clock in offsets.items():
        # offset = -skew + the stream's latency floor (positive, far below the skew)
        assert -SKEW_S < clock["offset_ms"] / 1e3 < -SKEW_S / 2, (key, clock)


def test_the_recording_on_the_client_host_stays_readable_and_shows_the_gap(scenario):
    s = scenario
    imu_key = f"{s['prefix']}/imu/body0"
    recv, seqs = {"pose": [], "imu": []}, {"pose": [], "imu": []}
    for key, t_recv, msg in read_messages(s["recording"]):
        recv[key.split("/")[-2]].append(t_recv)
        seqs[key.split("/")[-2]].append(msg.seq)
    imu = np.array(recv["imu"])
    around_cut = imu[(imu > s["cut_at"] - 1.0) & (imu < s["skew_stop"])]
    gap_at = int(np.argmax(np.diff(around_cut)))
    gap = around_cut[gap_at + 1] - around_cut[gap_at]
    stats = s["recorder_info"]["stats"]["keys"][imu_key]
    report("recording", poses=len(recv["pose"]), imu_bundles=len(imu),
           imu_gap_s=round(float(gap), 2), recorder_lost=stats["lost"],
           recorder_restarts=stats["restarts"])
    # The longest silence of the IMU stream is the cut: nothing crossed it for at least
    # the cut less a lease, and the recording went on after it.
    assert CUT_S - LEASE_MS / 1e3 <= gap, gap
    assert around_cut[-1] > s["restored_at"] + s["tracking_after_s"]
    # The bundles sent during the cut are missing from the recording's seqs, and the
    # recorder counted them lost.
    first = np.flatnonzero(imu == around_cut[0])[0]
    before, after = seqs["imu"][first + gap_at], seqs["imu"][first + gap_at + 1]
    assert after - before - 1 > 0 and stats["lost"] >= after - before - 1, (before, after)
    # The cut was on the sensor host only: the recorder lost no pose.
    assert seqs["pose"] == list(range(seqs["pose"][0], seqs["pose"][0] + len(seqs["pose"])))


def test_the_vmc_stream_resumes_after_the_link_cut(scenario):
    s = scenario
    vmc = np.array(s["vmc"])
    resumed = s["restored_at"] + s["tracking_after_s"]
    figures = {}
    for what, (t0, t1) in (("before", s["window"]), ("after_cut", (resumed, s["skew_stop"]))):
        frames = int(((vmc >= t0) & (vmc < t1)).sum())
        poses = len(window_poses(s, (t0, t1)))
        figures[what] = (frames, poses)
        report(f"VMC frames {what}", hz=round(frames / (t1 - t0), 1), frames=frames,
               poses_at_the_probe=poses)
    # The bridge sent frames before the cut and again after it; every pose it took is a
    # frame sent or a skip it counted (one may be between the two counts).
    assert all(frames > 0 and poses > 0 for frames, poses in figures.values()), figures
    bridge = s["vmc_info"]["stats"]
    skipped = bridge["skipped_rate"] + bridge["other_tracker"] + bridge["unusable"]
    assert 0 <= bridge["poses_in"] - bridge["frames_sent"] - skipped <= 1, bridge
    assert len(vmc) <= bridge["frames_sent"]


def test_every_process_exits_0(scenario):
    codes = scenario["codes"]
    assert codes == {"gwd": [0, 0], "gwi": [0, 0], "tracker": [0], "vmc": [0], "recorder": [0],
                     "router": [0]}, codes
    assert scenario["probe_exit"] == 0


# --- the probe (a child process on the client host) ---------------------------------------------

class ProbeServer:
    """What the probe keeps and answers (see ``probe_main``); zenoh's callbacks and
    the collecting threads append, the main thread answers."""

    def __init__(self, session, client, keys, udp: socket.socket | None):
        import zenoh
        self.session, self.client, self.keys, self.udp = session, client, keys, udp
        self.poses: list[dict] = []
        self.truth: list[bytes] = []
        self.liveliness: list[tuple] = []
        self.vmc: list[float] = []
        session.declare_subscriber(keys.truth("*"),
                                   lambda s: self.truth.append(s.payload.to_bytes()))
        session.liveliness().declare_subscriber(
            keys.alive("*"), history=True, handler=lambda s: self.liveliness.append(
                (time.time(), "PUT" if s.kind == zenoh.SampleKind.PUT else "DELETE",
                 keys.name_of(s.key_expr))))
        for loop in (self._collect_poses, self._receive_vmc)[: 2 if udp else 1]:
            threading.Thread(target=loop, daemon=True).start()

    def _collect_poses(self) -> None:
        for p in self.client.poses():
            self.poses.append({"t_recv": p.t_recv, "t": p.t, "seq": p.seq, "state": p.state,
                               "lookup": p.lookup, "position": p.positions.ravel().tolist()})

    def _receive_vmc(self) -> None:
        while True:
            if b"/VMC/Ext/Root/Pos" in self.udp.recv(65536):   # a pose frame, not a heartbeat
                self.vmc.append(time.time())

    def answer(self, request: dict):
        from common.wire import schema
        from common.net.transport import alive_services, query_json
        cmd = request["cmd"]
        if cmd == "alive":
            return sorted(alive_services(self.session, self.keys))
        if cmd == "info":
            key = self.keys.info(request["name"])
            return query_json(self.session, key, timeout=3.0).get(key)
        if cmd == "poses":
            keep = request["positions"]
            return [p if keep else {k: v for k, v in p.items() if k != "position"}
                    for p in list(self.poses) if p["t_recv"] >= request["since"]]
        if cmd == "truth":
            msgs = [schema.decode_pose(b) for b in list(self.truth)]
            return [[m.t, m.position.ravel().tolist()] for m in msgs]
        if cmd in ("liveliness", "vmc"):
            return list(getattr(self, cmd))
        raise ValueError(f"unknown request {cmd!r}")


def probe_main(argv: list[str]) -> int:
    """Answers one JSON request per stdin line with ``{"answer": ...}`` on stdout,
    until the end of stdin: ``alive`` (names with a liveliness token now),
    ``info`` (``name``: its info reply or null), ``poses`` (those received from
    ``since`` on: receive time, stamp, seq, state, lookup, and the joint
    positions if ``positions``), ``truth`` (every truth message: [t,
    positions]), ``liveliness`` (every token PUT or DELETE: [receive time,
    kind, name]), ``vmc`` (receive times of the VMC pose frames that came to
    UDP ``--vmc-port`` on 127.0.0.1)."""
    from clients.api import PoseClient
    from common.net.transport import Keys, add_zenoh_args, config_from_args, open_session
    parser = add_zenoh_args(argparse.ArgumentParser())
    parser.add_argument("--vmc-port", type=int, help="listen for VMC frames on this UDP port")
    args = parser.parse_args(argv)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if args.vmc_port:
        udp.bind(("127.0.0.1", args.vmc_port))
    with udp, open_session(config_from_args(args)) as session, \
            PoseClient.from_args(args) as client:
        server = ProbeServer(session, client, Keys(args.prefix), udp if args.vmc_port else None)
        for line in sys.stdin:
            print(json.dumps({"answer": server.answer(json.loads(line))}), flush=True)
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["probe"]:
        sys.exit(probe_main(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} probe [zenoh options]")
