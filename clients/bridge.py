"""What the pose bridges share (``fusepose vmc``, ``osc``, ``ros2``).

Each follows one tracker's poses from a small inbox; the UDP ones may cap
their rate and send datagrams to a receiver that may not be listening: a
failed send is counted and logged once per outage, never fatal.
"""
from __future__ import annotations

import argparse
import logging
import math
import socket
import sys
from collections.abc import Callable, Iterable

from common.net.transport import check_name
from common.wire import schema

SWITCH_AFTER_S = 1.0   # following any tracker: switch when the followed one went quiet
POSE_INBOX = 8         # poses queued between zenoh and the bridge
DEFAULT_HOST = "127.0.0.1"
EXIT_USAGE = 2


class BridgeError(ValueError):
    """Bad bridge options (receiver address, port)."""


class RateCap:
    """Admits events at most ``hz`` per second on average (None: every one)."""

    def __init__(self, hz: float | None):
        self.period = 0.0 if hz is None else 1.0 / hz
        self._due = -math.inf

    def admit(self, now: float) -> bool:
        # Slots one period apart; half a period early still counts (arrival jitter),
        # and after a pause the slots restart from now.
        if now < self._due - 0.5 * self.period:
            return False
        self._due = max(self._due, now - self.period) + self.period
        return True


class TrackerFollower:
    """Whose poses a bridge uses: ``tracker``, or with "*" the first one heard, until
    it has been quiet for SWITCH_AFTER_S."""

    def __init__(self, tracker: str, log: logging.Logger):
        self._any = tracker == "*"
        self.tracker = None if self._any else tracker
        self._heard = -math.inf
        self._log = log

    def follows(self, source: str, now: float) -> bool:
        if self._any and source != self.tracker and now - self._heard > SWITCH_AFTER_S:
            if self.tracker is not None:
                self._log.info("tracker %s went quiet; following %s", self.tracker, source)
            self.tracker = source
        if source != self.tracker:
            return False
        self._heard = now
        return True


class PoseGate:
    """Which poses a bridge passes on: the followed tracker's (TrackerFollower), not
    "lost" ones unless ``lost``, at most ``rate`` a second (RateCap).  ``admit`` counts
    every pose in ``counts`` (poses_in, and other_tracker, skipped_lost or
    skipped_rate for those it keeps back)."""

    def __init__(self, tracker: str, log: logging.Logger, rate: float | None = None,
                 lost: bool = True):
        self._follower = TrackerFollower(tracker, log)
        self._cap = RateCap(rate)
        self._lost = lost
        self.counts = {"poses_in": 0, "other_tracker": 0, "skipped_lost": 0, "skipped_rate": 0}

    @property
    def tracker(self) -> str | None:
        return self._follower.tracker

    def admit(self, source: str, state: str, now: float) -> bool:
        self.counts["poses_in"] += 1
        if not self._follower.follows(source, now):
            why = "other_tracker"
        elif state == "lost" and not self._lost:
            why = "skipped_lost"
        elif not self._cap.admit(now):
            why = "skipped_rate"
        else:
            return True
        self.counts[why] += 1
        return False


class UdpSender:
    """Datagrams out through ``send``; failures (no receiver: ICMP port unreachable
    comes back as ConnectionRefusedError) counted, the next datagram sent as usual."""

    def __init__(self, send: Callable[[bytes], object], receiver: str, log: logging.Logger):
        self._send = send
        self._receiver = receiver
        self._log = log
        self.sent = 0
        self.errors = 0
        self.last_error: str | None = None
        self._failing = False

    def send_all(self, datagrams: Iterable[bytes]) -> None:
        for datagram in datagrams:
            try:
                self._send(datagram)
            except OSError as exc:
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc.strerror or exc}"
                if not self._failing:
                    self._log.warning("cannot send to the %s (%s); going on", self._receiver,
                                      self.last_error)
                self._failing = True
                continue
            self.sent += 1
            if self._failing:
                self._log.info("sending to the %s again", self._receiver)
            self._failing = False


def open_udp(host: str, port: int) -> socket.socket:
    """A UDP socket connected to host:port (connected, so ICMP errors surface on send)."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
    except socket.gaierror as exc:
        raise BridgeError(f"--host {host}: cannot resolve ({exc.strerror})") from None
    sock = socket.socket(family, kind, proto)
    try:
        sock.connect(address)
    except OSError as exc:
        sock.close()
        raise BridgeError(f"cannot send to {host}:{port}: {exc.strerror or exc}") from None
    return sock


def port_arg(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a UDP port is 1..65535, got {text!r}")
    return port


def _finite(text: str, what: str, ok=lambda value: True) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and ok(value)):
        raise argparse.ArgumentTypeError(f"need {what}, got {text!r}")
    return value


def positive_arg(text: str) -> float:
    return _finite(text, "a number > 0", lambda value: value > 0)


def height_arg(text: str) -> float:
    return _finite(text, "a height in metres")


# --- the command's frame ----------------------------------------------------------------

def add_bridge_args(p: argparse.ArgumentParser, default_name: str) -> None:
    """--tracker and --name, as every bridge has them (the zenoh options come last)."""
    p.add_argument("--tracker", default="*",
                   help="tracker to follow (default: any; the first heard until it goes quiet)")
    p.add_argument("--name", default=default_name,
                   help=f"service name in the alive/info keys (default: {default_name})")


def bridge_names(args: argparse.Namespace) -> tuple[str, str]:
    """(service name, tracker) of the options, checked (TransportError when bad); and
    the log format, when nothing configured logging yet."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO,
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
    name = check_name("--name", args.name)
    tracker = args.tracker if args.tracker == "*" else check_name("--tracker", args.tracker)
    return name, tracker


def serve_poses(svc, tracker: str, on_pose: Callable, idle_s: float = 1.0,
                on_idle: Callable[[], object] | None = None) -> None:
    """The bridge's main loop: each pose of ``tracker`` (a few queued, oldest dropped
    first) to ``on_pose``; ``on_idle`` after ``idle_s`` without one."""
    inbox = svc.subscribe(svc.keys.pose(tracker), capacity=POSE_INBOX, decode=schema.decode_pose)
    while svc.running:
        got = inbox.get(timeout=idle_s)
        if got is not None:
            on_pose(got.msg)
        elif svc.running and on_idle is not None:
            on_idle()


def add_udp_args(p: argparse.ArgumentParser, port: int, receiver: str,
                 camera_height: float) -> None:
    """--host, --port, --rate, --camera-height of a bridge that sends UDP datagrams."""
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"the {receiver}'s address (default: {DEFAULT_HOST})")
    p.add_argument("--port", type=port_arg, default=port,
                   help=f"the {receiver}'s UDP port (default: {port})")
    p.add_argument("--rate", type=positive_arg, metavar="HZ",
                   help="send at most HZ poses per second (default: every pose)")
    p.add_argument("--camera-height", type=height_arg, default=camera_height, metavar="M",
                   help="depth camera's height above the floor, metres: the avatar's floor "
                        f"(default: {camera_height})")


def run_udp_bridge(args: argparse.Namespace, kind: str, make: Callable, summary: dict,
                   log: logging.Logger, idle_s: float = 1.0) -> int:
    """The command of a UDP bridge: options checked, the socket opened, then the
    service's pose loop until SIGTERM/SIGINT; ``make(send, tracker)`` builds the
    bridge (``on_pose``, ``stats``, optionally ``heartbeat`` after ``idle_s``).
    Exit status 0, or 2 for bad options."""
    from common.net.service import Service, ServiceStopped
    from common.net.transport import TransportError, config_from_args
    try:
        name, tracker = bridge_names(args)
        zconfig = config_from_args(args)
        sock = open_udp(args.host, args.port)
    except (BridgeError, TransportError) as exc:
        print(f"fusepose {kind}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    bridge = make(sock.send, tracker)
    summary = {"host": args.host, "port": args.port, "tracker": tracker, "rate_hz": args.rate,
               "camera_height_m": args.camera_height, **summary}
    try:
        with sock, Service(kind, name, zconfig, args.prefix, info_fn=bridge.stats,
                           summary=summary) as svc:
            log.info("%s %s: poses of %s -> %s:%d", kind, name, tracker, args.host, args.port)
            serve_poses(svc, tracker, bridge.on_pose, idle_s, getattr(bridge, "heartbeat", None))
        log.info("%s %s stopped: %s (%d poses in)", kind, name, svc.stop_reason,
                 bridge.stats()["poses_in"])
        return 0
    except ServiceStopped:
        return 0
    except TransportError as exc:
        print(f"fusepose {kind}: {exc}", file=sys.stderr)
        return EXIT_USAGE
