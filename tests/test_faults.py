"""The fast part of the fault matrix (bench/fault_matrix.py) as tests.

A stack of its own (the shared replay stack must not be killed; only its
recording and pose database are used): router, depth and IMU gateways
replaying the recording in a loop, in step, the tracker and ``fusepose
record``, every one a zenoh client of the router on loopback, and a
PoseClient receiving the poses.  In turn: the tracker started before the
gateways; one IMU reporting failed; the tracker killed with SIGKILL and
restarted; the router killed and restarted (every client reconnects by
itself); the recorder killed and restarted (its file holds every record its
info reported).  Each scenario checks that nothing else crashed, that it
recovered (a tracking pose of new data) and that the recording reads back.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from common.sensors import IMU_NAMES
from common.wire import schema
from services.gateway import silenced
from stack import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import fault_matrix as fm  # noqa: E402  (bench/ is not a package)

SETTLE_S = 0.5


@pytest.fixture(scope="module")
def matrix(replay_stack, tmp_path_factory):
    stack = fm.Stack(tmp_path_factory.mktemp("faults"), replay_stack.recording, replay_stack.db)
    stack.settle_s = SETTLE_S
    lines = []
    try:
        stack.open()
        results = {r.name: r for r in fm.run_matrix(stack, fm.FAST, out=lines.append)}
    finally:
        shutdown = fm.shutdown(stack)
    print("\n".join(lines))
    return results, shutdown, fm.final_check(stack), stack


@pytest.mark.parametrize("name", [s.__name__ for s in fm.FAST])
def test_the_stack_recovers(matrix, name):
    results, _, _, stack = matrix
    assert name in results, "skipped: an earlier scenario left the stack not tracking"
    r = results[name]
    assert r.passed, f"{r.line()}\n{stack.procs.logs_text()}"
    assert r.recovery_s is not None and r.recording == "readable"


def test_one_dead_imu_keeps_tracking_on_the_other_five(matrix):
    # The scenario's own check: every pose from 0.5 s on "tracking" and naming the dead
    # sensor; here, that the five still took part (Eq. 8 chose the inertial hit at times).
    seen = matrix[0]["one_imu_silent"].figures["dead_sensor"]
    assert seen[("tracking", "optical")] + seen[("tracking", "inertial")] \
        >= 0.8 * sum(seen.values()), seen


def test_the_killed_recorder_kept_what_it_had_written(matrix):
    f = matrix[0]["kill_recorder"].figures
    # The official reader and the one that followed the file while it grew agree.
    assert f["killed_records"] == f["read_while_written"] >= f["reported"] > 0, f


def test_every_recording_reads_back_and_every_process_stops_cleanly(matrix):
    _, shutdown, finals, stack = matrix
    assert len(finals) == 2 and all(r.passed for r in finals), [r.line() for r in finals]
    assert shutdown.passed, shutdown.line()


def test_a_dropped_sensor_reports_failed_and_nothing_else_changes():
    quats = np.tile([0.5, 0.5, 0.5, 0.5], (len(IMU_NAMES), 1))
    ok = np.array([name != "head" for name in IMU_NAMES])
    bundle = schema.ImuBundle("body0", 7, 12.5, IMU_NAMES, quats, ok)
    out = schema.decode_imu(silenced(schema.encode(bundle), frozenset({fm.DEAD_SENSOR})))
    assert out.ok.tolist() == [n not in (fm.DEAD_SENSOR, "head") for n in IMU_NAMES]
    np.testing.assert_array_equal(out.quat[out.ok], bundle.quat[out.ok])
    assert (out.sensor, out.seq, out.t, out.names) == (bundle.sensor, 7, 12.5, IMU_NAMES)
