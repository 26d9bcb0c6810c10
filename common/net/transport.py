"""Zenoh plumbing shared by every networked command: options, config, key space.

``add_zenoh_args`` gives a command zenoh's usual options (DESIGN §7);
``config_from_args`` turns them into a ``zenoh.Config``; ``Keys`` builds the
key space of DESIGN §4; ``open_session`` opens a session so that a client
waiting for its router can still be stopped.  Every problem a user can cause
(bad endpoint, missing config file, malformed ``--cfg``, unreachable router)
raises ``TransportError`` with a readable message.
"""
from __future__ import annotations

import argparse
import json
import re
import socket
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

DEFAULT_PREFIX = "fusepose"
MODES = ("peer", "client", "router")
# A client waiting for its router opens in slices this long, so that a stop
# request (SIGTERM) is honoured between them: a blocking zenoh.open is deaf
# to Python signal handlers.
CONNECT_SLICE_MS = 500
# Endpoint protocols whose address is HOST:PORT.
_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
_ENDPOINT = re.compile(r"(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^?#]+)(\?[^#]*)?(#.*)?")
_HOST_PORT = re.compile(r"(?P<host>\[[^\]]+\]|[^:\[\]]+):(?P<port>\d+)")
_ZENOH_LOCATION = re.compile(r"\s+at /\S+:\d+\.?\s*$")  # Rust source location ZError appends


class TransportError(RuntimeError):
    """A zenoh option, config or connection problem the user can fix."""


def zenoh_message(exc: BaseException) -> str:
    """A ZError's text without the Rust source location zenoh appends."""
    return _ZENOH_LOCATION.sub("", str(exc)).strip()


# --- command line -------------------------------------------------------------

def add_zenoh_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Zenoh's usual options plus ``--prefix``; read them with ``config_from_args``."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", dest="zenoh_mode", choices=MODES,
                   help="zenoh session mode (default: peer; client waits for its router)")
    g.add_argument("--connect", dest="zenoh_connect", metavar="ENDPOINT", action="append",
                   default=[],
                   help="endpoint to connect to, e.g. tcp/192.168.1.2:7447 (repeatable)")
    g.add_argument("--listen", dest="zenoh_listen", metavar="ENDPOINT", action="append",
                   default=[], help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--config", dest="zenoh_config", metavar="FILE",
                   help="zenoh config file (JSON5); the other options override it")
    g.add_argument("--cfg", dest="zenoh_cfg", metavar="KEY:VALUE", action="append", default=[],
                   help="set one config key, VALUE in JSON5, e.g. "
                        "'transport/shared_memory/enabled:false' (repeatable)")
    g.add_argument("--no-multicast-scouting", dest="zenoh_no_multicast", action="store_true",
                   help="do not discover peers by UDP multicast")
    g.add_argument("--prefix", default=DEFAULT_PREFIX,
                   help=f"first chunk(s) of every key (default: {DEFAULT_PREFIX})")
    return parser


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` if it reads PROTOCOL/ADDRESS (HOST:PORT for IP protocols)."""
    m = _ENDPOINT.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if m is None:
        raise TransportError(f"bad endpoint {endpoint!r}: expected PROTOCOL/ADDRESS, "
                             "e.g. tcp/192.168.1.2:7447")
    if m["proto"] in _IP_PROTOCOLS:
        hp = _HOST_PORT.fullmatch(m["addr"])
        if hp is None:
            raise TransportError(f"bad endpoint {endpoint!r}: {m['proto']} needs HOST:PORT")
        if not 0 <= int(hp["port"]) <= 65535:
            raise TransportError(f"bad endpoint {endpoint!r}: port {hp['port']} outside 0..65535")
    return endpoint


def _insert(config: zenoh.Config, key: str, value_json5: str, what: str) -> None:
    try:
        config.insert_json5(key, value_json5)
    except zenoh.ZError as exc:
        raise TransportError(f"{what}: {zenoh_message(exc)}") from None


def _load_file(path: str | None) -> zenoh.Config:
    if path is None:
        return zenoh.Config()
    if not Path(path).is_file():
        raise TransportError(f"zenoh config file {path} not found")
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise TransportError(f"zenoh config file {path}: {zenoh_message(exc)}") from None


def _apply_cfg(config: zenoh.Config, item: str) -> None:
    key, sep, value = item.partition(":")
    if not sep or not key.strip() or not value.strip():
        raise TransportError(f"--cfg {item!r}: expected KEY:VALUE with VALUE in JSON5, "
                             "e.g. transport/shared_memory/enabled:false")
    _insert(config, key.strip(), value, f"--cfg {item!r}")


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The config file first, then --mode/--connect/--listen/--no-multicast-scouting,
    then every --cfg.  A client whose connect timeout nothing set waits for its
    router (``connect/timeout_ms: -1``), so services may start in any order."""
    config = _load_file(getattr(args, "zenoh_config", None))
    mode = getattr(args, "zenoh_mode", None)
    if mode is not None:
        if mode not in MODES:
            raise TransportError(f"bad zenoh mode {mode!r}: expected one of {', '.join(MODES)}")
        _insert(config, "mode", json.dumps(mode), "--mode")
    for option, key in (("connect", "connect/endpoints"), ("listen", "listen/endpoints")):
        endpoints = [check_endpoint(e) for e in getattr(args, f"zenoh_{option}", None) or []]
        if endpoints:
            _insert(config, key, json.dumps(endpoints), f"--{option}")
    if getattr(args, "zenoh_no_multicast", False):
        _insert(config, "scouting/multicast/enabled", "false", "--no-multicast-scouting")
    for item in getattr(args, "zenoh_cfg", None) or []:
        _apply_cfg(config, item)
    timeout = _for_mode(_get(config, "connect/timeout_ms"), "client")
    if session_mode(config) == "client" and timeout is None:
        _insert(config, "connect/timeout_ms", "-1", "client connect timeout")
    return config


# --- loopback (tests, demo) -----------------------------------------------------

def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_args(*, listen: int | None = None, connect: tuple[int, ...] | list[int] = (),
                  mode: str | None = None, shared_memory: bool = True) -> list[str]:
    """Command-line options for a session on 127.0.0.1 only: explicit
    ``tcp/127.0.0.1:PORT`` endpoints and no multicast (``lo`` has none).
    ``shared_memory=False`` makes same-host payloads travel over TCP as on a network."""
    argv = ["--no-multicast-scouting"]
    if mode is not None:
        argv += ["--mode", mode]
    if listen is not None:
        argv += ["--listen", f"tcp/127.0.0.1:{listen}"]
    for port in connect:
        argv += ["--connect", f"tcp/127.0.0.1:{port}"]
    if not shared_memory:
        argv += ["--cfg", "transport/shared_memory/enabled:false"]
    return argv


def loopback_config(**kwargs) -> zenoh.Config:
    """``config_from_args`` of ``loopback_args(**kwargs)``."""
    parser = add_zenoh_args(argparse.ArgumentParser())
    return config_from_args(parser.parse_args(loopback_args(**kwargs)))


# --- reading a config back ----------------------------------------------------------

def _get(config: zenoh.Config, key: str) -> Any:
    return json.loads(config.get_json(key))


def session_mode(config: zenoh.Config) -> str:
    """"peer", "client" or "router" (zenoh's default is peer)."""
    return _get(config, "mode") or "peer"


def _for_mode(value: Any, mode: str) -> Any:
    """A mode-dependent value ({"router": .., "peer": .., "client": ..}) for ``mode``."""
    return value.get(mode) if isinstance(value, dict) else value


def describe_config(config: zenoh.Config) -> dict:
    """JSON-ready summary: mode, endpoints, multicast scouting, shared memory."""
    mode = session_mode(config)
    return {"mode": mode,
            "connect": _for_mode(_get(config, "connect/endpoints"), mode) or [],
            "listen": _for_mode(_get(config, "listen/endpoints"), mode) or [],
            "multicast_scouting": _get(config, "scouting/multicast/enabled") is not False,
            "shared_memory": _get(config, "transport/shared_memory/enabled") is not False}


# --- opening a session --------------------------------------------------------------

def _open_error(exc: zenoh.ZError) -> TransportError:
    return TransportError(f"cannot open zenoh session: {zenoh_message(exc)}")


def _open(config: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise _open_error(exc) from None


def _unreachable(exc: zenoh.ZError) -> bool:
    return "Unable to connect" in str(exc)


def open_session(config: zenoh.Config, stop: threading.Event | None = None) -> zenoh.Session | None:
    """An open session, or None when ``stop`` was set while waiting for a router.

    A client with ``connect/timeout_ms: -1`` waits for its router; it does so
    in CONNECT_SLICE_MS attempts, checking ``stop`` between them (``config`` is
    left as it was).  Use the session with ``with``."""
    mode = session_mode(config)
    timeout = _for_mode(_get(config, "connect/timeout_ms"), mode)
    if mode != "client" or timeout != -1:
        return _open(config)
    saved = config.get_json("connect/timeout_ms")
    config.insert_json5("connect/timeout_ms", str(CONNECT_SLICE_MS))
    try:
        stop = stop or threading.Event()
        while not stop.is_set():
            t0 = time.monotonic()
            try:
                return zenoh.open(config)
            except zenoh.ZError as exc:
                if not _unreachable(exc):
                    raise _open_error(exc) from None
            stop.wait(CONNECT_SLICE_MS / 1e3 - (time.monotonic() - t0))  # no busy loop
        return None
    finally:
        config.insert_json5("connect/timeout_ms", saved)


# --- key space (DESIGN §4) ----------------------------------------------------------

def _check_chunks(what: str, text: str) -> str:
    """``text`` if it is a key expression without wildcards and without blank-edged chunks."""
    if not isinstance(text, str) or not text:
        raise TransportError(f"{what} must be a non-empty string, got {text!r}")
    for chunk in text.split("/"):
        if not chunk:
            raise TransportError(f"{what} {text!r} has an empty chunk "
                                 "(leading, trailing or double '/')")
        bad = sorted(set(chunk) & set("*$?#"))
        if bad or chunk != chunk.strip():
            raise TransportError(f"{what} {text!r}: chunk {chunk!r} holds "
                                 f"{' '.join(bad) or 'leading/trailing blanks'}")
    return text


def check_name(what: str, name: str) -> str:
    """``name`` if it is one key chunk without wildcards (a sensor, tracker or service name)."""
    if isinstance(name, str) and "/" in name:
        raise TransportError(f"{what} {name!r} must be one key chunk (no '/')")
    return _check_chunks(what, name)


class Keys:
    """Every key of DESIGN §4 under one prefix; a name of "*" gives the wildcard
    form (``Keys().depth("*")`` = ``fusepose/depth/*``)."""

    def __init__(self, prefix: str = DEFAULT_PREFIX):
        self.prefix = _check_chunks("key prefix", prefix)

    def _key(self, kind: str, name: str) -> str:
        return f"{self.prefix}/{kind}/{name if name == '*' else check_name(f'{kind} name', name)}"

    def depth(self, sensor: str) -> str:
        return self._key("depth", sensor)

    def imu(self, sensor: str) -> str:
        return self._key("imu", sensor)

    def truth(self, sensor: str) -> str:
        return self._key("truth", sensor)

    def pose(self, tracker: str) -> str:
        return self._key("pose", tracker)

    def info(self, service: str) -> str:
        return self._key("info", service)

    def alive(self, service: str) -> str:
        return self._key("alive", service)

    def calibrate(self, tracker: str) -> str:
        return self._key("calibrate", tracker)

    def everything(self) -> str:
        """``{prefix}/**``: every key of this deployment."""
        return f"{self.prefix}/**"

    def name_of(self, key: str) -> str:
        """The last chunk of a key of this prefix (the sensor/tracker/service name)."""
        head, _, name = str(key).rpartition("/")
        if not head.startswith(self.prefix + "/") or not name:
            raise TransportError(f"key {key!r} is not under prefix {self.prefix!r}")
        return name


# --- asking the network -------------------------------------------------------------

def query_json(session: zenoh.Session, selector: str, timeout: float = 2.0) -> dict[str, Any]:
    """Replies to a query, by key, parsed as JSON; error replies raise TransportError."""
    answers = {}
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is None:
            raise TransportError(f"query {selector}: {reply.err.payload.to_string()}")
        key, text = str(reply.ok.key_expr), reply.ok.payload.to_string()
        try:
            answers[key] = json.loads(text)
        except json.JSONDecodeError as exc:
            raise TransportError(f"query {selector}: reply on {key} is not JSON ({exc})") from None
    return answers


def alive_services(session: zenoh.Session, keys: Keys, timeout: float = 1.0) -> set[str]:
    """Names of the services whose liveliness token is present now."""
    return {keys.name_of(reply.ok.key_expr)
            for reply in session.liveliness().get(keys.alive("*"), timeout=timeout)
            if reply.ok is not None}
