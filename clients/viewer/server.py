"""``fusepose view``: the live web viewer.

    fusepose view --port 8090 [--host 0.0.0.0] [--tracker NAME] [zenoh options]

then open ``http://HOST:PORT/``.  One port serves the page (HTTP GET of the
static files in ``static/``) and the WebSocket ``/ws`` that feeds it.

Threads: zenoh's callbacks only queue (Service inboxes of capacity 1: the
newest pose, the newest depth frame); the feed thread decodes and turns them
into browser frames (``clients.viewer.frames``): every pose, depth at most
``--depth-rate`` per second, a status every second; the asyncio loop on the
main thread hands each frame to every browser's ``Outbox``.  An outbox holds
at most one frame of each kind and a newer one replaces what was not sent
yet, so a slow browser gets fewer frames, never a growing queue, and never
holds up the others (each browser has its own sending task).
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import http
import importlib.resources
import logging
import socket
import sys
import threading
import time
from urllib.parse import urlsplit

import websockets
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from clients.viewer import frames
from common.net.service import Inbox, Service, ServiceStopped, package_version
from common.net.transport import (Keys, TransportError, add_zenoh_args, check_name,
                                  config_from_args)
from common.wire import schema

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8090
DEFAULT_NAME = "viewer"
DEFAULT_DEPTH_RATE = 10.0
MAX_DEPTH_RATE = 15.0
WS_PATH = "/ws"
STATUS_PERIOD_S = 1.0
POLL_S = 0.1              # the feed thread's longest wait: depth and status are due on time
KINDS = ("hello", "pose", "depth", "status")   # the order an outbox sends them in
_STATIC = {"/": "index.html", "/index.html": "index.html", "/viewer.js": "viewer.js",
           "/viewer.css": "viewer.css"}
_TYPES = {"html": "text/html; charset=utf-8", "js": "text/javascript; charset=utf-8",
          "css": "text/css; charset=utf-8"}
# The page loads nothing from elsewhere; the icon link is an empty data: URL.
_CSP = "default-src 'self'; img-src 'self' data:"


class ViewerError(Exception):
    """A setting or environment problem the user can fix (exit 2)."""


# --- the page -----------------------------------------------------------------------

class StaticFiles:
    """The page's files (package data), served on HTTP GET; ``/ws`` goes on to the
    WebSocket handshake."""

    def __init__(self):
        folder = importlib.resources.files(__package__) / "static"
        try:
            self._files = {name: (folder / name).read_bytes() for name in set(_STATIC.values())}
        except OSError as exc:
            raise ViewerError(f"the viewer's page is missing from the installation: "
                              f"{exc}") from None

    def __call__(self, connection: ServerConnection, request: Request) -> Response | None:
        path = urlsplit(request.path).path
        if path == WS_PATH:
            return None
        name = _STATIC.get(path)
        if name is None:
            return connection.respond(http.HTTPStatus.NOT_FOUND,
                                      f"no {path} here: the viewer is at /\n")
        body = self._files[name]
        headers = Headers([("Content-Type", _TYPES[name.rpartition(".")[2]]),
                           ("Content-Length", str(len(body))), ("Cache-Control", "no-cache"),
                           ("Content-Security-Policy", _CSP),
                           ("X-Content-Type-Options", "nosniff"), ("Connection", "close")])
        return Response(200, "OK", headers, body)


# --- browsers -----------------------------------------------------------------------

class Counters:
    """Browser and frame counts, read by the info reply on a zenoh thread."""

    def __init__(self):
        self._lock = threading.Lock()
        self.browsers = self.connections = self.replaced = 0
        self.sent = dict.fromkeys(KINDS, 0)

    def add(self, name: str, delta: int = 1) -> None:
        with self._lock:
            setattr(self, name, getattr(self, name) + delta)

    def sent_one(self, kind: str) -> None:
        with self._lock:
            self.sent[kind] += 1

    def snapshot(self) -> dict:
        with self._lock:
            return {"browsers": self.browsers, "connections": self.connections,
                    "sent": dict(self.sent), "replaced": self.replaced}


class Outbox:
    """What waits for one browser: the newest frame of each kind (see the module
    docstring); ``counters.replaced`` counts the frames a newer one replaced unsent."""

    def __init__(self, counters: Counters):
        self._slots: dict[str, str | bytes] = {}
        self._ready = asyncio.Event()
        self._counters = counters

    def offer(self, kind: str, frame: str | bytes) -> None:
        if kind in self._slots:
            self._counters.add("replaced")
        self._slots[kind] = frame
        self._ready.set()

    async def take(self) -> list[tuple[str, str | bytes]]:
        """The waiting (kind, frame) pairs in ``KINDS`` order, waiting until there is one."""
        await self._ready.wait()
        self._ready.clear()
        return [(kind, self._slots.pop(kind)) for kind in KINDS if kind in self._slots]


class Broadcaster:
    """Every connected browser's Outbox.  Event loop thread only (the feed
    thread offers through ``loop.call_soon_threadsafe``).  A browser that
    connects gets ``hello`` at once and the next frames as they come (no
    stale pose from before it came)."""

    def __init__(self, hello: str, counters: Counters):
        self._hello = hello
        self._outboxes: set[Outbox] = set()
        self.counters = counters

    def offer(self, kind: str, frame: str | bytes) -> None:
        for outbox in self._outboxes:
            outbox.offer(kind, frame)

    async def handle(self, ws: ServerConnection) -> None:
        """One browser, from handshake to close."""
        outbox = Outbox(self.counters)
        outbox.offer("hello", self._hello)
        self._outboxes.add(outbox)
        self.counters.add("browsers")
        self.counters.add("connections")
        log.info("browser %s connected", ws.remote_address)
        sending = asyncio.create_task(self._send(ws, outbox))
        reading = asyncio.create_task(self._discard_input(ws))
        try:
            await asyncio.wait({sending, reading}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            self._outboxes.discard(outbox)
            for task in (sending, reading):
                task.cancel()
            await asyncio.gather(sending, reading, return_exceptions=True)
            self.counters.add("browsers", -1)
            log.info("browser %s left", ws.remote_address)

    async def _send(self, ws: ServerConnection, outbox: Outbox) -> None:
        with contextlib.suppress(websockets.ConnectionClosed):
            while True:
                for kind, frame in await outbox.take():
                    await ws.send(frame)      # waits while this browser's socket is full
                    self.counters.sent_one(kind)

    @staticmethod
    async def _discard_input(ws: ServerConnection) -> None:
        """Reads (and ignores) what the browser sends; ends when it closes."""
        with contextlib.suppress(websockets.ConnectionClosed):
            async for _ in ws:
                pass


# --- the feed thread ----------------------------------------------------------------

class Feed:
    """Newest pose and depth from the inboxes → frames for ``deliver(kind, frame)``.

    Built before the service (its ``figures`` are the info reply's stats);
    ``run`` is the feed thread, until the service stops."""

    def __init__(self, depth_rate: float, counters: Counters):
        self.depth_period = 1.0 / depth_rate if depth_rate > 0 else None
        self.counters = counters
        self.latency = frames.RecentLatency()
        self.last_pose: float | None = None     # monotonic time of the newest pose
        self.poses: Inbox | None = None

    def pose_rate(self) -> float:
        return self.poses.stats()["rate_hz"] if self.poses is not None else 0.0

    def run(self, svc: Service, poses: Inbox, depth: Inbox | None, deliver) -> None:
        self.poses = poses
        next_depth = next_status = 0.0
        pending = None
        while svc.running:
            svc.wait_input(POLL_S)
            now = time.monotonic()
            watched = self.counters.snapshot()["browsers"] > 0   # no frames for nobody
            self._poses(now, deliver if watched else None)
            if depth is not None:
                pending = (depth.drain() or [pending])[-1]
                if watched and pending is not None and now >= next_depth:
                    self._depth(pending, svc.rejects, deliver)
                    pending, next_depth = None, now + self.depth_period
            if now >= next_status:
                deliver("status", self.status_frame(now))
                next_status = now + STATUS_PERIOD_S

    def _poses(self, now: float, deliver) -> None:
        got = self.poses.drain()
        for d in got:
            self.latency.add(d.t_recv, d.t_recv - d.msg.t)
        if got:
            self.last_pose = now
        if got and deliver is not None:
            newest = got[-1]
            deliver("pose", frames.pose_frame(newest.msg, newest.t_recv, rate_hz=self.pose_rate(),
                                              latency_p50_ms=self.latency.p50_ms()))

    @staticmethod
    def _depth(delivery, rejects: schema.RejectCounter, deliver) -> None:
        try:   # decoded only when due: most depth frames are skipped unread
            frame = schema.decode_depth(delivery.payload, rejects, delivery.key)
        except schema.SchemaError:
            return   # counted in the service's rejects
        deliver("depth", frames.depth_frame(frame))

    def status_frame(self, now: float) -> str:
        age = None if self.last_pose is None else round(now - self.last_pose, 2)
        return frames.text({"type": "status", "rate_hz": round(self.pose_rate(), 2),
                            "latency_p50_ms": self.latency.p50_ms(), "last_pose_age_s": age,
                            "browsers": self.counters.snapshot()["browsers"]})

    def figures(self) -> dict:
        """The viewer's part of the info reply."""
        return {**self.counters.snapshot(), "pose_rate_hz": round(self.pose_rate(), 3),
                "latency_p50_ms": self.latency.p50_ms()}


# --- the command --------------------------------------------------------------------

def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "view", help="live web viewer: 3D skeleton, depth image, tracking state in a browser",
        description="Serves a web page on http://HOST:PORT/ showing the live poses of a "
                    "tracker (3D skeleton, orbitable), the depth image, per-part visibility, "
                    "the lookup used, pose rate and latency, fed over a WebSocket.")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"address to serve on (default: {DEFAULT_HOST}; 0.0.0.0: every "
                        "interface, for browsers on other hosts)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"HTTP and WebSocket port (default: {DEFAULT_PORT}; 0: any free one)")
    p.add_argument("--tracker", default="*",
                   help="tracker to show (default: *, any; name one when several run)")
    p.add_argument("--sensor", default="*", help="depth sensor to show (default: *, any)")
    p.add_argument("--depth-rate", type=float, default=DEFAULT_DEPTH_RATE, metavar="HZ",
                   help=f"depth images per second to the browser, at most {MAX_DEPTH_RATE:g} "
                        f"(default: {DEFAULT_DEPTH_RATE:g}; 0: none)")
    p.add_argument("--name", default=DEFAULT_NAME,
                   help=f"service name in the alive/info keys (default: {DEFAULT_NAME})")
    add_zenoh_args(p)
    return p


def listen_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket, bound before zenoh starts so that a taken port fails at once."""
    if not 0 <= port <= 65535:
        raise ViewerError(f"--port {port} is outside 0..65535")
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
    except socket.gaierror as exc:
        raise ViewerError(f"cannot listen on {host}:{port}: {exc.strerror}") from None
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # restart at once
        sock.bind(address)
        sock.listen()
    except OSError as exc:
        sock.close()
        raise ViewerError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    return sock


def _url(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}/" if sock.family == socket.AF_INET6 \
        else f"http://{host}:{port}/"


def _settings(args: argparse.Namespace) -> tuple[Keys, str, str]:
    if not 0 <= args.depth_rate <= MAX_DEPTH_RATE:
        raise ViewerError(f"--depth-rate {args.depth_rate:g} is outside 0..{MAX_DEPTH_RATE:g} Hz")
    for option, name in (("--tracker", args.tracker), ("--sensor", args.sensor)):
        if name != "*":
            check_name(option, name)
    keys = Keys(args.prefix)
    return keys, keys.pose(args.tracker), keys.depth(args.sensor)


async def _serve(sock: socket.socket, static: StaticFiles, broadcaster: Broadcaster,
                 run_feed) -> None:
    """Serve browsers while ``run_feed(deliver)`` runs in a thread (until the service stops)."""
    loop = asyncio.get_running_loop()

    def deliver(kind: str, frame: str | bytes) -> None:
        loop.call_soon_threadsafe(broadcaster.offer, kind, frame)

    async with serve(broadcaster.handle, sock=sock, process_request=static, close_timeout=1.0,
                     max_size=2 ** 16):
        await asyncio.to_thread(run_feed, deliver)


def main(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO,
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)   # not a line per page load
    try:
        check_name("--name", args.name)
        keys, pose_key, depth_key = _settings(args)
        zconfig = config_from_args(args)
        static = StaticFiles()
        sock = listen_socket(args.host, args.port)
    except (ViewerError, TransportError) as exc:
        print(f"fusepose view: {exc}", file=sys.stderr)
        return 2
    url = _url(sock)
    counters = Counters()
    feed = Feed(args.depth_rate, counters)
    hello = frames.text({"type": "hello", "viewer": args.name, "version": package_version(),
                         "prefix": keys.prefix, "tracker": args.tracker,
                         "depth_rate_hz": args.depth_rate, "parts": list(schema.BODY_PARTS)})
    summary = {"http": url, "tracker": args.tracker, "sensor": args.sensor,
               "depth_rate_hz": args.depth_rate}
    try:
        with sock, Service("viewer", args.name, zconfig, keys.prefix, info_fn=feed.figures,
                           summary=summary) as svc:
            poses = svc.subscribe(pose_key, capacity=1, decode=schema.decode_pose)
            depth = svc.subscribe(depth_key, capacity=1) if args.depth_rate > 0 else None
            log.info("viewer at %s (poses %s, depth %s)", url, pose_key,
                     depth_key if depth is not None else "off")
            try:
                asyncio.run(_serve(sock, static, Broadcaster(hello, counters),
                                   lambda deliver: feed.run(svc, poses, depth, deliver)))
            finally:
                svc.stop("server ended")
        log.info("viewer stopped: %s", svc.stop_reason)
        return 0
    except ServiceStopped:
        return 0
    except TransportError as exc:
        print(f"fusepose view: {exc}", file=sys.stderr)
        return 2
