"""The tracker service without the network: clock-offset estimation
(common.tracker.clock) on simulated streams, and the per-message logic
(common.tracker.live.LiveTracker) on a synthesised recording of the demo clip,
with a small pose database."""
from __future__ import annotations

import dataclasses
import json
import time
import threading
from collections import Counter

import numpy as np
import pytest

from common.sensors import IMU_NAMES
from common import config
from common.motion import load_motion
from common.tracker.clock import ClockOffset, ClockSettings, StreamClocks
from common.tracker.database import PoseDatabase
from common.tracker.drift import DriftParams
from common.tracker.pipeline import TrackerSettings
from common.tracker.metrics import joint_errors
from common.wire import schema
from common.wire.recording import read_messages
from services import cli
from common.config import DEFAULT_CLIP, resolve_bvh
from common.sim.synthesis import synthesize
from common.tracker.factory import tracker_factory
from common.tracker.live import LiveSettings, LiveTracker
from services.tracker import CalibrationRequests, load_actor
from stack import STACK_DB_CLIPS

# --- clock offsets -----------------------------------------------------------------------------

FLOOR = 0.0005   # the simulated link's latency floor (s)


def stream(offset: float, seconds: float = 20.0, rate: float = 100.0, seed: int = 0,
           drift_ppm: float = 0.0, t_start: float = 1.7e9):
    """(t_sent on the sender's clock, t_recv on ours, true send time on ours): a sender
    whose clock reads ``offset`` s behind ours, latency = floor + exponential jitter
    (mean 4 ms) with a 5 % tail of 20-80 ms stalls."""
    rng = np.random.default_rng(seed)
    true = t_start + np.arange(int(seconds * rate)) / rate
    latency = FLOOR + rng.exponential(0.004, true.size)
    stalls = rng.random(true.size) < 0.05
    latency[stalls] += rng.uniform(0.02, 0.08, stalls.sum())
    sent = true - offset + drift_ppm * 1e-6 * (true - t_start)
    return sent, true + latency, true


def run(clock: ClockOffset, sent, recv) -> np.ndarray:
    return np.array([clock.update(s, r) for s, r in zip(sent, recv)])


@pytest.mark.parametrize("offset", [0.0, 0.8, -1.0, 0.0123])
def test_known_offset_is_recovered_within_a_millisecond(offset):
    sent, recv, _ = stream(offset)
    clock = ClockOffset()
    run(clock, sent, recv)
    # The estimate is offset + latency floor: one-way stamps cannot split the two.
    assert clock.estimate == pytest.approx(offset + FLOOR, abs=1e-3)


def test_mapped_stamps_are_never_in_the_future_and_close_to_capture():
    sent, recv, true = stream(0.8, seed=1)
    mapped = run(ClockOffset(), sent, recv)
    assert np.all(mapped <= recv + 1e-12)
    settled = slice(100, None)   # after the first second
    assert np.abs(mapped[settled] - true[settled]).max() < 3e-3


def test_a_stall_burst_does_not_move_the_estimate():
    """A consumer that holds the GIL receives a burst of late samples at once."""
    sent, recv, _ = stream(0.3, seed=2)
    recv = recv.copy()
    recv[1000:1100] = recv[1100]          # one second of samples delivered together, late
    est = run(ClockOffset(), sent, recv) - sent
    assert np.abs(est[1000:1200] - (0.3 + FLOOR)).max() < 2e-3


def test_a_drifting_sender_clock_is_followed():
    for drift in (200.0, -200.0):   # 12 ms a minute, either way
        sent, recv, true = stream(0.5, seconds=60.0, drift_ppm=drift, seed=3)
        est = run(ClockOffset(), sent, recv) - sent
        offset = true - sent
        assert np.ptp(offset) > 0.01
        assert np.abs(est[-1000:] - (offset[-1000:] + FLOOR)).max() < 2e-3, drift


def test_a_sender_clock_step_forward_is_taken_at_once():
    sent, recv, _ = stream(0.0, seed=4)
    sent = sent.copy()
    sent[1000:] += 0.6                    # the sender's clock jumps 0.6 s ahead
    est = run(ClockOffset(), sent, recv) - sent
    assert est[1010:] == pytest.approx(-0.6 + FLOOR, abs=2e-3)


def test_a_restarted_sender_on_another_clock_starts_afresh():
    a_sent, a_recv, _ = stream(0.0, seconds=10.0, seed=5)
    b_sent, b_recv, _ = stream(-0.9, seconds=10.0, seed=6, t_start=a_recv[-1] + 3.0)
    clock = ClockOffset()
    run(clock, a_sent, a_recv)
    # 0.9 s *behind* would only show once the window forgot the old minimum; the
    # silence of a restart (> stale_s) resets the estimate instead.
    est = run(clock, b_sent, b_recv) - b_sent
    assert clock.resets == 1
    assert est[50:] == pytest.approx(-0.9 + FLOOR, abs=3e-3)


def test_without_a_restart_a_backward_step_is_seen_after_the_window():
    sent, recv, _ = stream(0.0, seconds=20.0, seed=7)
    sent = sent.copy()
    sent[500:] -= 0.3                      # the clock steps back 0.3 s at 5 s
    est = run(ClockOffset(ClockSettings(window_s=5.0)), sent, recv) - sent
    assert est[600] == pytest.approx(FLOOR, abs=2e-3)          # still the old minimum
    assert est[1200:] == pytest.approx(0.3 + FLOOR, abs=2e-3)  # a window (5 s) later: the new one


def test_stream_clocks_keep_one_estimate_per_key():
    clocks = StreamClocks()
    for key, offset in (("fp/depth/kinect0", 0.25), ("fp/imu/body0", -0.4)):
        sent, recv, _ = stream(offset, seconds=5.0)
        for s, r in zip(sent, recv):
            clocks.observe(key, s, r)
    snap = clocks.snapshot()
    assert snap["fp/depth/kinect0"]["offset_ms"] == pytest.approx(250.5, abs=1.0)
    assert snap["fp/imu/body0"]["offset_ms"] == pytest.approx(-399.5, abs=1.0)
    assert snap["fp/imu/body0"]["samples"] == 500
    assert clocks.estimate("fp/none") is None


def test_bad_clock_settings_and_samples_are_refused():
    with pytest.raises(ValueError, match="window_s"):
        ClockSettings(window_s=0)
    with pytest.raises(ValueError, match="finite"):
        ClockOffset().update(float("nan"), 1.0)


# --- the live tracker on a recording -------------------------------------------------------------
# The database is the stack's (tests/stack.py), which holds the tracked clip out; the
# error bounds below are about 1.5 times what was measured with it.

IMU_SHIFT_S = 0.9   # an IMU host whose clock runs this far ahead (beyond the IMU buffer)


@pytest.fixture(scope="module")
def data():
    return config.data_dir()


@pytest.fixture(scope="module")
def recording(tmp_path_factory, data):
    out = tmp_path_factory.mktemp("trk") / "demo.rec"
    synthesize(resolve_bvh(DEFAULT_CLIP, data), out, data=data, seed=1, seconds=3.0,
               show_progress=False)
    return out


@pytest.fixture(scope="module")
def messages(recording):
    return list(read_messages(recording))


@pytest.fixture(scope="module")
def small_db(tmp_path_factory, data):
    db = PoseDatabase.build(data, clips=STACK_DB_CLIPS, progress=False)
    return db, db.save(tmp_path_factory.mktemp("db") / "small.npz")


@pytest.fixture(scope="module")
def make_tracker(small_db, data):
    actor = load_motion(resolve_bvh(DEFAULT_CLIP, data)).skeleton
    return tracker_factory(actor, small_db[0], "hdb", data)


def feed(live: LiveTracker, messages, *, depth=True, imu=True, imu_shift=0.0):
    """Messages in recording order; the poses of the depth frames and the truth by t."""
    poses, truth = [], {}
    for key, t_recv, msg in messages:
        if isinstance(msg, schema.ImuBundle):
            if imu:
                live.on_imu(key, dataclasses.replace(msg, t=msg.t + imu_shift), t_recv)
        elif isinstance(msg, schema.DepthFrame):
            if depth:
                poses.append(live.on_depth(key, msg, t_recv))
        else:
            truth[round(msg.t, 6)] = msg
    return poses, truth


def errors_mm(poses, truth) -> np.ndarray:
    poses = [p for p in poses if round(p.t, 6) in truth]
    cam, _ = joint_errors(np.stack([p.position for p in poses]),
                          np.stack([truth[round(p.t, 6)].position for p in poses]))
    return cam.mean(axis=1) * 1e3


@pytest.fixture(scope="module")
def tracked(make_tracker, messages):
    live = LiveTracker("trk", make_tracker)
    poses, truth = feed(live, messages)
    return live, poses, truth


def test_tracks_the_recording_and_publishes_one_pose_per_frame(tracked, messages):
    live, poses, truth = tracked
    frames = [m for _, _, m in messages if isinstance(m, schema.DepthFrame)]
    assert [p.t for p in poses] == [f.t for f in frames]        # the sender's capture stamps
    assert [p.seq for p in poses] == list(range(len(frames)))
    assert all(p.source == "trk" and p.type == "pose" for p in poses)
    states = Counter(p.state for p in poses)
    assert states["tracking"] >= 0.7 * len(poses), states
    assert poses[0].state == "init"
    assert Counter(p.lookup for p in poses)["inertial"] > 0
    assert np.median(errors_mm(poses, truth)) < 55.0     # measured 36.1 mm
    for p in poses:   # a pose survives the wire
        assert schema.decode_pose(schema.encode(p)).seq == p.seq


def test_info_counts_what_happened(tracked, messages):
    live, poses, _ = tracked
    info = json.loads(json.dumps(live.info()))   # JSON-ready as the queryable sends it
    n_imu = sum(isinstance(m, schema.ImuBundle) for _, _, m in messages)
    assert info["frames_tracked"] == info["poses"] == len(poses)
    assert info["imu_bundles"] == n_imu
    assert sum(info["states"].values()) == len(poses)
    assert sum(info["lookup_share"].values()) == pytest.approx(1.0)
    assert {"segment", "extrema", "lookup", "optimize"} <= set(info["stages_ms"])
    assert all(v["mean_ms"] > 0 and v["p95_ms"] >= 0 for v in info["stages_ms"].values())
    offsets = info["clock_offsets"]
    # The recording's constant transport: depth 4 ms, IMU 2 ms (common/sim/rig.py).
    assert offsets["fusepose/depth/kinect0"]["offset_ms"] == pytest.approx(4.0, abs=0.01)
    assert offsets["fusepose/imu/body0"]["offset_ms"] == pytest.approx(2.0, abs=0.01)
    assert info["state"] == poses[-1].state
    assert info["process"]["rss_mb"] > 0
    assert info["imu_heading_offsets_deg"] is None   # the drift correction is opt-in
    way = info["frame_way_ms"]                        # every tracked frame's steps
    assert set(way) == {"capture_to_receive", "receive_to_start", "tracking"}
    assert all(w["n"] == len(poses) for w in way.values())


def test_the_encode_and_put_step_is_timed_once_per_tracked_frame(make_tracker, messages):
    live = LiveTracker("trk", make_tracker)
    key, t_recv, frame = next(m for m in messages if isinstance(m[2], schema.DepthFrame))
    live.sent(t_recv)                                  # nothing tracked yet: nothing timed
    assert "encode_and_put" not in live.info()["frame_way_ms"]
    live.on_depth(key, frame, t_recv)
    live.sent(time.time())
    live.sent(time.time())                             # a second call has no frame to time
    assert live.info()["frame_way_ms"]["encode_and_put"]["n"] == 1


def test_the_drift_correction_reports_its_offsets(small_db, data, messages):
    """With --drift-correction (TrackerSettings.drift) the info has each IMU's heading
    offset: moved from 0 on the limbs the fit sees, never on the root and head."""
    actor = load_motion(resolve_bvh(DEFAULT_CLIP, data)).skeleton
    make = tracker_factory(actor, small_db[0], "hdbi", data, TrackerSettings(drift=DriftParams()))
    live = LiveTracker("trk", make)
    feed(live, messages)
    heading = live.info()["imu_heading_offsets_deg"]
    assert set(heading) == set(IMU_NAMES)
    assert heading["root"] == heading["head"] == 0.0
    assert any(heading[n] != 0.0 for n in ("larm", "rarm", "lleg", "rleg"))
    assert max(abs(v) for v in heading.values()) < 20.0, str(heading)


@pytest.mark.parametrize("silent", ["root", "rleg"])
def test_a_silent_sensor_keeps_tracking_and_is_named(make_tracker, messages, tracked, silent):
    """One IMU reported failed in every bundle (as the gateway's --drop-sensor does):
    t0 aligns on the others, the frames are tracked with them (state "tracking", the
    inertial lookup in use, never depth-only after t0), and poses and info name it."""
    from services.eval import silenced
    _, full, _ = tracked
    quiet = [(k, r, silenced(m, frozenset([silent])) if isinstance(m, schema.ImuBundle) else m)
             for k, r, m in messages]
    live = LiveTracker("trk", make_tracker)
    poses, truth = feed(live, quiet)
    after_t0 = poses[next(i for i, p in enumerate(poses) if p.state == "tracking"):]
    assert {p.state for p in after_t0} == {"tracking"}
    assert Counter(p.lookup for p in after_t0)["inertial"] > 0
    assert Counter(p.state for p in poses)["tracking"] >= 0.7 * len(poses)
    # Before the first IMU bundle arrives a frame has no reading at all.
    missing = Counter(p.imu_missing for p in poses)
    assert set(missing) <= {(silent,), IMU_NAMES} and missing[(silent,)] >= 0.9 * len(poses)
    assert poses[-1].imu_missing == (silent,)
    assert schema.decode_pose(schema.encode(poses[-1])).imu_missing == (silent,)
    assert live.info()["imu_missing"] == [silent]
    # Its error stays near the full set's (measured 36.1 mm with all six).
    assert np.median(errors_mm(poses, truth)) < 1.3 * np.median(errors_mm(full, truth)) + 5.0


def test_a_root_sensor_going_silent_hands_over_to_the_stand_in(make_tracker, messages, tracked):
    """The root IMU's battery dies half-way: the lower legs and the head, whose offsets
    to the Hips were learnt while it reported, give the trunk's heading from then on."""
    from services.eval import silenced
    _, full, truth = tracked
    bundles = [m.t for _, _, m in messages if isinstance(m, schema.ImuBundle)]
    dies = bundles[len(bundles) // 2]
    quiet = [(k, r, silenced(m, frozenset(["root"]))
              if isinstance(m, schema.ImuBundle) and m.t >= dies else m)
             for k, r, m in messages]
    live = LiveTracker("trk", make_tracker)
    poses, _ = feed(live, quiet)
    after = [p for p in poses if p.t > dies + 0.1]
    assert after and {p.state for p in after} == {"tracking"}
    assert all(p.imu_missing == ("root",) for p in after)
    assert set(live.session.tracker.stand_in.offsets) == {"lleg", "rleg", "head"}
    same = [p for p in full if p.t > dies + 0.1]
    assert np.median(errors_mm(after, truth)) < 1.3 * np.median(errors_mm(same, truth)) + 5.0


def test_an_imu_host_clock_ahead_is_mapped_back_before_pairing(make_tracker, messages, tracked):
    _, reference, _ = tracked
    shifted, _ = feed(LiveTracker("trk", make_tracker), messages, imu_shift=IMU_SHIFT_S)
    assert [p.lookup for p in shifted] == [p.lookup for p in reference]
    assert [p.state for p in shifted] == [p.state for p in reference]
    assert max(np.abs(a.position - b.position).max() for a, b in zip(shifted, reference)) < 1e-4
    # Control: pairing on the raw stamps finds no IMU reading near any frame.
    trusting = LiveTracker("trk", make_tracker, LiveSettings(trust_clocks=True))
    raw, _ = feed(trusting, messages, imu_shift=IMU_SHIFT_S)
    assert {p.lookup for p in raw} == {"optical"} and "tracking" not in {p.state for p in raw}


def test_without_depth_imu_only_poses_then_lost(make_tracker, messages):
    live = LiveTracker("trk", make_tracker)
    cut = messages[0][1] + 2.0
    poses, truth = feed(live, [m for m in messages if m[1] < cut])
    assert poses[-1].state == "tracking"
    last_depth = max(r for _, r, m in messages if r < cut and isinstance(m, schema.DepthFrame))
    held_root = poses[-1].position[0]
    idle = []
    for key, t_recv, msg in messages:
        if t_recv >= cut and isinstance(msg, schema.ImuBundle):
            live.on_imu(key, msg, t_recv)
            got = live.idle(t_recv)
            if got is not None:
                idle.append((t_recv, got))
    assert idle and all(t > last_depth + LiveSettings.depth_timeout_s for t, _ in idle)
    span = idle[-1][0] - idle[0][0]
    assert len(idle) == pytest.approx(1 + span * LiveSettings.imu_only_hz, abs=1.5)
    assert {(p.state, p.lookup) for _, p in idle} == {("imu_only", "inertial")}
    for _, p in idle:
        np.testing.assert_allclose(p.position[0], held_root)    # root held, no depth
    # The IMUs still give the pose: root-relative error against the nearest truth.
    times = np.array(sorted(truth))
    rel = []
    for _, p in idle:
        t = times[np.argmin(np.abs(times - p.t))]
        _, r = joint_errors(p.position[None], truth[t].position[None])
        rel.append(r.mean() * 1e3)
    assert np.median(rel) < 65.0, rel                    # measured 43.2 mm
    assert [p.seq for _, p in idle] == list(range(len(poses), len(poses) + len(idle)))
    # IMUs silent too: "lost", at the heartbeat rate.
    end = messages[-1][1]
    lost = [live.idle(end + dt) for dt in np.arange(0.3, 2.3, 0.05)]
    lost = [p for p in lost if p is not None]
    assert len(lost) == 4 and {(p.state, p.lookup) for p in lost} == {("lost", "none")}


def test_recalibrate_goes_back_to_init_then_aligns_again(make_tracker, messages):
    live = LiveTracker("trk", make_tracker)
    half = messages[0][1] + 1.5
    before, _ = feed(live, [m for m in messages if m[1] < half])
    assert before[-1].state == "tracking"
    live.recalibrate()
    after, _ = feed(live, [m for m in messages if m[1] >= half])
    assert after[0].state == "init"
    assert after[-1].state == "tracking"
    assert live.info()["calibrations"] == 1


def test_depth_only_when_imu_readings_are_missing(make_tracker, messages):
    live = LiveTracker("trk", make_tracker)
    poses, truth = feed(live, messages[: len(messages) // 2], imu=False)
    assert {p.lookup for p in poses} == {"optical"}
    assert "lost" not in {p.state for p in poses}
    assert np.median(errors_mm(poses, truth)) < 52.0     # measured 34.4 mm


def test_a_camera_with_other_intrinsics_gets_its_own_tracker(make_tracker, messages):
    live = LiveTracker("trk", make_tracker)
    key, t_recv, frame = next(m for m in messages if isinstance(m[2], schema.DepthFrame))
    other = dataclasses.replace(frame, fx=frame.fx * 1.1)
    live.on_depth(key, other, t_recv)
    assert live.info()["tracker_rebuilds"] == 1
    assert live.tracker.segmenter is not None and live.intrinsics.fx == other.fx


def test_calibration_requests_are_answered_once_the_main_loop_acted():
    requests, replies = CalibrationRequests(wait_s=5.0), []
    asking = threading.Thread(target=lambda: replies.append(requests.answer()))
    asking.start()

    class Live:
        calls = 0

        def recalibrate(self):
            Live.calls += 1
    while asking.is_alive():
        requests.serve(Live())
        asking.join(0.01)
    assert replies[0]["recalibrated"] is True and Live.calls == 1
    assert CalibrationRequests(wait_s=0.05).answer()["recalibrated"] is False


# --- command line -------------------------------------------------------------------------------

def test_actor_from_a_file_a_recording_or_a_clip_and_none_without(tmp_path, data, recording):
    skeleton = load_motion(resolve_bvh(DEFAULT_CLIP, data)).skeleton
    path = tmp_path / "actor.json"
    path.write_text(json.dumps(skeleton.to_meta()))
    parser = cli._build_parser()
    for argv in (["--actor", str(path)], ["--actor-from", str(recording)],
                 ["--actor-clip", DEFAULT_CLIP]):
        args = parser.parse_args(["tracker", *argv])
        actor, _ = load_actor(args, data)
        np.testing.assert_allclose(actor.offsets, skeleton.offsets, atol=1e-6)
    # no option: the tracker calibrates the actor from the sensors
    assert load_actor(parser.parse_args(["tracker"]), data) == (
        None, "estimate (calibrated from the sensors)")


@pytest.mark.parametrize("argv, message", [
    (["--actor", "{tmp}/missing.json"], "no such file"),
    (["--actor", "{tmp}/garbage.json"], "not JSON"),
    (["--actor", "{tmp}/wrong.json"], "Skeleton.to_meta"),
    (["--actor-from", "{tmp}/garbage.json"], "actor-from"),
    (["--db", "{tmp}/missing.npz"], "no pose database"),
    (["--id", "a/b"], "one key chunk"),
    (["--depth-timeout", "0"], "depth timeout"),
    (["--connect", "tcp/nowhere"], "bad endpoint"),
    (["--data", "{tmp}"], "no mocap/"),
])
def test_bad_options_exit_2_with_a_message(tmp_path, small_db, capsys, argv, message):
    (tmp_path / "garbage.json").write_text("{not json")
    (tmp_path / "wrong.json").write_text(json.dumps({"joints": ["Hips"], "offsets": [[0, 0, 0]]}))
    argv = [a.format(tmp=tmp_path) for a in argv]
    if "--db" not in argv:
        argv += ["--db", str(small_db[1])]
    assert cli.main(["tracker", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fusepose tracker: ") and message in err, err
    with pytest.raises(SystemExit) as exc:
        cli.main(["tracker", "--variant", "nope"])
    assert exc.value.code == 2


# --- the demo's pieces ---------------------------------------------------------------------------

def test_demo_console_matches_poses_with_truth_by_t(tracked):
    from common.net.service import Delivery
    from services.demo import Console
    _, poses, truth = tracked
    last = poses[-30:]
    console = Console()
    line = console.line(1.0, [Delivery("p", b"", p.t + 0.02, p) for p in last],
                        [Delivery("t", b"", t, m) for t, m in truth.items()], 1.0)
    assert "30.0 poses/s" in line and "p50  20.0 p95  20.0 ms" in line, line
    assert f"error {np.mean(errors_mm(last, truth)):4.0f} mm" in line, line
    assert "tracking" in line
    unmatched = dataclasses.replace(last[0], t=last[0].t + 123.0)
    assert "error    - mm" in console.line(2.0, [Delivery("p", b"", 0.0, unmatched)], [], 1.0)


def test_demo_child_command_lines_parse(tmp_path, data):
    from services.demo import _child_argv
    ports = {"view": 7001, "depth": 7002, "imu": 7003, "tracker": 7004}
    parser = cli._build_parser()
    for name, argv in _child_argv(ports, data, tmp_path / "db.npz").items():
        args = parser.parse_args(argv)
        assert args.command == ("tracker" if name == "tracker" else "gateway")
        assert args.zenoh_listen == [f"tcp/127.0.0.1:{ports[name]}"]
        assert sorted(args.zenoh_connect) == sorted(f"tcp/127.0.0.1:{p}" for n, p in ports.items()
                                                    if n != name)
        assert args.zenoh_no_multicast


def test_a_frame_the_pipeline_refuses_is_counted_and_the_next_one_tracked(make_tracker,
                                                                          messages):
    from common.tracker.energy import EnergyError

    live = LiveTracker("trk", make_tracker)
    frames = [(k, m, t) for k, t, m in messages if isinstance(m, schema.DepthFrame)][:2]
    live.on_depth(*frames[0])                       # builds the tracker for this camera
    process = live.tracker.process

    def refuse(*args):
        live.tracker.process = process              # only this frame
        raise EnergyError("no surface vertices for the extrema to match")

    live.tracker.process = refuse
    assert live.on_depth(*frames[1]) is None
    info = live.info()
    assert info["pipeline_errors"] == 1 and "EnergyError" in info["last_pipeline_error"]
    assert live.on_depth(*frames[1]) is not None
