"""``fusepose record -o REC [--keys ...]``: any keys of the key space into a recording.

The recorder is a ``Service`` (kind "recorder") subscribed to its key
expressions.  Zenoh's callbacks only queue samples (bounded FIFO inboxes,
DEPTH_CAPACITY for expressions that may carry depth frames, OTHER_CAPACITY
for the rest; a full inbox drops its oldest sample and counts it); the main
thread merges them by receive time and appends each as ``[key, t_recv,
payload]`` with the payload byte-exact as published, flushed to the
operating system at once, so a recorder killed with SIGKILL leaves every
record it wrote.

Every payload is recorded, even one that does not decode (the file is a
faithful log); it is counted as rejected under its key.  Valid messages feed
a per-key ``SeqGaps`` (lost, duplicate, late samples, restarts), shown live in
the info reply and in the summary printed at the end.

The header's meta says what a replay or ``fusepose eval`` needs: the
recorder, host, prefix and keys, the info the gateways publish about their
sources (``services``) and the actor skeleton: from ``--actor`` /
``--actor-from``, else from the gateways' info (a tracker's when no gateway
publishes one).  The header is written when
the first sample arrives (or at a stop without any), so gateways started
after the recorder are still asked.
"""
from __future__ import annotations

import argparse
import heapq
import json
import logging
import os
import socket
import sys
import threading
import time
from pathlib import Path

import zenoh

from common.net.service import Delivery, RateMeter, Service, ServiceStopped
from common.net.transport import (Keys, TransportError, add_zenoh_args, check_name,
                                  config_from_args, zenoh_message)
from common.skeleton import Skeleton
from common.wire import schema
from common.wire.rec_info import SeqGaps
from common.wire.recording import MAX_OBJECT_BYTES, RecordingError, RecordingReader, RecordingWriter

log = logging.getLogger("fusepose.recorder")

DEFAULT_KEYS = ("depth/*", "imu/*", "truth/*", "pose/*")
DEPTH_CAPACITY = 64      # ~2 s of 30 Hz depth frames (~10 MB at 320x240)
OTHER_CAPACITY = 4096    # ~40 s of 100 Hz IMU bundles
INFO_TIMEOUT_S = 1.0
POLL_S = 0.5             # longest wait for input between checks of --seconds
SOURCE = "fusepose record"
SOURCE_KINDS = ("gateway", "tracker")   # the services whose info goes into the meta
RECORD_OVERHEAD = 64     # bytes of a record besides its key and payload (msgpack headers, t_recv)


class RecorderError(ValueError):
    """Bad recorder options (exit status 2)."""


# --- command line ------------------------------------------------------------------

def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "record", help="record any keys (depth, imu, truth, pose) into a recording",
        description="Records every sample on the key expressions into a recording "
                    "(DESIGN §6), payloads as published.")
    p.add_argument("-o", "--output", required=True, metavar="REC", help="recording to write")
    p.add_argument("--keys", nargs="+", default=list(DEFAULT_KEYS), metavar="KEYEXPR",
                   help="key expressions under the prefix (e.g. depth/* pose/trk), or absolute "
                        f"with a leading '/' (default: {' '.join(DEFAULT_KEYS)})")
    p.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds "
                                                              "(default: on SIGTERM/SIGINT)")
    p.add_argument("--name", help="service name (default: recorder-HOST-PID)")
    p.add_argument("--fsync", action="store_true",
                   help="sync every record to disk (survives a power cut; slower)")
    g = p.add_argument_group("actor (for fusepose eval; default: from the gateways' info)")
    x = g.add_mutually_exclusive_group()
    x.add_argument("--actor", metavar="JSON", help="a skeleton file as Skeleton.to_meta() "
                                                   "writes it (joints, parents, offsets in metres)")
    x.add_argument("--actor-from", metavar="REC", help="the actor of a recording's meta")
    add_zenoh_args(p)
    return p


def resolve_keys(exprs: list[str], keys: Keys) -> list[str]:
    """Absolute key expressions: relative ones go under the prefix, a leading '/'
    (or the prefix itself) marks an absolute one.  Overlapping expressions are
    refused: each sample would be recorded twice."""
    resolved = []
    for expr in exprs:
        if expr.startswith("/"):
            full = expr[1:]
        elif expr == keys.prefix or expr.startswith(keys.prefix + "/"):
            full = expr
        else:
            full = f"{keys.prefix}/{expr}"
        try:
            zenoh.KeyExpr(full)
        except zenoh.ZError as exc:
            raise RecorderError(f"--keys {expr!r}: {zenoh_message(exc)}") from None
        for other in resolved:
            if zenoh.KeyExpr(full).intersects(zenoh.KeyExpr(other)):
                raise RecorderError(f"--keys {other} and {full} overlap: "
                                    "their samples would be recorded twice")
        resolved.append(full)
    return resolved


def inbox_capacity(expr: str, keys: Keys) -> int:
    may_be_depth = zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(keys.depth("*")))
    return DEPTH_CAPACITY if may_be_depth else OTHER_CAPACITY


def given_actor(args: argparse.Namespace) -> tuple[dict, str] | None:
    """The actor of ``--actor`` / ``--actor-from`` (checked) and where it came from."""
    if args.actor:
        path = Path(args.actor)
        if not path.is_file():
            raise RecorderError(f"--actor {path}: no such file")
        try:
            meta = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RecorderError(f"--actor {path}: not JSON ({exc})") from None
        where = f"file {path.name}"
    elif args.actor_from:
        path = Path(args.actor_from)
        try:
            meta = RecordingReader(path).meta.get("actor")
        except RecordingError as exc:
            raise RecorderError(f"--actor-from: {exc}") from None
        if meta is None:
            raise RecorderError(f"--actor-from {path}: the recording's meta has no actor")
        where = f"recording {path.name}"
    else:
        return None
    try:
        return Skeleton.from_meta(meta).to_meta(), where
    except (KeyError, TypeError, ValueError) as exc:
        raise RecorderError(f"actor skeleton of the {where}: expected the layout of "
                            f"Skeleton.to_meta() (joints, parents, offsets): {exc!r}") from None


def check_output(path: Path) -> Path:
    if path.is_dir():
        raise RecorderError(f"-o {path}: is a folder")
    if not path.parent.is_dir():
        raise RecorderError(f"-o {path}: folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise RecorderError(f"-o {path}: folder {path.parent} is not writable")
    return path


# --- what the network says about the sources ---------------------------------------

def ask_services(session: zenoh.Session, keys: Keys) -> dict[str, dict]:
    """Info replies of the gateways and trackers, by name; error and non-JSON replies skipped."""
    found = {}
    for reply in session.get(keys.info("*"), timeout=INFO_TIMEOUT_S):
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_string())
            name = keys.name_of(str(reply.ok.key_expr))
        except (ValueError, TransportError):   # not UTF-8, not JSON, not our prefix
            continue
        if isinstance(info, dict) and info.get("kind") in SOURCE_KINDS:
            found[name] = info
    return found


def source_meta(infos: dict[str, dict]) -> dict:
    """``services`` (kind, host, config of each; the actor kept once, at top level),
    ``actor``/``actor_from`` (a depth gateway's first, else a tracker's: the skeleton
    it tracks with), ``trackers`` (each tracker's own skeleton and variant: its poses
    are exported on it) and ``fps`` of the gateways."""
    services, actors, fps = {}, [], None
    tracked = {}
    for name in sorted(infos):
        info = infos[name]
        config = dict(info["config"]) if isinstance(info.get("config"), dict) else {}
        actor = config.pop("actor", None)
        skeleton = config.pop("actor_skeleton", None)
        if info.get("kind") == "tracker" and isinstance(skeleton, dict):
            tracked.setdefault(name, skeleton)
        if info.get("kind") == "gateway" and isinstance(actor, dict):
            actors.append((config.get("gateway") != "depth", name, actor))
        if info.get("kind") == "gateway" and config.get("gateway") == "depth" and fps is None:
            fps = config.get("fps")
        services[name] = {"kind": info.get("kind"), "host": info.get("host"), "config": config}
    meta = {"services": services}
    if actors:
        _, name, actor = min(actors, key=lambda a: a[:2])
        if any(a[2] != actor for a in actors):
            log.warning("the gateways publish different actors; recording the one of %s", name)
        meta.update(actor=actor, actor_from=f"gateway {name}")
    elif tracked:
        name = min(tracked)
        meta.update(actor=tracked[name], actor_from=f"tracker {name}")
    if tracked:
        meta["trackers"] = {name: {"actor": skeleton,
                                   "variant": services[name]["config"].get("variant")}
                            for name, skeleton in tracked.items()}
    if isinstance(fps, (int, float)) and not isinstance(fps, bool):
        meta["fps"] = float(fps)
    return meta


# --- recording ---------------------------------------------------------------------------

class KeyStats:
    """What the recorder saw on one key (main thread writes, info thread reads)."""

    def __init__(self):
        self.records = 0
        self.bytes = 0
        self.t_first: float | None = None
        self.t_last: float | None = None
        self.seqs = SeqGaps()
        self.rate = RateMeter()

    def snapshot(self, rejects: dict) -> dict:
        span = (self.t_last - self.t_first) if self.records > 1 else 0.0
        return {"records": self.records, "bytes": self.bytes, **self.seqs.snapshot(),
                "rejected": rejects.get("rejected", 0), "reasons": rejects.get("reasons", {}),
                "rate_hz": round(self.rate.rate(), 3),
                "mean_rate_hz": round((self.records - 1) / span, 3) if span > 0 else 0.0}


class Recorder:
    """Writes deliveries into ``path``; the header is written with the first one."""

    def __init__(self, path: Path, svc: Service, meta: dict, *, fsync: bool = False):
        self.path, self.svc, self.meta, self.fsync = path, svc, meta, fsync
        self.writer: RecordingWriter | None = None
        self._keys: dict[str, KeyStats] = {}
        self._lock = threading.Lock()
        self.started = time.time()

    def ask_sources(self) -> None:
        """Meta from the gateways' info; an actor given on the command line wins."""
        found = source_meta(ask_services(self.svc.session, self.svc.keys))
        if "actor" in self.meta:
            found.pop("actor", None)
            found.pop("actor_from", None)
        self.meta.update(found)

    def open(self) -> None:
        if self.writer is not None:
            return
        if "actor" not in self.meta or not self.meta.get("services"):
            self.ask_sources()   # gateways that came up after the recorder started
        if "actor" not in self.meta:
            log.warning("no actor skeleton (give --actor or --actor-from): "
                        "fusepose eval cannot track this recording")
        self.writer = RecordingWriter(self.path, self.meta, fsync=self.fsync)
        log.info("recording into %s", self.path)

    def record(self, batch: list[Delivery]) -> None:
        if not batch:
            return
        self.open()
        for d in batch:
            # Readers refuse objects above MAX_OBJECT_BYTES: writing one would make the
            # rest of the file unreadable, so it is counted instead.
            if len(d.payload) + len(d.key.encode()) + RECORD_OVERHEAD > MAX_OBJECT_BYTES:
                self.svc.rejects.reject("too-large-to-record", d.key)
                log.warning("%s: a %d-byte payload is too large to record; skipped",
                            d.key, len(d.payload))
                continue
            self.writer.write(d.key, d.t_recv, d.payload)
            self._count(d)

    def _count(self, d: Delivery) -> None:
        try:
            msg = schema.decode(d.payload, self.svc.rejects, key=d.key)
        except schema.SchemaError:
            msg = None
        with self._lock:
            s = self._keys.get(d.key)
            if s is None:
                s = self._keys[d.key] = KeyStats()
            s.records += 1
            s.bytes += len(d.payload)
            s.t_first = d.t_recv if s.t_first is None else s.t_first
            s.t_last = d.t_recv
            if msg is not None:
                s.seqs.add(msg.seq)
        s.rate.tick()

    def close(self) -> None:
        self.open()      # a stop before any sample still leaves a (header-only) recording
        self.writer.close()

    def stats(self) -> dict:
        rejects = self.svc.rejects.snapshot()["keys"]
        with self._lock:   # a key whose every payload was too large has only rejects
            keys = {k: self._keys.get(k, KeyStats()).snapshot(rejects.get(k, {}))
                    for k in sorted(set(self._keys) | set(rejects))}
        return {"output": str(self.path), "recording": self.writer is not None,
                "records": sum(s["records"] for s in keys.values()),
                "bytes": sum(s["bytes"] for s in keys.values()),
                "dropped": sum(i.stats()["dropped"] for i in self.svc.inboxes),
                "actor": self.meta.get("actor_from"), "keys": keys}

    def summary(self) -> str:
        st = self.stats()
        seconds = time.time() - self.started
        lines = [f"recorded {st['records']} records ({st['bytes'] / 1e6:.1f} MB) in "
                 f"{seconds:.1f} s into {self.path}; {st['dropped']} dropped by the recorder "
                 f"(inbox full); actor: {st['actor'] or 'none'}"]
        for key, s in st["keys"].items():
            lines.append(f"  {key:<28} {s['records']:6d} records {s['mean_rate_hz']:7.2f} Hz "
                         f"{s['lost']:4d} lost {s['duplicates']:3d} dup {s['out_of_order']:3d} "
                         f"late {s['restarts']:2d} restarts {s['rejected']:4d} rejected")
        if not st["keys"]:
            lines.append("  nothing received on " + " ".join(self.meta["keys"]))
        return "\n".join(lines)


def run(svc: Service, recorder: Recorder, exprs: list[str], seconds: float | None) -> None:
    inboxes = [svc.subscribe(e, capacity=inbox_capacity(e, svc.keys)) for e in exprs]
    log.info("recording %s", " ".join(exprs))
    recorder.ask_sources()
    deadline = None if seconds is None else time.monotonic() + seconds
    while svc.running:
        remaining = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
        if remaining <= 0:
            svc.stop(f"{seconds:g} s recorded")
            break
        svc.wait_input(remaining)
        recorder.record(merged(inboxes))
    recorder.record(merged(inboxes))   # what came before the stop


def merged(inboxes) -> list[Delivery]:
    """Every queued sample, by receive time (each key keeps its arrival order)."""
    return list(heapq.merge(*(i.drain() for i in inboxes), key=lambda d: d.t_recv))


def _fail(message: str, status: int = 2) -> int:
    print(f"fusepose record: {message}", file=sys.stderr)
    return status


def main(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO,
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        if args.seconds is not None and not args.seconds > 0:
            raise RecorderError(f"--seconds must be > 0, got {args.seconds}")
        keys = Keys(args.prefix)
        exprs = resolve_keys(args.keys, keys)
        name = check_name("--name", args.name or f"recorder-{socket.gethostname()}-{os.getpid()}")
        path = check_output(Path(args.output))
        actor = given_actor(args)
        zconfig = config_from_args(args)
    except (RecorderError, TransportError) as exc:
        return _fail(str(exc))
    meta = {"source": SOURCE, "recorder": name, "host": socket.gethostname(),
            "prefix": keys.prefix, "keys": exprs, "started": time.time()}
    if actor is not None:
        meta.update(actor=actor[0], actor_from=actor[1])
    recorder = None
    try:
        with Service("recorder", name, zconfig, keys.prefix,
                     summary={"output": str(path), "keys": exprs, "fsync": args.fsync},
                     info_fn=lambda: recorder.stats() if recorder else {}) as svc:
            recorder = Recorder(path, svc, meta, fsync=args.fsync)
            try:
                run(svc, recorder, exprs, args.seconds)
            finally:
                recorder.close()
    except ServiceStopped:
        return 0
    except TransportError as exc:
        return _fail(str(exc))
    except (RecordingError, OSError) as exc:
        return _fail(f"cannot write {path}: {exc}", 1)
    print(recorder.summary())
    return 0
