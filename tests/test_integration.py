"""The networked stack as real processes on loopback: ``fusepose router``, the
tracker, both synthetic gateways and a subscriber in this process, every one a
zenoh client of the router (explicit tcp/127.0.0.1 endpoint, multicast off,
shared memory off so frames cross real TCP links as between hosts).

One scenario runs once (``stack``) and the tests check what it saw: the
tracker is started first and picks the gateways up when they appear; every
depth frame is tracked or counted as dropped, the newest one winning, and
every pose reaches the client in order; stopping the depth gateway gives
``imu_only`` poses, restarting it ``tracking`` again; stopping the IMU
gateway leaves depth-only poses; the info and calibrate queryables answer;
every process exits 0 on SIGTERM.  Nothing here depends on the machine's
speed (rates and latencies are bench/soak.py's figures).
"""
from __future__ import annotations

import os
import threading
import time
from collections import Counter

import msgpack
import numpy as np
import pytest
import zenoh

from common import config
from common.net.transport import (Keys, alive_services, free_port, loopback_args, loopback_config,
                                  query_json)
from common.tracker.database import PoseDatabase
from common.wire import schema
from stack import (CALIBRATED_BOUND_S, HANG_BOUND_S, STACK_DB_CLIPS as DB_CLIPS, TRACKER,
                   Processes, wait_until)

WINDOW_S = 4.0        # poses watched while everything runs
IMU_GONE_S = 0.5      # a frame this long after the IMU gateway stopped has no reading near it


class Poses:
    """A client session of the router keeping every pose with its receive time, and
    the stamp of every depth frame (``frames``: (seq, t) per gateway run)."""

    def __init__(self, port: int, prefix: str):
        self.keys = Keys(prefix)
        self.config = loopback_config(connect=[port], mode="client", shared_memory=False)
        self._got: list[tuple[float, bytes]] = []
        self.frames: list[tuple[int, float]] = []
        self._lock = threading.Lock()

    def __enter__(self):
        self.session = zenoh.open(self.config).__enter__()
        self.session.declare_subscriber(self.keys.pose(TRACKER), self._add)
        self.session.declare_subscriber(self.keys.depth("*"), self._add_frame)
        return self

    def __exit__(self, *exc):
        self.session.__exit__(*exc)

    def _add(self, sample) -> None:
        with self._lock:
            self._got.append((time.time(), sample.payload.to_bytes()))

    def _add_frame(self, sample) -> None:
        m = msgpack.unpackb(sample.payload.to_bytes())
        with self._lock:
            self.frames.append((m["seq"], m["t"]))

    def between(self, since: float, until: float = np.inf) -> list[tuple[float, schema.Message]]:
        with self._lock:
            got = list(self._got)
        return [(t, schema.decode_pose(p)) for t, p in got if since <= t < until]

    def wait_for(self, since: float, state: str, timeout: float = HANG_BOUND_S) -> float | None:
        """Receive time of the first pose in ``state`` received after ``since``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            hit = next((t for t, m in self.between(since) if m.state == state), None)
            if hit is not None:
                return hit
            time.sleep(0.05)
        return None

    def query(self, key: str) -> dict:
        return query_json(self.session, key, timeout=5.0).get(key)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("integration")
    db = PoseDatabase.build(config.data_dir(), clips=DB_CLIPS, progress=False).save(tmp / "db.npz")
    port, prefix = free_port(), f"fpit{os.getpid()}"
    client = ["--prefix", prefix, *loopback_args(connect=[port], mode="client",
                                                  shared_memory=False)]
    procs = Processes(tmp, client)
    seen: dict = {}
    procs.start("router", "router", net=["--prefix", prefix, *loopback_args(
        listen=port, shared_memory=False)])
    procs.start("tracker", "tracker", "--id", TRACKER, "--db", str(db))
    try:
        with Poses(port, prefix) as poses:
            seen.update(_scenario(procs, poses))
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{procs.logs_text()}") from None
    finally:
        procs.stop_all()
    seen["codes"] = procs.codes
    return seen, poses


def _scenario(procs: Processes, poses: Poses) -> dict:
    keys, seen = poses.keys, {}
    # The tracker first: it must pick up gateways that appear later.
    seen["info_before"] = wait_until(lambda: poses.query(keys.info(TRACKER)))
    assert seen["info_before"], "the tracker never answered its info queryable"
    seen["alive"] = alive_services(poses.session, keys)
    depth = ("gateway", "depth", "--source", "synthetic", "--name", "gwd")
    procs.start("depth", *depth)
    procs.start("imu", "gateway", "imu", "--source", "synthetic", "--name", "gwi")
    assert poses.wait_for(0.0, "tracking", CALIBRATED_BOUND_S), "no pose in state tracking"

    t0 = time.time() + 0.5
    time.sleep(WINDOW_S + 0.5)
    seen["window"] = (t0, t0 + WINDOW_S)
    seen["info"] = poses.query(keys.info(TRACKER))

    seen["depth_stopped"] = (time.time(), procs.stop("depth"))
    seen["imu_only_at"] = poses.wait_for(seen["depth_stopped"][0], "imu_only", timeout=10.0)
    assert seen["imu_only_at"], "no imu_only pose after the depth gateway stopped"
    # An imu_only pose comes only with no depth frame queued: every frame of the first
    # depth gateway is behind the tracker, and its counters are final for them.
    seen["info_imu_only"] = poses.query(keys.info(TRACKER))
    seen["first_frames"] = list(poses.frames)
    time.sleep(1.5)

    seen["depth_restarted"] = time.time()
    procs.start("depth", *depth)
    seen["tracking_again_at"] = poses.wait_for(seen["depth_restarted"], "tracking")
    assert seen["tracking_again_at"], "no tracking pose after the depth gateway restarted"
    time.sleep(0.5)

    seen["imu_stopped"] = (time.time(), procs.stop("imu"))
    time.sleep(2.5)
    seen["end"] = time.time()
    seen["calibrate"] = poses.query(keys.calibrate(TRACKER))
    seen["info_end"] = poses.query(keys.info(TRACKER))
    return seen


def test_tracker_is_alive_before_any_gateway_and_picks_them_up(stack):
    seen, _ = stack
    assert TRACKER in seen["alive"]
    assert seen["info_before"]["stats"]["frames_tracked"] == 0
    assert seen["info"]["stats"]["frames_tracked"] > 0


def frame_poses(poses: Poses, frames: list[tuple[int, float]], until: float = np.inf):
    """The poses received before ``until`` that belong to one of ``frames`` (by t)."""
    stamps = {t for _, t in frames}
    return [m for _, m in poses.between(0.0, until) if m.t in stamps]


def test_every_frame_is_tracked_or_dropped_and_every_pose_arrives(stack):
    seen, poses = stack
    info = seen["info_imu_only"]
    frames = seen["first_frames"]
    # This client got the frames the gateway sent in order, as many as the tracker
    # (reliable links; a late gateway skips frames, so their seqs may jump).
    seqs = [s for s, _ in frames]
    assert seqs == sorted(set(seqs))
    depth = next(v for k, v in info["inputs"].items() if "/depth/" in k)
    s = info["stats"]
    assert depth["received"] == len(frames) > 0
    assert depth["received"] == (s["frames_tracked"] + s["frames_dropped"]
                                 + s["pipeline_errors"] + s["rejected"]), (depth, s)
    # Every pose the tracker published reached the client, in order; one per tracked frame.
    got = [m for _, m in poses.between(0.0, seen["imu_only_at"])]
    assert [m.seq for m in got] == list(range(len(got)))
    assert len(frame_poses(poses, frames, seen["imu_only_at"])) == s["frames_tracked"]
    window = [m for _, m in poses.between(*seen["window"])]
    assert window and Counter(m.state for m in window)["tracking"] >= 0.9 * len(window)


def test_the_newest_frame_wins(stack):
    """Newest wins, never a queue: the tracker holds one frame per camera, the frames it
    tracked come in capture order, and the last frame sent, which nothing newer
    replaced, is tracked."""
    seen, poses = stack
    depth = next(v for k, v in seen["info_imu_only"]["inputs"].items() if "/depth/" in k)
    assert depth["per_key"] is True and depth["queued"] == 0
    tracked = [m.t for m in frame_poses(poses, seen["first_frames"], seen["imu_only_at"])]
    assert tracked == sorted(set(tracked))
    assert tracked[-1] == seen["first_frames"][-1][1]


def test_imu_only_while_the_depth_gateway_is_stopped(stack):
    seen, poses = stack
    _, code = seen["depth_stopped"]
    assert code == 0
    # From the first imu_only pose to the restart: IMU poses only, never of an older bundle.
    during = poses.between(seen["imu_only_at"], seen["depth_restarted"])
    assert {(m.state, m.lookup) for _, m in during} == {("imu_only", "inertial")}
    stamps = [m.t for _, m in during]
    assert len(during) > 1 and stamps == sorted(stamps)
    stats = seen["info_end"]["stats"]
    assert stats["states"]["imu_only"] >= len(during)


def test_tracking_again_after_the_depth_gateway_restarts(stack):
    seen, poses = stack
    after = poses.between(seen["tracking_again_at"], seen["imu_stopped"][0])
    assert after and Counter(m.state for _, m in after)["tracking"] >= 0.8 * len(after)
    first = next(m for _, m in poses.between(seen["depth_restarted"]) if m.state == "tracking")
    assert first.t > seen["depth_restarted"]     # a frame of the new gateway


def test_depth_only_poses_continue_when_the_imu_gateway_stops(stack):
    seen, poses = stack
    stopped, code = seen["imu_stopped"]
    assert code == 0
    # Poses of frames captured when no IMU reading was left: depth frames still tracked.
    got = [(t, m) for t, m in poses.between(stopped, seen["end"]) if m.t > stopped + IMU_GONE_S]
    stamps = {t for _, t in poses.frames}
    assert got and all(m.t in stamps for _, m in got)
    lookups = Counter(m.lookup for _, m in got)
    # No IMU reading anywhere; a frame with too few extrema for the optical lookup is lost.
    assert set(lookups) <= {"optical", "none"} and lookups["optical"] >= 0.8 * len(got), lookups
    assert "imu_only" not in {m.state for _, m in got}


def test_info_queryable_answers_with_the_counters(stack):
    seen, _ = stack
    info = seen["info"]
    assert info["kind"] == "tracker" and info["name"] == TRACKER
    assert info["zenoh"]["shared_memory"] is False
    s = info["stats"]
    assert s["state"] == "tracking" and s["pose_rate_hz"] > 0
    assert s["frames_tracked"] > 0 and s["frames_dropped"] >= 0 and s["rejected"] == 0
    assert s["imu_bundles"] > 0 and s["capture_to_publish"]["n"] > 0
    assert {"segment", "lookup", "optimize"} <= set(s["stages_ms"])
    keys = set(s["clock_offsets"])
    assert any("/depth/" in k for k in keys) and any("/imu/" in k for k in keys)
    assert sum(s["lookup_share"].values()) == pytest.approx(1.0)
    assert s["process"]["rss_mb"] > 0
    # The depth gateway restarted: its stream's clock started afresh after the silence.
    end = seen["info_end"]["stats"]
    depth_key = next(k for k in keys if "/depth/" in k)
    assert end["clock_offsets"][depth_key]["resets"] == 1
    assert end["frames_tracked"] > s["frames_tracked"]


def test_started_without_an_actor_it_calibrates_then_tracks_the_estimate(stack):
    seen, poses = stack
    assert seen["info_before"]["stats"]["state"] == "calibrating"
    assert seen["info_before"]["config"]["actor"].startswith("estimate")
    cal = seen["info"]["stats"]["calibration"]
    assert cal["state"] == "done" and cal["estimate"]["frames"] >= 4, cal
    assert seen["info"]["stats"]["actor_skeleton"] == cal["estimate"]["actor_skeleton"]
    tracked = [m.state for _, m in poses.between(0.0) if m.state != "lost"]
    assert tracked[0] == "init" and "tracking" in tracked   # the template's poses first


def test_calibrate_queryable_reinitialises(stack):
    seen, _ = stack
    assert seen["calibrate"]["recalibrated"] is True
    assert seen["info_end"]["stats"]["calibrations"] == 1


def test_every_process_exits_0_on_sigterm(stack):
    seen, _ = stack
    assert seen["codes"] == {"depth": [0, 0], "imu": [0], "tracker": [0], "router": [0]}
