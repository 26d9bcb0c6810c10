"""The Python client API against a real replay → tracker stack over zenoh."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from clients.api import PoseClient
from common.net.transport import TransportError
from common.skeleton import JOINTS, PARENTS
from common.wire import schema
from stack import HANG_BOUND_S, TRACKER, wait_until


def test_poses_yields_every_pose_in_order_with_the_skeleton(replay_stack):
    with replay_stack.client() as client:
        got = []
        for pose in client.poses(timeout=HANG_BOUND_S):
            got.append(pose)
            if len(got) == 20:
                break
    seqs = [p.seq for p in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == 20
    pose = got[-1]
    assert pose.tracker == TRACKER and pose.joints == tuple(JOINTS)
    assert pose.parents.tolist() == list(PARENTS)
    assert pose.positions.shape == (23, 3) and pose.rotations.shape == (23, 4)
    np.testing.assert_allclose(np.linalg.norm(pose.rotations, axis=1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(pose.position_of("Head"), pose.positions[JOINTS.index("Head")])
    assert 1.0 < pose.position_of("Hips")[2] < 5.0     # a person in front of the camera
    assert set(pose.visibility) <= {"larm", "rarm", "lleg", "rleg", "body"}
    assert pose.state in schema.STATES and pose.lookup in schema.LOOKUPS
    assert pose.latency > 0.0           # received after its capture (one clock)
    with pytest.raises(KeyError, match="no joint 'Tail'"):
        pose.position_of("Tail")


def test_latest_skips_to_the_newest_and_counts_what_overflowed(replay_stack):
    with replay_stack.client(buffer=4) as client:
        first = client.latest(timeout=HANG_BOUND_S)
        before = client.stats()["dropped"]
        # Until 10 poses came more than the buffer holds: it dropped its 10 oldest.
        overflowed = wait_until(lambda: client.stats()["dropped"] >= before + 10)
        newest = client.latest(timeout=HANG_BOUND_S)
        after = client.latest(timeout=HANG_BOUND_S)
        stats = client.stats()
    assert overflowed and stats["rejected"] == 0
    # The poses come in order, none lost on the way: the 4 kept are the newest 4 of at
    # least 14 after the first, and latest() returned the newest of them.
    assert newest.seq >= first.seq + 14
    assert after.seq > newest.seq              # nothing older was left queued


def test_trackers_info_and_calibrate(replay_stack):
    with replay_stack.client() as client:
        assert client.trackers() == [TRACKER]
        info = client.info(TRACKER)
        assert info["kind"] == "tracker" and info["stats"]["frames_tracked"] > 0
        assert client.info("nobody") is None
        assert client.calibrate(TRACKER)["recalibrated"] is True


def test_a_tracker_filter_and_an_unknown_tracker_gets_nothing(replay_stack):
    with replay_stack.client(tracker="other") as client:
        assert client.latest(timeout=1.0) is None
    with replay_stack.client(tracker=TRACKER) as client:
        assert client.latest(timeout=HANG_BOUND_S).tracker == TRACKER


def test_close_ends_a_waiting_iteration_from_another_thread(replay_stack):
    client = replay_stack.client(tracker="other")
    ended = threading.Event()

    def consume():
        for _ in client.poses():
            pass
        ended.set()

    threading.Thread(target=consume, daemon=True).start()
    time.sleep(0.3)
    client.close()
    assert ended.wait(5.0)
    client.close()                          # idempotent
    assert client.closed


def test_bad_options_raise_a_readable_error():
    with pytest.raises(TransportError, match="bad endpoint"):
        PoseClient(connect=["localhost"])
    with pytest.raises(TransportError, match="tracker name"):
        PoseClient(tracker="a/b", multicast=False)


def test_the_skeleton_is_known_before_any_pose():
    joints, parents = PoseClient.skeleton()
    assert joints[0] == "Hips" and len(joints) == len(parents) == 23 and parents[0] == -1


def test_a_tracker_tracks_only_the_camera_it_is_given(replay_stack):
    """--camera/--body pick one person's sensors under a shared prefix (DESIGN §4 ids)."""
    procs = replay_stack.procs
    mine = ("trk-cam", "--camera", "kinect0", "--body", "body0")
    other = ("trk-none", "--camera", "kinect9", "--body", "body9")
    for name, *options in (mine, other):
        procs.start(name, "tracker", "--id", name, *options, "--db", str(replay_stack.db),
                    "--actor-from", str(replay_stack.recording))
    try:
        with replay_stack.client() as client:
            tracked = wait_until(lambda: (client.info("trk-cam", timeout=0.5) or {}).get(
                "stats", {}).get("frames_tracked", 0) > 30, timeout=2 * HANG_BOUND_S)
            assert tracked, procs.logs_text()
            info = wait_until(lambda: client.info("trk-none", timeout=0.5))
            assert info["stats"]["frames_tracked"] == 0
            assert info["config"]["camera"] == "kinect9"
    finally:
        for name, *_ in (mine, other):
            procs.stop(name)
