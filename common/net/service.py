"""The frame of every networked service: session, liveliness, info, stopping.

    with Service("tracker", name, config, prefix, info_fn=stats) as svc:
        depth = svc.subscribe(svc.keys.depth("*"), capacity=1, decode=schema.decode_depth)
        while svc.running:
            got = depth.get(timeout=0.5)       # None on timeout or stop
            ...

A ``Service`` opens its zenoh session with ``with`` (a callback subscriber
without a closed session hangs the process at exit), declares the liveliness
token ``{prefix}/alive/{name}`` and answers ``{prefix}/info/{name}`` with
JSON.  SIGTERM and SIGINT request a stop; a second one raises
KeyboardInterrupt.

Received samples go into an ``Inbox``: a bounded queue filled by a zenoh
callback that only appends (no decoding, no work), emptied by the service's
own thread.  A full inbox drops its oldest sample, so ``capacity=1`` keeps
the newest and a larger one is a bounded FIFO; ``per_key`` keeps the newest
sample of each key (the tracker's depth: one camera's frames are never
pushed out by another key's traffic); nothing ever blocks zenoh's threads
and nothing grows without bound.
"""
from __future__ import annotations

import contextlib
import importlib.metadata
import json
import logging
import os
import signal
import socket
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import zenoh

from common.net.transport import (DEFAULT_PREFIX, Keys, TransportError, check_name,
                                  describe_config, open_session, session_mode)
from common.wire import schema

log = logging.getLogger(__name__)

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class ServiceStopped(Exception):
    """A stop was requested before the session opened (e.g. SIGTERM while a
    client waited for its router): nothing ran; exit normally."""


def package_version() -> str:
    try:
        return importlib.metadata.version("fusepose")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


# --- statistics for info replies ------------------------------------------------

class RateMeter:
    """Events per second over a sliding window (thread-safe)."""

    def __init__(self, window: float = 2.0, clock: Callable[[], float] = time.monotonic):
        if not window > 0:
            raise ValueError(f"rate window must be > 0 s, got {window}")
        self.window = window
        self._clock = clock
        self._start = clock()
        self._times: deque[float] = deque()
        self._lock = threading.Lock()

    def tick(self, n: int = 1) -> None:
        now = self._clock()
        with self._lock:
            self._times.extend([now] * n)
            self._forget(now)

    def _forget(self, now: float) -> None:
        while self._times and self._times[0] <= now - self.window:
            self._times.popleft()

    def rate(self) -> float:
        """Events in the last ``window`` seconds (or since creation, if younger) per second."""
        now = self._clock()
        with self._lock:
            self._forget(now)
            span = min(self.window, now - self._start)
            return len(self._times) / span if span > 0 else 0.0


class LatencyWindow:
    """Percentiles of the last ``size`` durations (seconds in, milliseconds out)."""

    def __init__(self, size: int = 1000):
        if size < 1:
            raise ValueError(f"latency window size must be >= 1, got {size}")
        self._values: deque[float] = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, seconds: float) -> None:
        with self._lock:
            self._values.append(float(seconds))

    def snapshot(self) -> dict:
        """``{"n", "p50_ms", "p95_ms", "p99_ms", "max_ms"}``; None values while empty."""
        with self._lock:
            values = np.array(self._values, dtype=np.float64)
        if values.size == 0:
            return {"n": 0, "p50_ms": None, "p95_ms": None, "p99_ms": None, "max_ms": None}
        p50, p95, p99 = np.percentile(values, (50, 95, 99)) * 1e3
        return {"n": int(values.size), "p50_ms": float(p50), "p95_ms": float(p95),
                "p99_ms": float(p99), "max_ms": float(values.max() * 1e3)}


class Timings:
    """A LatencyWindow per named stage: ``with timings.stage("segment"): ...``."""

    def __init__(self, size: int = 1000):
        self._size = size
        self._stages: dict[str, LatencyWindow] = {}
        self._lock = threading.Lock()

    def add(self, stage: str, seconds: float) -> None:
        with self._lock:
            window = self._stages.get(stage)
            if window is None:
                window = self._stages[stage] = LatencyWindow(self._size)
        window.add(seconds)

    @contextlib.contextmanager
    def stage(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(stage, time.perf_counter() - t0)

    def snapshot(self) -> dict:
        with self._lock:
            stages = dict(self._stages)
        return {name: window.snapshot() for name, window in stages.items()}


# --- receiving ------------------------------------------------------------------

@dataclass(frozen=True)
class Delivery:
    """One received sample: its key, raw payload, local receive time (UNIX
    epoch, taken in the zenoh callback) and, for a decoding inbox, the message."""
    key: str
    payload: bytes
    t_recv: float
    msg: schema.Message | None = None


class _Fifo:
    """At most ``capacity`` samples, oldest first; a full queue drops its oldest."""

    def __init__(self, capacity: int):
        self._items: deque = deque(maxlen=capacity)

    def put(self, key: str, item) -> bool:
        """Queue ``item``; True when that pushed another one out."""
        full = len(self._items) == self._items.maxlen
        self._items.append(item)
        return full

    def pop(self):
        return self._items.popleft()

    def take_all(self) -> list:
        items = list(self._items)
        self._items.clear()
        return items

    def __len__(self) -> int:
        return len(self._items)


class _NewestPerKey:
    """The newest sample of each key, at most ``capacity`` keys, the key heard
    from least recently first: traffic on one key never pushes out another
    key's sample (a flood on ``depth/junk`` leaves ``depth/kinect0`` alone)."""

    def __init__(self, capacity: int):
        self._capacity = capacity
        self._items: OrderedDict = OrderedDict()

    def put(self, key: str, item) -> bool:
        replaced = self._items.pop(key, None) is not None
        if not replaced and len(self._items) == self._capacity:
            self._items.popitem(last=False)
            replaced = True
        self._items[key] = item
        return replaced

    def pop(self):
        return self._items.popitem(last=False)[1]

    def take_all(self) -> list:
        items = list(self._items.values())
        self._items.clear()
        return items

    def __len__(self) -> int:
        return len(self._items)


class Inbox:
    """Samples of one subscription, oldest first, at most ``capacity`` of them;
    with ``per_key`` the newest sample of each of at most ``capacity`` keys.

    Filled by a zenoh callback (``_push``), read by the consumer's thread
    (``get``/``drain``), where decoding happens: rejected messages are counted
    in ``counters`` under their key and skipped."""

    def __init__(self, key: str, capacity: int, decode: Callable | None,
                 counters: schema.RejectCounter | None, wake: threading.Condition,
                 stop: threading.Event, per_key: bool = False):
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"inbox capacity must be an integer >= 1, got {capacity!r}")
        self.key = key
        self.capacity = capacity
        self.per_key = per_key
        self._decode = decode
        self._counters = counters
        self._wake = wake
        self._stop = stop
        self._items = _NewestPerKey(capacity) if per_key else _Fifo(capacity)
        self._received = 0
        self._dropped = 0
        self._closed = False
        self._rate = RateMeter()
        self.subscriber: zenoh.Subscriber | None = None

    # zenoh's threads: no work beyond queueing.
    def _push(self, sample: zenoh.Sample) -> None:
        t_recv = time.time()
        with self._wake:
            if self._items.put(str(sample.key_expr), (sample, t_recv)):
                self._dropped += 1
            self._received += 1
            self._wake.notify_all()
        self._rate.tick()

    def _close(self) -> None:
        with self._wake:
            self._closed = True
            self._wake.notify_all()

    # the consumer's thread
    def _deliver(self, sample: zenoh.Sample, t_recv: float) -> Delivery | None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if self._decode is None:
            return Delivery(key, payload, t_recv)
        try:
            return Delivery(key, payload, t_recv, self._decode(payload, self._counters, key))
        except schema.SchemaError as exc:
            log.debug("rejected a message on %s: %s", key, exc)
            return None

    def get(self, timeout: float | None = None) -> Delivery | None:
        """The oldest queued sample, waiting up to ``timeout`` s (None: until one
        comes); None on timeout, once stopped, or after the session closed."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._wake:
                while not self._items:
                    if self._stop.is_set() or self._closed:
                        return None
                    remaining = None if deadline is None else deadline - time.monotonic()
                    if remaining is not None and remaining <= 0:
                        return None
                    self._wake.wait(remaining)
                sample, t_recv = self._items.pop()
            delivery = self._deliver(sample, t_recv)
            if delivery is not None:
                return delivery

    def drain(self) -> list[Delivery]:
        """Every queued sample now, without waiting (also after a stop)."""
        with self._wake:
            items = self._items.take_all()
        return [d for d in (self._deliver(*item) for item in items) if d is not None]

    def __len__(self) -> int:
        with self._wake:
            return len(self._items)

    def stats(self) -> dict:
        with self._wake:
            counts = {"received": self._received, "dropped": self._dropped,
                      "queued": len(self._items), "capacity": self.capacity,
                      "per_key": self.per_key}
        return {**counts, "rate_hz": round(self._rate.rate(), 3)}


def subscribe(session: zenoh.Session, key: str, *, capacity: int = 1,
              decode: Callable | None = None, counters: schema.RejectCounter | None = None,
              wake: threading.Condition | None = None,
              stop: threading.Event | None = None, per_key: bool = False) -> Inbox:
    """An Inbox fed by a subscriber on ``key`` (see Inbox).  ``decode`` is one of
    ``schema.decode*``; ``wake``/``stop`` let one thread wait on several inboxes."""
    inbox = Inbox(key, capacity, decode, counters, wake or threading.Condition(),
                  stop or threading.Event(), per_key)
    handler = zenoh.handlers.Callback(inbox._push, inbox._close)
    inbox.subscriber = session.declare_subscriber(key, handler)
    return inbox


# --- stopping on signals ------------------------------------------------------------

class _SignalStop:
    """SIGTERM/SIGINT call ``stop`` from a watcher thread.

    The Python-level handler must not take locks (it runs in the main thread,
    which may hold them), so it only counts; Python's C handler also writes
    the signal number to a wake-up pipe, and a watcher thread blocked on that
    pipe calls ``stop``.  A second signal raises KeyboardInterrupt."""

    def __init__(self, stop: Callable[[str], None]):
        self._stop = stop
        self._count = 0

    def _handler(self, signum, frame) -> None:
        self._count += 1
        if self._count > 1:
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}")

    def _watch(self) -> None:
        while True:
            data = os.read(self._read_fd, 64)
            if not data or self._closing:
                return
            for signum in set(data) & set(STOP_SIGNALS):
                self._stop(f"{signal.Signals(signum).name} received")

    def __enter__(self):
        self._closing = False
        self._read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)
        self._previous_fd = signal.set_wakeup_fd(self._write_fd, warn_on_full_buffer=False)
        self._previous = {sig: signal.signal(sig, self._handler) for sig in STOP_SIGNALS}
        self._thread = threading.Thread(target=self._watch, name="signal-stop", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        signal.set_wakeup_fd(self._previous_fd)
        self._closing = True
        os.write(self._write_fd, b"\0")
        self._thread.join(1.0)
        os.close(self._write_fd)
        os.close(self._read_fd)


# --- the service ----------------------------------------------------------------------

def _jsonable(x):
    if isinstance(x, (np.integer, np.floating, np.bool_)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (set, frozenset)):
        return sorted(x)
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


class Service:
    """A networked fusepose process (see the module docstring).

    ``info_fn()`` returns the service's own figures (rates, counters, stage
    timings) for the info reply; it runs on a zenoh thread, so it must only
    read thread-safe state (RateMeter, LatencyWindow, Timings, RejectCounter
    are).  ``summary`` is the service's configuration as shown in the info
    reply.  ``handle_signals=False`` leaves signals alone (a service that is
    not its process's main thread)."""

    def __init__(self, kind: str, name: str, config: zenoh.Config, prefix: str = DEFAULT_PREFIX,
                 info_fn: Callable[[], dict] | None = None, *, summary: dict | None = None,
                 handle_signals: bool = True):
        self.keys = Keys(prefix)
        self.kind = kind
        self.name = check_name("service name", name)
        self.alive_key = self.keys.alive(name)
        self.info_key = self.keys.info(name)
        self._config = config
        self._info_fn = info_fn
        self._summary = dict(summary or {})
        self._handle_signals = handle_signals
        self._stop = threading.Event()
        self._wake = threading.Condition()
        self.rejects = schema.RejectCounter()
        self.inboxes: list[Inbox] = []
        self.started = time.time()
        self.stop_reason: str | None = None
        self.session: zenoh.Session | None = None
        self._stack: contextlib.ExitStack | None = None

    # lifecycle
    def __enter__(self) -> "Service":
        stack = contextlib.ExitStack()
        try:
            if self._handle_signals and threading.current_thread() is threading.main_thread():
                stack.enter_context(_SignalStop(self.stop))
            self._open(stack)
        except BaseException:
            stack.close()
            raise
        self._stack = stack
        log.info("%s %s up (%s, zid %s)", self.kind, self.name,
                 session_mode(self._config), self.session.zid())
        return self

    def _open(self, stack: contextlib.ExitStack) -> None:
        if session_mode(self._config) == "client":
            log.info("%s %s: waiting for a zenoh router at %s", self.kind, self.name,
                     ", ".join(describe_config(self._config)["connect"]) or "(scouting)")
        session = open_session(self._config, self._stop)
        if session is None:
            raise ServiceStopped(f"{self.kind} {self.name}: {self.stop_reason} before connecting")
        self.session = stack.enter_context(session)
        token = self.session.liveliness().declare_token(self.alive_key)
        stack.callback(token.undeclare)
        queryable = self.session.declare_queryable(self.info_key, self._answer_info)
        stack.callback(queryable.undeclare)

    def __exit__(self, *exc) -> bool:
        self.stop("leaving")
        t0 = time.perf_counter()
        self._stack.close()
        log.info("%s %s down (%s; closed in %.0f ms)", self.kind, self.name, self.stop_reason,
                 (time.perf_counter() - t0) * 1e3)
        return False

    def stop(self, reason: str = "stop requested") -> None:
        """Ask the main loop to end (any thread); wakes every waiting ``get``."""
        with self._wake:
            if not self._stop.is_set():
                self.stop_reason = reason
                self._stop.set()
            self._wake.notify_all()

    @property
    def running(self) -> bool:
        return not self._stop.is_set()

    def sleep(self, seconds: float) -> bool:
        """Wait ``seconds`` unless stopped first; True while still running."""
        return not self._stop.wait(seconds)

    def wait_input(self, timeout: float | None = None) -> bool:
        """Wait until one of this service's inboxes holds a sample (True), or a
        stop or the timeout (False)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._wake:
            while not any(len(i._items) for i in self.inboxes):
                remaining = None if deadline is None else deadline - time.monotonic()
                if self._stop.is_set() or (remaining is not None and remaining <= 0):
                    return False
                self._wake.wait(remaining)
            return True

    # data
    def subscribe(self, key: str, *, capacity: int = 1, decode: Callable | None = None,
                  per_key: bool = False) -> Inbox:
        """An Inbox on ``key`` (capacity 1: newest wins; ``per_key``: newest per key, at
        most ``capacity`` keys); rejects count in ``self.rejects``."""
        inbox = subscribe(self._require_session(), key, capacity=capacity, decode=decode,
                          counters=self.rejects, wake=self._wake, stop=self._stop,
                          per_key=per_key)
        self.inboxes.append(inbox)
        return inbox

    def publisher(self, key: str, **options) -> zenoh.Publisher:
        """``session.declare_publisher(key, **options)``; publish ``schema.encode(msg)``."""
        return self._require_session().declare_publisher(key, **options)

    def serve_json(self, key: str, answer: Callable[[zenoh.Query], Any]) -> zenoh.Queryable:
        """A queryable on ``key`` replying ``answer(query)`` as JSON (on a zenoh
        thread: keep it short, e.g. set a flag the main loop reads)."""
        session = self._require_session()
        return session.declare_queryable(key, lambda q: self._reply_json(q, key, answer))

    def _require_session(self) -> zenoh.Session:
        if self.session is None:
            raise TransportError(f"{self.kind} {self.name}: use the service inside 'with'")
        return self.session

    # info
    def info(self) -> dict:
        """What ``{prefix}/info/{name}`` answers."""
        return {"kind": self.kind, "name": self.name, "version": package_version(),
                "schema_version": schema.SCHEMA_VERSION, "host": socket.gethostname(),
                "pid": os.getpid(), "started": self.started,
                "uptime_s": round(time.time() - self.started, 3),
                "prefix": self.keys.prefix,
                "zenoh": {"zid": str(self.session.zid()) if self.session else None,
                          **describe_config(self._config)},
                "config": self._summary,
                "inputs": {i.key: i.stats() for i in self.inboxes},
                "messages": self.rejects.snapshot(),
                "stats": self._info_fn() if self._info_fn else {}}

    def _answer_info(self, query: zenoh.Query) -> None:
        self._reply_json(query, self.info_key, lambda _q: self.info())

    @staticmethod
    def _reply_json(query: zenoh.Query, key: str, answer: Callable[[zenoh.Query], Any]) -> None:
        try:
            body = json.dumps(answer(query), default=_jsonable)
            query.reply(key, body, encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:  # a bad answer must not take the service down
            log.warning("query on %s failed: %s", key, exc)
            query.reply_err(f"{type(exc).__name__}: {exc}")
        finally:
            query.drop()
