"""``fusepose router``: zenoh's own router, run from Python (DESIGN §1).

Nothing here routes messages: the session is opened with ``mode: "router"``
and zenoh routes on its own threads.  Like every service, the router
declares ``{prefix}/alive/{name}`` and answers ``{prefix}/info/{name}``;
its info reply lists the sessions connected to it, and it logs every
session that connects or leaves.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
import threading

import zenoh

from common.net.service import Service
from common.net.transport import TransportError, add_zenoh_args, config_from_args

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"
DEFAULT_NAME = "router"
# zenoh's receive runtime has 2 worker threads.  When a host drops off the
# network silently, the router closes each of its links at the lease's end,
# and each close blocks one worker for up to zenoh's 10 s TCP linger (zenoh
# issue #1101): a host with two processes stopped all routing until its link
# came back (tests/test_multihost.py).  Spare workers keep the rest flowing.
RX_RUNTIME = "(rx: (worker_threads: 8))"


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fusepose router`` on the CLI's subparsers."""
    p = subparsers.add_parser(
        "router", help="zenoh router for a routed deployment (clients connect to it)",
        description="Runs zenoh's own router (mode \"router\"). Clients (gateways, "
                    f"tracker, viewers) connect to it; it listens on {DEFAULT_LISTEN} "
                    "unless --listen or --config say otherwise.")
    p.add_argument("--name", default=DEFAULT_NAME,
                   help=f"service name in the alive/info keys (default: {DEFAULT_NAME})")
    add_zenoh_args(p)
    return p


def router_config(args: argparse.Namespace) -> zenoh.Config:
    """The zenoh config of the options, in router mode, listening on
    DEFAULT_LISTEN unless --listen, --cfg or the config file chose endpoints."""
    config = config_from_args(args)
    mode = json.loads(config.get_json("mode"))
    if mode not in (None, "router"):
        raise TransportError(f"the zenoh options ask for mode {mode!r}; fusepose router "
                             "runs zenoh in router mode (drop --mode, or use a router "
                             "config such as deploy/zenoh/router.json5)")
    config.insert_json5("mode", '"router"')
    # Unset, listen/endpoints reads back as zenoh's per-mode default.
    if config.get_json("listen/endpoints") == zenoh.Config().get_json("listen/endpoints"):
        config.insert_json5("listen/endpoints", json.dumps([DEFAULT_LISTEN]))
    return config


class ConnectedSessions:
    """Sessions connected to the router: logged as they come and go, listed
    for the info reply (which runs on a zenoh thread, hence the lock)."""

    def __init__(self):
        self._session: zenoh.Session | None = None
        self._lock = threading.Lock()
        self.connects = 0
        self.disconnects = 0

    def attach(self, session: zenoh.Session):
        """Start listening to ``session``'s transport events; returns the listener."""
        self._session = session
        return session.info.declare_transport_events_listener(self._on_event, history=True)

    def _on_event(self, event) -> None:
        opened = event.kind == zenoh.SampleKind.PUT
        with self._lock:
            if opened:
                self.connects += 1
            else:
                self.disconnects += 1
        log.info("%s %s %s", event.transport.whatami, event.transport.zid,
                 "connected" if opened else "left")

    def snapshot(self) -> dict:
        session = self._session
        transports = session.info.transports() if session else []
        remote = {}
        for link in session.info.links() if session else []:
            remote.setdefault(str(link.zid), []).append(str(link.dst))
        sessions = [{"zid": str(t.zid), "whatami": str(t.whatami), "shm": t.is_shm,
                     "links": remote.get(str(t.zid), [])} for t in transports]
        with self._lock:
            counts = {"connects": self.connects, "disconnects": self.disconnects}
        return {"sessions": sessions, "connected": len(sessions), **counts}


@contextlib.contextmanager
def spare_rx_workers():
    """``ZENOH_RUNTIME=RX_RUNTIME`` while the router runs, unless the environment
    sets it; zenoh reads it when its runtimes start (the first session)."""
    if "ZENOH_RUNTIME" in os.environ:
        yield
        return
    os.environ["ZENOH_RUNTIME"] = RX_RUNTIME
    try:
        yield
    finally:
        del os.environ["ZENOH_RUNTIME"]


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sessions = ConnectedSessions()
    try:
        config = router_config(args)
        with spare_rx_workers(), Service("router", args.name, config, args.prefix,
                                         info_fn=sessions.snapshot) as svc:
            with sessions.attach(svc.session):
                while svc.sleep(60.0):
                    pass  # zenoh routes on its own threads; this one waits for a stop
    except TransportError as exc:
        print(f"fusepose router: {exc}", file=sys.stderr)
        return 2
    return 0
