"""``fusepose record`` against the real replay -> tracker stack, and its seq-gap rule."""
from __future__ import annotations

import json
import random
import re
import subprocess
import sys
import time
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
import zenoh

from clients.recorder import Recorder, RecorderError, resolve_keys, source_meta
from common.net.service import Delivery
from common.net.transport import Keys, loopback_config
from common.skeleton import JOINTS
from common.sources.replay import ReplaySource
from common.wire import schema
from common.wire.rec_info import REORDER_WINDOW, SeqGaps, summarize
from common.wire.recording import MAX_OBJECT_BYTES, RecordingReader, read_messages
from services import cli
from services.gateway import recording_facts
from stack import HANG_BOUND_S, ROOT, TRACKER, wait_until

RECORD_S = 3.0
# The offline error of the live recording (3 s of the looping 4 s replay, started about a
# second into the clip; the stack's database holds the clip out): measured 31.6 mm, 36.2
# mm over the whole loop.
MEAN_MM_BOUND = 55.0
KILL_AFTER_RECORDS = 200      # about 1 s of depth + truth + pose + imu
IMU_NAMES = ("root", "larm", "rarm", "lleg", "rleg", "head")


def imu_payload(seq: int) -> bytes:
    return schema.encode(schema.ImuBundle("rectest", seq, 1000.0 + seq / 100, IMU_NAMES,
                                          np.tile([1.0, 0.0, 0.0, 0.0], (6, 1)),
                                          np.ones(6, dtype=bool)))


def stats_of(client, name: str) -> dict:
    info = client.info(name)
    return info["stats"] if info else {}


def finish(procs, name: str) -> int:
    """Exit status of a child that ends by itself (--seconds)."""
    proc = procs.procs.pop(name)
    try:
        return proc.wait(timeout=HANG_BOUND_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def wait_for_the_loop_to_restart(stack) -> None:
    """Until the replay loop has just begun the clip again (its truth stream's seq,
    shifted by the frame count each repetition, at one of the first frames).

    Started then, the recorders begin about a second into the clip, and the tracker's
    t0 frames never lie just before the loop's seam, where the person jumps from the
    clip's end back to its start: a stretch starting 0.5 s before the seam tracked at
    76-84 mm (bench/bench_live_start.py, docs/benchmark.md), a known weakness of
    recovering from that jump right after t0, not what this test is about."""
    import queue
    frames = 1 + max(m.seq for _, _, m in read_messages(stack.recording)
                     if isinstance(m, schema.PoseMessage) and m.type == "truth")
    seqs: queue.Queue = queue.Queue()
    with zenoh.open(loopback_config(connect=[stack.port], mode="client",
                                    shared_memory=False)) as session:
        session.declare_subscriber(Keys(stack.prefix).truth("*"), lambda sample: seqs.put(
            schema.decode(sample.payload.to_bytes()).seq))
        deadline = time.monotonic() + HANG_BOUND_S
        while time.monotonic() < deadline:
            try:
                if seqs.get(timeout=1.0) % frames < 3:
                    return
            except queue.Empty:
                continue
    raise AssertionError("the replay's truth stream did not come round to its start")


@pytest.fixture(scope="module")
def recorded(replay_stack, tmp_path_factory):
    """Two recorders of the default keys started together, when the replay loop has
    just restarted: one runs RECORD_S s, the other is killed with SIGKILL mid-stream
    right after its info reply."""
    tmp = tmp_path_factory.mktemp("recorder")
    procs = replay_stack.procs
    wait_for_the_loop_to_restart(replay_stack)
    full, killed = tmp / "full.rec", tmp / "killed.rec"
    procs.start("rec-full", "record", "-o", str(full), "--seconds", str(RECORD_S),
                "--name", "rec-full")
    procs.start("rec-killed", "record", "-o", str(killed), "--name", "rec-killed")
    with replay_stack.client() as client:
        before_kill = wait_until(lambda: (s := stats_of(client, "rec-killed"))
                                 .get("records", 0) >= KILL_AFTER_RECORDS and s)
        victim = procs.procs.pop("rec-killed")
        victim.kill()
        victim.wait()
    assert before_kill, procs.logs_text()
    code = finish(procs, "rec-full")
    return SimpleNamespace(full=full, killed=killed, before_kill=before_kill, code=code,
                           procs=procs)


def test_records_every_stream_without_a_gap(recorded, replay_stack):
    assert recorded.code == 0, recorded.procs.logs_text()
    summary = summarize(recorded.full)
    by_type = {s.type: s for s in summary.streams.values()}
    assert set(by_type) == {"depth", "imu", "truth", "pose"}
    assert f"{replay_stack.prefix}/pose/{TRACKER}" in summary.streams
    for kind in ("depth", "imu", "truth", "pose"):
        s = by_type[kind]
        # The looping replay continues each stream's seq at the seam: nothing is lost.
        assert s.count > 0 and s.missing == s.duplicates == s.out_of_order == 0, (kind, s)
    counters = schema.RejectCounter()
    messages = list(read_messages(recorded.full, counters=counters))
    assert counters.snapshot()["rejected"] == 0 and len(messages) == sum(
        s.count for s in summary.streams.values())
    # One truth per depth frame (the depth gateway sends both; the recorder's start and
    # stop may fall between the two of a frame).
    seqs = {kind: {m.seq for k, _, m in messages if f"/{kind}/" in k} for kind in by_type}
    assert len(seqs["depth"] ^ seqs["truth"]) <= 2
    # The tracker skips frames when the machine is busy (newest wins): a pose belongs to
    # one recorded frame, or to one sent just before the recording began.
    frames = {m.t for k, _, m in messages if "/depth/" in k}
    poses = [m for k, _, m in messages if "/pose/" in k]
    assert all(p.joints == tuple(JOINTS) and p.source == TRACKER for p in poses)
    assert all(p.t in frames for p in poses if p.t >= min(frames))
    assert [p.t for p in poses] == sorted({p.t for p in poses})


def test_meta_has_the_actor_and_what_the_gateways_publish(recorded, replay_stack):
    meta = RecordingReader(recorded.full).meta
    stack_meta = RecordingReader(replay_stack.recording).meta
    assert meta["source"] == "fusepose record" and meta["recorder"] == "rec-full"
    assert meta["prefix"] == replay_stack.prefix
    assert meta["keys"] == [f"{replay_stack.prefix}/{k}" for k in ("depth/*", "imu/*",
                                                                    "truth/*", "pose/*")]
    assert meta["actor"] == stack_meta["actor"] and meta["actor_from"] == "gateway replay-depth"
    assert meta["fps"] == stack_meta["fps"] == 30.0
    services = meta["services"]
    assert {"replay-depth", "replay-imu", TRACKER} <= set(services)
    assert services["replay-depth"]["config"]["recording"] == replay_stack.recording.name
    assert "actor" not in services["replay-imu"]["config"]     # kept once, at the top
    assert "rec-full" not in services


def test_the_summary_is_printed_at_the_end(recorded, replay_stack):
    text = (replay_stack.tmp / "rec-full.log").read_text()
    assert "recorded" in text and "dropped by the recorder" in text
    assert f"{replay_stack.prefix}/imu/body0" in text and "Traceback" not in text


def test_a_killed_recorder_keeps_what_it_had_written(recorded):
    reader = RecordingReader(recorded.killed)
    records = list(reader)                   # readable; at most the last record is cut
    assert len(records) >= recorded.before_kill["records"]
    assert reader.meta["recorder"] == "rec-killed" and "actor" in reader.meta
    full = list(read_messages(recorded.full))
    # Both ran from when the full recorder had every key's first sample (it subscribes
    # to its keys one after another) to the killed one's last record.
    firsts: dict = {}
    for key, t, _ in full:
        firsts.setdefault(key, t)
    t0, t1 = max(firsts.values()), records[-1][1]
    theirs = {(k, m.seq) for k, t, m in full}
    both = {(k, m.seq) for k, t, m in read_messages(recorded.killed) if t0 <= t <= t1}
    # While both ran, the full recording has every sample the killed one has, but those
    # its bounded inbox dropped under load (counted in its summary).
    dropped = int(re.search(r"(\d+) dropped by the recorder",
                            (recorded.procs.logs / "rec-full.log").read_text())[1])
    assert both and len(both - theirs) <= dropped


def test_a_replay_gateway_publishes_its_actor_and_frame_rate(replay_stack):
    meta = RecordingReader(replay_stack.recording).meta
    depth = ReplaySource(replay_stack.recording, ("depth", "truth"), speed=2.0)
    assert recording_facts(depth) == {"actor": meta["actor"], "fps": 2 * meta["fps"]}
    assert recording_facts(ReplaySource(replay_stack.recording, ("imu",))) == \
        {"actor": meta["actor"]}


@pytest.fixture
def router_session(replay_stack):
    conf = loopback_config(connect=[replay_stack.port], mode="client", shared_memory=False)
    with zenoh.open(conf) as session:
        yield session


def test_seq_gaps_and_garbage_in_info_and_in_fusepose_info(replay_stack, router_session, tmp_path):
    prefix, procs = replay_stack.prefix, replay_stack.procs
    gaps_key, junk_key = f"{prefix}/rectest/gaps", f"{prefix}/rectest/junk"
    out = tmp_path / "gaps.rec"
    procs.start("rec-gaps", "record", "-o", str(out), "--keys", "rectest/junk", f"/{gaps_key}",
                "--name", "rec-gaps")
    # Every put below must reach the recorder: BLOCK, as zenoh's default congestion
    # control drops samples when a queue is full (the 100 kB one, on a busy machine) ...
    gaps_pub, junk_pub = (router_session.declare_publisher(
        k, congestion_control=zenoh.CongestionControl.BLOCK) for k in (gaps_key, junk_key))
    # ... and the recorder's subscriptions on both keys must have reached this session
    # through the router (nothing else subscribes to rectest/*).
    assert wait_until(lambda: gaps_pub.matching_status.matching
                      and junk_pub.matching_status.matching), procs.logs_text()
    script = [*range(10), *range(15, 20), 17, 12]
    published = [imu_payload(s) for s in script]
    junk = [b"", b"\xc1 not msgpack", msgpack.packb([1, 2, 3]),
            msgpack.packb({"v": 1, "type": "depth"}), random.Random(0).randbytes(100_000)]
    for payload in published:
        gaps_pub.put(payload)
    for payload in junk:
        junk_pub.put(payload)
    junk_pub.put(imu_payload(0))                          # and a valid one after the junk
    with replay_stack.client() as client:
        stats = wait_until(lambda: (s := stats_of(client, "rec-gaps")).get("keys", {})
                           .get(junk_key, {}).get("records", 0) == len(junk) + 1 and s)
    assert stats, procs.logs_text()
    gaps = stats["keys"][gaps_key]
    assert (gaps["lost"], gaps["duplicates"], gaps["out_of_order"]) == (4, 1, 1)
    assert gaps["records"] == len(published) and gaps["last_seq"] == 19
    assert stats["keys"][junk_key]["rejected"] == len(junk)
    assert set(stats["keys"][junk_key]["reasons"]) == {"not-msgpack", "not-a-map",
                                                       "missing-field"}
    assert procs.stop("rec-gaps") == 0                # survived the junk, stops cleanly

    records = list(RecordingReader(out))
    assert [p for k, _, p in records if k == junk_key] == [*junk, imu_payload(0)]
    assert [p for k, _, p in records if k == gaps_key] == published
    shown = subprocess.run([sys.executable, "-m", "services.cli", "info", str(out)], cwd=ROOT,
                           capture_output=True, text=True, timeout=HANG_BOUND_S)
    assert shown.returncode == 0, shown.stderr
    line = next(x for x in shown.stdout.splitlines() if gaps_key in x and "msgs" in x)
    assert "   4 lost   1 dup   1 late" in line
    assert f"{junk_key}: {len(junk)}" in shown.stdout
    assert "recorded by rec-gaps" in shown.stdout
    assert "actor: 23 joints (gateway replay-depth)" in shown.stdout


def test_a_recording_of_live_streams_tracks_offline(recorded, replay_stack, tmp_path):
    out = tmp_path / "eval.json"
    done = subprocess.run([sys.executable, "-m", "services.cli", "eval", str(recorded.full),
                           "--db", str(replay_stack.db), "--json", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())["sequences"][0]
    depth = next(s for s in summarize(recorded.full).streams.values() if s.type == "depth")
    assert result["frames_total"] == depth.count          # every recorded frame tracked
    assert result["mean_mm"] < MEAN_MM_BOUND


# --- without the network -----------------------------------------------------------------

def reference_gaps(seqs: list[int]) -> tuple[int, int, int]:
    """Lost, duplicates, late by definition (no restarts, gaps within the window)."""
    seen, late, top = set(), 0, None
    for s in seqs:
        if top is not None and s < top and s not in seen:
            late += 1
        seen.add(s)
        top = s if top is None else max(top, s)
    lost = len(set(range(seqs[0], top + 1)) - seen)
    return lost, len(seqs) - len(seen), late


def test_seq_gaps_match_the_definition_on_shuffled_streams():
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(5, 300))
        seqs = [int(s) for s in np.arange(n) if rng.random() > 0.1]
        # The first stays first: SeqGaps, like the reference, counts from the first seen.
        for _ in range(int(rng.integers(0, 5))):          # duplicates of a recent one
            i = int(rng.integers(1, len(seqs)))
            seqs.insert(i, seqs[max(0, i - int(rng.integers(1, 8)))])
        for _ in range(int(rng.integers(0, 5))):          # late ones, a few places on
            i = int(rng.integers(1, len(seqs)))
            seqs.insert(min(len(seqs), i + int(rng.integers(1, 8))), seqs.pop(i))
        gaps = SeqGaps()
        for s in seqs:
            gaps.add(s)
        assert (gaps.lost, gaps.duplicates, gaps.out_of_order) == reference_gaps(seqs), seqs
        assert gaps.restarts == 0 and gaps.count == len(seqs)


def test_a_restarted_sender_and_a_huge_gap():
    gaps = SeqGaps()
    for s in [*range(300), *range(50)]:
        gaps.add(s)
    assert (gaps.restarts, gaps.lost, gaps.duplicates, gaps.highest) == (1, 0, 0, 49)
    gaps.add(10**12)
    assert gaps.lost == 10**12 - 50 and len(gaps._missing) <= REORDER_WINDOW
    gaps.add(10**12 - 3)
    assert (gaps.lost, gaps.out_of_order) == (10**12 - 51, 1)


def test_key_expressions_relative_absolute_and_overlapping():
    keys = Keys("fp")
    assert resolve_keys(["depth/*", "/other/x", "fp/pose/trk"], keys) == \
        ["fp/depth/*", "other/x", "fp/pose/trk"]
    with pytest.raises(RecorderError, match="overlap"):
        resolve_keys(["imu/*", "**"], keys)
    with pytest.raises(RecorderError, match="--keys 'a\\*b'"):
        resolve_keys(["a*b"], keys)


@pytest.mark.parametrize("argv, message", [
    (["--keys", "depth//x"], "--keys 'depth//x'"),
    (["--seconds", "0"], "--seconds must be > 0"),
    (["-o", "/nonexistent-folder/x.rec"], "does not exist"),
    (["--actor-from", "missing.rec"], "--actor-from"),
    (["--name", "a/b"], "--name 'a/b'"),
])
def test_bad_options_exit_2_with_one_line(tmp_path, capsys, argv, message):
    if "-o" not in argv:
        argv = [*argv, "-o", str(tmp_path / "x.rec")]
    assert cli.main(["record", *argv, "--no-multicast-scouting"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fusepose record: ") and message in err and "\n" not in err
    assert not (tmp_path / "x.rec").exists()


def test_actor_file_is_checked(tmp_path, capsys):
    bad = tmp_path / "actor.json"
    bad.write_text(json.dumps({"joints": ["Hips"], "parents": [-1], "offsets": [[0, 0, 0]]}))
    assert cli.main(["record", "-o", str(tmp_path / "x.rec"), "--actor", str(bad)]) == 2
    assert "actor skeleton of the file actor.json" in capsys.readouterr().err


def test_a_payload_too_large_to_read_back_is_counted_not_written(tmp_path):
    svc = SimpleNamespace(rejects=schema.RejectCounter(), inboxes=[])
    recorder = Recorder(tmp_path / "big.rec", svc, {"actor": {}, "services": {"g": {}}})
    t = time.time()
    recorder.record([Delivery("fp/x", imu_payload(0), t),
                     Delivery("fp/x", bytes(MAX_OBJECT_BYTES), t),
                     Delivery("fp/x", imu_payload(1), t + 0.01)])
    recorder.close()
    kept = [p for _, _, p in RecordingReader(tmp_path / "big.rec")]
    assert kept == [imu_payload(0), imu_payload(1)]
    stats = recorder.stats()["keys"]["fp/x"]
    assert (stats["records"], stats["rejected"]) == (2, 1)
    assert stats["reasons"] == {"too-large-to-record": 1}


def test_source_meta_takes_the_actor_of_a_depth_gateway_then_a_tracker():
    skel = {"joints": ["Hips"], "parents": [-1], "offsets": [[0.0, 0.0, 0.0]]}
    other = {**skel, "offsets": [[0.0, 1.0, 0.0]]}
    tracker = {"kind": "tracker", "host": "h", "config": {"actor_skeleton": other}}
    imu = {"kind": "gateway", "host": "h", "config": {"gateway": "imu", "actor": other}}
    depth = {"kind": "gateway", "host": "h", "config": {"gateway": "depth", "actor": skel,
                                                          "fps": 30}}
    meta = source_meta({"trk": tracker, "gwi": imu, "gwd": depth})
    assert meta["actor"] == skel and meta["actor_from"] == "gateway gwd" and meta["fps"] == 30.0
    meta = source_meta({"trk": tracker})          # a tracker before any gateway
    assert meta["actor"] == other and meta["actor_from"] == "tracker trk"
    assert "actor_skeleton" not in meta["services"]["trk"]["config"]
    assert "actor" not in source_meta({"x": {"kind": "vmc", "config": {}}})
