"""``fusepose tracker``: the tracker service (DESIGN §1, §4, §8).

Subscribes every depth camera (``{prefix}/depth/*``, newest frame wins) and
IMU body (``{prefix}/imu/*``, bounded FIFO) under its prefix, tracks each
depth frame with the IMU readings at the frame's capture time, and publishes
a pose message on ``{prefix}/pose/{id}``.  The per-message logic is
``LiveTracker`` (no zenoh inside, tested in-process); it drives the same
``TrackingSession`` the offline evaluation uses.

States of the published poses: ``init`` (before the camera↔IMU alignment,
from the pipeline), ``tracking``, ``imu_only`` (no depth frame for
``--depth-timeout`` s while IMU bundles arrive: poses from the inertial
lookup at ``--imu-only-rate``), ``lost`` (the pipeline found nobody, or no
usable data at all: a pose at ``common.tracker.live.LOST_HZ`` with the last pose).  The
queryable ``{prefix}/calibrate/{id}`` re-initialises (t0) at once.

Given no ``--actor*`` option the tracker calibrates the person's skeleton and
girth (``common.tracker.calibrating``): it tracks on a template actor, with
poses ``init`` and the info's state ``calibrating``, until the first seconds
in which the whole body is seen have been fitted on a worker thread; then the
estimate tracks (the info's ``calibration`` and ``actor_skeleton``).  The
calibrate queryable starts that again too.

Start-up: the actor, the pose database (built when missing), the tracker
factory and a warm-up that compiles every numba kernel the pipeline runs
(``common.tracker.warm_up``) all happen before the service announces itself:
its liveliness token and info mean "ready", and no live frame waits for a
compiler.  The info's config holds each step's duration (``setup_s``).

Time stamps of every stream are mapped onto this host's clock
(``common.tracker.clock``) before IMU readings are paired with depth
frames; published poses keep the frame's own stamp ``t`` (DESIGN §5), so
clients can match them with truth.

Exit status: 0 after SIGTERM/SIGINT, 2 for bad options or data.
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path

from common import config
from common.config import DataError
from common.net.service import Service, ServiceStopped
from common.net.transport import Keys, TransportError, add_zenoh_args, check_name, config_from_args
from common.skeleton import Skeleton
from common.tracker.database import DatabaseError, PoseDatabase
from common.tracker.dense import DenseParams, add_arm_starts_argument
from common.tracker.drift import DriftParams
from common.tracker.factory import TrackerBuildError, calibrating_factory, tracker_factory
from common.tracker.live import LiveSettings, LiveSettingsError, LiveTracker, process_figures
from common.tracker.pipeline import TrackerSettings
from common.tracker.variants import DEFAULT_VARIANT, NAMES as VARIANTS
from common.tracker.warm_up import compile_first, compiled_stamp, warm_up
from common.wire import schema

log = logging.getLogger("fusepose.tracker")

DEFAULT_ID = "tracker0"
# The newest frame of each depth key (at most this many keys): traffic on one key,
# junk included, never pushes out another camera's newest frame.
DEPTH_KEYS = 8
IMU_INBOX = 256          # bundles (2.5 s at 100 Hz): a bounded FIFO between two depth frames
CALIBRATE_WAIT_S = 2.0   # a calibrate query waits this long for the main loop to act
EXIT_USAGE = 2


class TrackerSetupError(RuntimeError):
    """Bad tracker options or data (actor, database): exit status 2."""


# --- actor and database -------------------------------------------------------------------

def load_actor(args: argparse.Namespace, data: Path) -> tuple[Skeleton | None, str]:
    """The actor skeleton of the options and where it came from (see add_parser); None
    without an actor option: the tracker calibrates one from the sensors."""
    try:
        if args.actor:
            path = Path(args.actor)
            if not path.is_file():
                raise TrackerSetupError(f"--actor {path}: no such file")
            meta = json.loads(path.read_text())
            return Skeleton.from_meta(meta), f"file {path.name}"
        if args.actor_from:
            from common.wire.recording import RecordingError, RecordingReader
            path = Path(args.actor_from)
            if not path.is_file():
                raise TrackerSetupError(f"--actor-from {path}: no such recording")
            try:
                meta = RecordingReader(path).meta
            except RecordingError as exc:
                raise TrackerSetupError(f"--actor-from {path}: {exc}") from None
            if not isinstance(meta, dict) or "actor" not in meta:
                raise TrackerSetupError(f"--actor-from {path}: the recording's meta has no actor")
            return Skeleton.from_meta(meta["actor"]), f"recording {path.name}"
        if not args.actor_clip:
            return None, "estimate (calibrated from the sensors)"
        from common.motion import MotionError, load_motion
        clip = args.actor_clip
        try:
            return load_motion(config.resolve_bvh(clip, data)).skeleton, f"clip {clip}"
        except MotionError as exc:
            raise TrackerSetupError(f"actor clip {clip}: {exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TrackerSetupError(f"--actor {args.actor}: not JSON ({exc})") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise TrackerSetupError(f"actor skeleton: expected the layout of Skeleton.to_meta() "
                                f"(joints, parents, offsets): {exc!r}") from None


def load_database(db_path: str | None, data: Path) -> PoseDatabase:
    try:
        if db_path:
            return PoseDatabase.load(Path(db_path))
        return PoseDatabase.load_or_build(data=data)
    except DatabaseError as exc:
        raise TrackerSetupError(str(exc)) from None


# --- calibrate queryable ----------------------------------------------------------------------

class CalibrationRequests:
    """``{prefix}/calibrate/{id}`` queries (zenoh threads) handed to the main loop."""

    def __init__(self, wait_s: float = CALIBRATE_WAIT_S):
        self._cond = threading.Condition()
        self._wait_s = wait_s
        self._requested = 0
        self._done = 0

    def answer(self, query=None) -> dict:
        """The reply to one query, once the main loop has acted (or after ``wait_s``)."""
        with self._cond:
            self._requested += 1
            ticket = self._requested
            done = self._cond.wait_for(lambda: self._done >= ticket, self._wait_s)
        return {"recalibrated": bool(done), "t": time.time(),
                "detail": "t0 alignment reset (and the actor calibration, when it calibrates "
                          "one); the next frontal frame aligns again" if done
                else f"the tracker did not get to it within {self._wait_s:g} s"}

    def serve(self, live: LiveTracker) -> None:
        """On the main thread: carry out pending requests."""
        with self._cond:
            pending = self._requested > self._done
        if pending:
            live.recalibrate()
            with self._cond:
                self._done = self._requested
                self._cond.notify_all()


# --- the service ----------------------------------------------------------------------------

class ServiceFigures:
    """The info reply's ``stats``: the LiveTracker's figures, the newest-wins drops of
    the depth inbox, the IMU inbox's drops and the rejected messages."""

    def __init__(self, live: LiveTracker):
        self.live = live
        self.svc: Service | None = None
        self.inboxes: dict = {}

    def __call__(self) -> dict:
        figures = self.live.info()
        for what, inbox in list(self.inboxes.items()):
            figures[f"{what}_dropped"] = inbox.stats()["dropped"]
        if self.svc is not None:
            figures["rejected"] = self.svc.rejects.snapshot()["rejected"]
        return figures


def run(svc: Service, live: LiveTracker, name: str, figures: ServiceFigures,
        camera: str = "*", body: str = "*") -> None:
    depth = svc.subscribe(svc.keys.depth(camera), capacity=DEPTH_KEYS,
                          decode=schema.decode_depth, per_key=True)
    imu = svc.subscribe(svc.keys.imu(body), capacity=IMU_INBOX, decode=schema.decode_imu)
    pub = svc.publisher(svc.keys.pose(name))
    requests = CalibrationRequests()
    svc.serve_json(svc.keys.calibrate(name), requests.answer)
    figures.svc, figures.inboxes = svc, {"frames": depth, "imu": imu}
    while svc.running:
        svc.wait_input(timeout=max(0.0, live.idle_wait(time.time())))
        requests.serve(live)
        for d in imu.drain():
            live.on_imu(d.key, d.msg, d.t_recv)
        got = depth.get(timeout=0)
        msg = live.on_depth(got.key, got.msg, got.t_recv) if got is not None \
            else live.idle(time.time())
        if msg is not None:
            pub.put(schema.encode(msg))
            if got is not None:
                live.sent(time.time())


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "tracker", help="the tracker service: depth + IMU streams -> poses",
        description="Tracks every depth frame under the prefix with the IMU readings at its "
                    "capture time and publishes poses on {prefix}/pose/{id}.")
    p.add_argument("--id", default=DEFAULT_ID,
                   help=f"tracker name: pose/calibrate/info/alive key (default: {DEFAULT_ID})")
    p.add_argument("--camera", default="*", metavar="SENSOR",
                   help="the depth camera to track ({prefix}/depth/SENSOR; default: every one "
                        "under the prefix); with several persons, one tracker per camera")
    p.add_argument("--body", default="*", metavar="SENSOR",
                   help="the IMU set to pair with it ({prefix}/imu/SENSOR; default: every one)")
    p.add_argument("--variant", choices=VARIANTS, default=DEFAULT_VARIANT,
                   help=f"tracker variant (default: {DEFAULT_VARIANT}, the most accurate; "
                        "hdb is the paper's method; docs/benchmark.md)")
    g = p.add_argument_group("actor (the person's skeleton; default: calibrated from the first "
                             "seconds of depth in which the whole body is seen, the info's "
                             "calibration; the calibrate queryable starts it again)")
    x = g.add_mutually_exclusive_group()
    x.add_argument("--actor", metavar="JSON", help="a skeleton as Skeleton.to_meta() writes it "
                                                   "(joints, parents, offsets in metres)")
    x.add_argument("--actor-from", metavar="REC", help="the actor of a recording's meta")
    x.add_argument("--actor-clip", metavar="CLIP",
                   help="the actor of a mocap clip (as the synthetic gateways' --bvh)")
    p.add_argument("--db", help="pose database file (default: the cached one, built when missing)")
    p.add_argument("--depth-timeout", type=float, default=LiveSettings.depth_timeout_s,
                   metavar="S", help="no depth frame for S seconds: imu_only "
                                     f"(default: {LiveSettings.depth_timeout_s})")
    p.add_argument("--imu-only-rate", type=float, default=LiveSettings.imu_only_hz, metavar="HZ",
                   help=f"pose rate in imu_only (default: {LiveSettings.imu_only_hz:g})")
    p.add_argument("--trust-clocks", action="store_true",
                   help="pair IMU and depth on the senders' stamps as they are, not on "
                        "clock-offset-corrected ones (all hosts on NTP/PTP)")
    p.add_argument("--drift-correction", action="store_true",
                   help="correct each forearm and lower-leg IMU's heading drift from the depth "
                        "fit (for sensors that drift tens of degrees a minute; its offsets in "
                        "the info's imu_heading_offsets_deg)")
    p.add_argument("--threads", type=config.positive_int, default=TrackerSettings.threads,
                   metavar="N", help="threads the dense stage solves a frame's starts on at "
                                     f"once (default: {TrackerSettings.threads}; 1: one "
                                     "after another; the poses are the same)")
    add_arm_starts_argument(p)
    p.add_argument("--data", help="data folder (default: $FUSEPOSE_DATA or ../shared/data)")
    add_zenoh_args(p)
    return p


def _setup(args: argparse.Namespace):
    """Everything before the service announces itself: options, actor, database, the
    tracker factory and the warm-up that compiles every kernel (each step logged and
    timed, so a slow first start says why)."""
    name = check_name("--id", args.id)
    for option, value in (("--camera", args.camera), ("--body", args.body)):
        if value != "*":
            check_name(option, value)
    keys = Keys(args.prefix)
    zconfig = config_from_args(args)
    try:
        settings = LiveSettings(depth_timeout_s=args.depth_timeout,
                                imu_only_hz=args.imu_only_rate, trust_clocks=args.trust_clocks)
    except LiveSettingsError as exc:
        raise TrackerSetupError(str(exc)) from None
    data = config.data_dir(args.data)
    actor, actor_source = load_actor(args, data)
    steps = SetupSteps()
    db = steps.run("database", "pose database", lambda: load_database(args.db, data))
    tracker_settings = TrackerSettings(drift=DriftParams() if args.drift_correction else None,
                                       threads=args.threads,
                                       dense=DenseParams(arm_starts=args.arm_starts))
    calibrating = None
    try:
        if actor is None:
            calibrating = steps.run(
                "actor", "body model and database fitted to the template actor",
                lambda: calibrating_factory(db, args.variant, data, tracker_settings,
                                            background=True))
            make = calibrating.factory
        else:
            make = steps.run("actor", "body model and database fitted to the actor",
                             lambda: tracker_factory(actor, db, args.variant, data,
                                                     tracker_settings))
    except TrackerBuildError as exc:
        raise TrackerSetupError(str(exc)) from None
    spec = {"actor": None if actor is None else actor.to_meta(), "db": args.db,
            "variant": args.variant, "data": str(data), "drift": bool(args.drift_correction),
            "threads": args.threads}
    stamp = compiled_stamp(config.cache_dir(), f"{args.variant} {actor is None}")
    if steps.run("compile", "compiling the kernels in a child process (first start)",
                 lambda: compile_first(stamp, compile_child, spec)):
        log.info("set-up: kernels compiled into numba's cache")
    warm = steps.run("warm_up", "warm-up (compiling every kernel)",
                     lambda: warm_up(make, data, calibrating=calibrating))
    log.info("warm-up: %d frames tracked (%s): every kernel compiled; RSS %s MB", warm.frames,
             ", ".join(f"{k} {v}" for k, v in sorted(warm.states.items())),
             process_figures()["rss_mb"])
    live = LiveTracker(name, make, settings, calibrating=calibrating)
    summary = {"variant": args.variant, "camera": args.camera, "body": args.body,
               "actor": actor_source,
               "actor_skeleton": make.actor.to_meta(), "database": len(db),
               "depth_timeout_s": settings.depth_timeout_s, "imu_only_hz": settings.imu_only_hz,
               "trust_clocks": settings.trust_clocks,
               "drift_correction": bool(args.drift_correction), "threads": args.threads,
               "arm_starts": args.arm_starts,
               "setup_s": steps.seconds, "warm_up": warm.to_info()}
    return name, keys, zconfig, live, summary


def compile_child(spec: dict) -> None:
    """The child of ``compile_first``: the tracker's factory built again from ``spec``
    and warmed up, which fills numba's on-disk cache."""
    data = Path(spec["data"])
    db = load_database(spec["db"], data)
    settings = TrackerSettings(drift=DriftParams() if spec["drift"] else None,
                               threads=spec["threads"])
    if spec["actor"] is None:
        calibrating = calibrating_factory(db, spec["variant"], data, settings)
        warm_up(calibrating.factory, data, calibrating=calibrating)
    else:
        warm_up(tracker_factory(Skeleton.from_meta(spec["actor"]), db, spec["variant"], data,
                                settings), data)


class SetupSteps:
    """Runs the start-up steps, logging each one and its duration."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    def run(self, key: str, label: str, step):
        log.info("set-up: %s ...", label)
        began = time.perf_counter()
        out = step()
        self.seconds[key] = round(time.perf_counter() - began, 2)
        log.info("set-up: %s done in %.1f s", label, self.seconds[key])
        return out


def main(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO,
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
    # Set-up can take minutes on a fresh machine (database, compilation): a SIGTERM
    # then stops it as Ctrl-C does, cleanly, before anything was announced.
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        name, keys, zconfig, live, summary = _setup(args)
    except (TrackerSetupError, TransportError, DataError, FileNotFoundError) as exc:
        print(f"fusepose tracker: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        log.info("tracker stopped during set-up")
        return 0
    finally:
        signal.signal(signal.SIGTERM, previous)
    figures = ServiceFigures(live)
    try:
        with Service("tracker", name, zconfig, keys.prefix, info_fn=figures,
                     summary=summary) as svc:
            run(svc, live, name, figures, args.camera, args.body)
        log.info("tracker %s stopped: %s", name, svc.stop_reason)
        return 0
    except ServiceStopped:
        return 0
    except TransportError as exc:
        print(f"fusepose tracker: {exc}", file=sys.stderr)
        return EXIT_USAGE


def _standalone(argv: list[str]) -> int:
    """``python -m services.tracker ...`` (the same as ``fusepose tracker``)."""
    parser = argparse.ArgumentParser(prog="fusepose")
    add_parser(parser.add_subparsers(dest="command", required=True))
    return main(parser.parse_args(["tracker", *argv]))


if __name__ == "__main__":
    sys.exit(_standalone(sys.argv[1:]))
