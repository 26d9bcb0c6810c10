"""Fixtures shared by several test files."""
from __future__ import annotations

import pytest

from stack import ReplayStack


@pytest.fixture(scope="session")
def replay_stack(tmp_path_factory):
    """One router → replay gateways → tracker stack for every client test."""
    stack = ReplayStack(tmp_path_factory.mktemp("replay-stack")).start()
    yield stack
    stack.stop()


@pytest.fixture(scope="session", autouse=True)
def tracker_kernels_compiled():
    """The tracker's warm-up once in this process, before any test starts a tracker
    service: each service compiles every kernel before it announces itself, which on
    a fresh checkout (empty numba cache) takes longer than a test's hang bound; the
    services then load the compiled kernels from numba's on-disk cache."""
    from common import config
    from common.tracker.database import PoseDatabase
    from common.tracker.factory import calibrating_factory
    from common.tracker.warm_up import warm_up

    data = config.data_dir()
    db = PoseDatabase.build(data, clips=["07_01"], progress=False)
    # A tracker given no actor calibrates one: its warm-up compiles that stage too.
    calibrating = calibrating_factory(db, "hdbi", data)
    warm_up(calibrating.factory, data, calibrating=calibrating)
