"""The Python client API for remote apps: tracked poses from the network.

    from clients.api import PoseClient

    with PoseClient(connect=["tcp/192.168.1.20:7447"]) as client:
        for pose in client.poses():
            print(pose.seq, pose.state, pose.position_of("Head"))

A ``PoseClient`` is a zenoh session subscribed to ``{prefix}/pose/{tracker}``
(every tracker by default).  Received poses wait in a bounded buffer filled by
zenoh's callback (nothing else runs there) and are decoded on the caller's
thread: ``poses()`` yields every one in arrival order, ``latest()`` the newest
and skips the rest.  When the caller is slower than the pose rate the buffer
drops its oldest poses and counts them (``stats()``); the tracker is never
slowed down.  Malformed messages are counted and skipped.
"""
from __future__ import annotations

import argparse
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import zenoh

from common.net.service import Inbox, subscribe
from common.net.transport import (DEFAULT_PREFIX, Keys, TransportError, add_zenoh_args,
                                  alive_services, check_name, config_from_args, query_json)
from common.prediction import extrapolate
from common.skeleton import JOINTS, PARENTS
from common.wire import schema

DEFAULT_BUFFER = 256     # poses (8.5 s at 30 Hz) kept for a caller that falls behind


@dataclass(frozen=True)
class Pose:
    """One tracked pose as received: the message and its local receive time."""
    message: schema.PoseMessage
    t_recv: float

    @property
    def tracker(self) -> str:
        return self.message.source

    @property
    def seq(self) -> int:
        return self.message.seq

    @property
    def t(self) -> float:
        """Capture time of the depth frame (UNIX epoch, sensor host clock)."""
        return self.message.t

    @property
    def latency(self) -> float:
        """Seconds from capture to receipt here (includes any clock offset between hosts)."""
        return self.t_recv - self.message.t

    @property
    def state(self) -> str:
        return self.message.state

    @property
    def lookup(self) -> str:
        return self.message.lookup

    @property
    def visibility(self) -> dict[str, float]:
        return dict(self.message.visibility)

    @property
    def joints(self) -> tuple[str, ...]:
        return self.message.joints

    @property
    def parents(self) -> np.ndarray:
        return self.message.parents

    @property
    def positions(self) -> np.ndarray:
        """(J, 3) joint positions in camera space, metres."""
        return self.message.position

    @property
    def rotations(self) -> np.ndarray:
        """(J, 4) global joint orientations in camera space, w x y z."""
        return self.message.rotation

    @property
    def velocity(self) -> np.ndarray | None:
        """(J, 3) joint velocities, m/s (None from trackers that do not send them, and for
        a pose with no pose of its tracker shortly before)."""
        return self.message.velocity

    def predict(self, seconds: float) -> tuple[np.ndarray, np.ndarray]:
        """(positions (J, 3), rotations (J, 4)) ``seconds`` after the capture, at the
        joints' constant velocities (``common.prediction``): for a display time later
        than the frame's.  Without velocities, the pose as it is."""
        m = self.message
        if m.velocity is None or m.angular_velocity is None:
            return m.position.copy(), m.rotation.copy()
        return extrapolate(m.position, m.rotation, m.velocity, m.angular_velocity, seconds)

    def predicted_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The pose predicted at time ``t`` on the capture clock (``t - self.t`` ahead)."""
        return self.predict(t - self.message.t)

    def position_of(self, joint: str) -> np.ndarray:
        return self.message.position[self._index(joint)]

    def rotation_of(self, joint: str) -> np.ndarray:
        return self.message.rotation[self._index(joint)]

    def _index(self, joint: str) -> int:
        try:
            return self.message.joints.index(joint)
        except ValueError:
            raise KeyError(f"no joint {joint!r} in this pose "
                           f"(joints: {', '.join(self.message.joints)})") from None


class PoseClient:
    """Tracked poses from ``{prefix}/pose/{tracker}`` (see the module docstring).

    Connection options mirror the command line: ``connect``/``listen``
    endpoints, ``mode`` ("peer" or "client"), a zenoh ``config`` file, and
    ``multicast`` scouting (on by default, as zenoh's; off for explicit
    endpoints on loopback).  Use it with ``with`` or call ``close()``."""

    def __init__(self, *, connect: list[str] | tuple[str, ...] = (),
                 listen: list[str] | tuple[str, ...] = (), mode: str | None = None,
                 config: str | None = None, multicast: bool = True,
                 prefix: str = DEFAULT_PREFIX, tracker: str = "*",
                 buffer: int = DEFAULT_BUFFER):
        argv = [*(["--mode", mode] if mode else []), *(["--config", config] if config else []),
                *(["--no-multicast-scouting"] if not multicast else []), "--prefix", prefix]
        for option, endpoints in (("--connect", connect), ("--listen", listen)):
            for endpoint in endpoints:
                argv += [option, endpoint]
        args = add_zenoh_args(argparse.ArgumentParser()).parse_args(argv)
        self._init(config_from_args(args), prefix, tracker, buffer)

    @classmethod
    def from_args(cls, args: argparse.Namespace, tracker: str = "*",
                  buffer: int = DEFAULT_BUFFER) -> "PoseClient":
        """A client from a command line parsed with ``transport.add_zenoh_args``."""
        client = cls.__new__(cls)
        client._init(config_from_args(args), args.prefix, tracker, buffer)
        return client

    def _init(self, conf: zenoh.Config, prefix: str, tracker: str, buffer: int) -> None:
        self.keys = Keys(prefix)
        self.tracker = tracker if tracker == "*" else check_name("tracker name", tracker)
        self.rejects = schema.RejectCounter()
        self._stop = threading.Event()
        try:
            self._session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot open zenoh session: {exc}") from None
        self._inbox: Inbox = subscribe(self._session, self.keys.pose(self.tracker),
                                       capacity=buffer, decode=schema.decode_pose,
                                       counters=self.rejects, stop=self._stop)

    def __enter__(self) -> "PoseClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """End every waiting call and close the session (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._session.close()   # undeclares the subscriber: its inbox wakes every waiter

    @property
    def closed(self) -> bool:
        return self._stop.is_set()

    # poses
    def poses(self, timeout: float | None = None) -> Iterator[Pose]:
        """Every pose in arrival order; ends after ``close()`` or when none came
        for ``timeout`` seconds (None: wait for ever)."""
        while True:
            got = self._inbox.get(timeout)
            if got is None:
                return
            yield Pose(got.msg, got.t_recv)

    __iter__ = poses

    def latest(self, timeout: float | None = None) -> Pose | None:
        """The newest pose (older queued ones are skipped), waiting up to
        ``timeout`` s for one when none is queued; None on timeout or close."""
        queued = self._inbox.drain()
        if queued:
            return Pose(queued[-1].msg, queued[-1].t_recv)
        got = self._inbox.get(timeout)
        return None if got is None else Pose(got.msg, got.t_recv)

    def stats(self) -> dict:
        """Received, dropped (buffer full), queued and rejected (malformed) poses."""
        s = self._inbox.stats()
        return {**s, "rejected": self.rejects.snapshot()["rejected"]}

    # the skeleton, before any pose came
    @staticmethod
    def skeleton() -> tuple[tuple[str, ...], tuple[int, ...]]:
        """Joint names and parent indices of the poses the tracker publishes."""
        return tuple(JOINTS), tuple(int(p) for p in PARENTS)

    # the services
    def trackers(self, timeout: float = 1.0) -> list[str]:
        """Names of the live trackers (their liveliness token is present)."""
        alive = alive_services(self._session, self.keys, timeout)
        infos = query_json(self._session, self.keys.info("*"), timeout)
        return sorted(self.keys.name_of(k) for k, v in infos.items()
                      if v.get("kind") == "tracker" and self.keys.name_of(k) in alive)

    def info(self, service: str, timeout: float = 2.0) -> dict | None:
        """The info reply of a service (rates, counters, stage timings), None if it is gone."""
        key = self.keys.info(check_name("service name", service))
        return query_json(self._session, key, timeout).get(key)

    def calibrate(self, tracker: str, timeout: float = 5.0) -> dict | None:
        """Ask a tracker to re-initialise (t0) now; its answer, None if it is gone."""
        key = self.keys.calibrate(check_name("tracker name", tracker))
        return query_json(self._session, key, timeout).get(key)

