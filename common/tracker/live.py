"""What the tracker service does per message, without zenoh (docs/tracker_service.md).

:class:`LiveTracker` drives the same :class:`~common.tracker.session.TrackingSession`
that ``fusepose eval`` runs, from three parts with one job each:

- :class:`StreamTimes`: every stream's stamps mapped onto this host's clock
  (``common.tracker.clock``) before IMU readings are paired with depth frames;
- :class:`IdlePolicy`: without depth frames, when a pose is due and which kind
  (``imu_only`` while IMU bundles arrive, else a ``lost`` heartbeat);
- :class:`LiveFigures`: counts, states, rates, latencies and stage timings for
  the service's info reply (read on another thread).

Times are UNIX seconds.  Published poses keep the frame's own stamp ``t``
(DESIGN §5), so clients can match them with truth.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import os
import resource
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from common.camera import Intrinsics, kinect_v1
from common.net.service import LatencyWindow, RateMeter, Timings
from common.sensors import IMU_NAMES
from common.tracker.calibrating import Calibrating
from common.tracker.clock import StreamClocks
from common.tracker.pipeline import Tracker, TrackResult
from common.tracker.session import TrackingSession
from common.wire import schema

log = logging.getLogger("fusepose.tracker")

LOST_HZ = 2.0            # "lost" poses while no usable data arrives: a heartbeat
MAX_WAIT_S = 0.05        # the main loop looks at calibration requests at least this often


class LiveSettingsError(ValueError):
    """A live setting out of range."""


@dataclass(frozen=True)
class LiveSettings:
    depth_timeout_s: float = 0.5   # no depth frame for this long: imu_only (or lost)
    imu_timeout_s: float = 0.25    # no IMU bundle for this long: IMUs not arriving
    imu_only_hz: float = 20.0      # pose rate without depth
    trust_clocks: bool = False     # pair on the senders' stamps as they are (hosts on NTP/PTP)

    def __post_init__(self):
        for name in ("depth_timeout_s", "imu_timeout_s", "imu_only_hz"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise LiveSettingsError(f"{name.replace('_', ' ')} must be > 0, got {value!r}")


class StreamTimes:
    """A stream's stamp on this host's clock (or as sent, with ``trust_clocks``)."""

    def __init__(self, trust_clocks: bool = False):
        self.trust_clocks = trust_clocks
        self.clocks = StreamClocks()

    def local(self, key: str, t: float, t_recv: float) -> float:
        mapped = self.clocks.observe(key, t, t_recv)
        return t if self.trust_clocks else mapped


class IdlePolicy:
    """When a pose is due without depth frames, from the receive times of both streams."""

    def __init__(self, settings: LiveSettings):
        self.settings = settings
        self.last_depth: float | None = None   # receive time of the newest frame
        self.last_imu: float | None = None     # receive time of the newest bundle
        self._last_pose = -math.inf

    def depth_flowing(self, now: float) -> bool:
        last = self.last_depth
        return last is not None and now - last < self.settings.depth_timeout_s

    def imu_flowing(self, now: float) -> bool:
        return self.last_imu is not None and now - self.last_imu < self.settings.imu_timeout_s

    def _period(self, now: float) -> float:
        return 1.0 / (self.settings.imu_only_hz if self.imu_flowing(now) else LOST_HZ)

    def wait(self, now: float) -> float:
        """Seconds until a pose may be due."""
        if self.depth_flowing(now):
            return min(MAX_WAIT_S, self.last_depth + self.settings.depth_timeout_s - now)
        return min(MAX_WAIT_S, max(0.0, self._last_pose + self._period(now) - now))

    def due(self, now: float) -> bool:
        """Whether a pose without depth is due now (and, if so, counts it as made)."""
        period = self._period(now)
        if self.depth_flowing(now) or now - self._last_pose < period:
            return False
        # On a grid of periods, so the loop's wake-ups (every IMU bundle) do not slow the rate.
        late = now - self._last_pose >= 2 * period
        self._last_pose = now if late else self._last_pose + period
        return True


class StageStats:
    """Mean and p95 per pipeline stage over the last ``size`` frames (thread-safe)."""

    def __init__(self, size: int = 1000):
        self._size = size
        self._stages: dict[str, deque] = {}
        self._lock = threading.Lock()

    def add(self, timings_ms: dict[str, float]) -> None:
        with self._lock:
            for stage, ms in timings_ms.items():
                self._stages.setdefault(stage, deque(maxlen=self._size)).append(ms)

    def snapshot(self) -> dict:
        with self._lock:
            stages = {k: np.array(v) for k, v in self._stages.items()}
        return {k: {"mean_ms": float(v.mean()), "p95_ms": float(np.percentile(v, 95))}
                for k, v in stages.items() if v.size}


def process_figures() -> dict:
    """This process's memory and CPU: current and peak RSS (MB), CPU seconds."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    rss = None
    try:
        with open("/proc/self/statm") as f:
            rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        pass
    return {"rss_mb": None if rss is None else round(rss, 1),
            "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
            "cpu_s": round(usage.ru_utime + usage.ru_stime, 3)}


class LiveFigures:
    """What the service reports: written on the main thread, read by ``snapshot``
    on a zenoh thread."""

    def __init__(self):
        self._lock = threading.Lock()
        self.state = "lost"
        self.imu_missing: tuple[str, ...] = ()
        self.counts: Counter = Counter()
        self.states: Counter = Counter()
        self.lookups: Counter = Counter()
        self.last_pipeline_error: str | None = None
        self.rate = RateMeter()
        self.capture_to_publish = LatencyWindow()
        self.receive_to_publish = LatencyWindow()
        # One frame's way through this host, step by step (docs/tracker_service.md).
        self.frame_way = Timings()
        self.stages = StageStats()

    def count(self, what: str, n: int = 1) -> None:
        with self._lock:
            self.counts[what] += n

    def pipeline_error(self, text: str) -> None:
        with self._lock:
            self.counts["pipeline_errors"] += 1
            self.last_pipeline_error = text

    def pose(self, msg: schema.PoseMessage, result: TrackResult,
             t_recv: float | None) -> None:
        """A published pose; ``t_recv``: its depth frame's receive time (None without one)."""
        with self._lock:
            if msg.state != self.state:
                log.info("state %s -> %s", self.state, msg.state)
            if msg.imu_missing != self.imu_missing:
                log.info("IMUs missing: %s", ", ".join(msg.imu_missing) or "none")
            self.state, self.imu_missing = msg.state, msg.imu_missing
            self.states[msg.state] += 1
            self.lookups[msg.lookup] += 1
            self.counts["poses"] += 1
            if t_recv is not None:
                self.counts["frames_tracked"] += 1
        self.rate.tick()
        if t_recv is not None:
            self.stages.add(result.timings_ms)
            self.capture_to_publish.add(msg.t_pub - msg.t)
            self.receive_to_publish.add(msg.t_pub - t_recv)

    def snapshot(self) -> dict:
        with self._lock:
            counts, states, lookups = dict(self.counts), dict(self.states), dict(self.lookups)
            state, error, missing = self.state, self.last_pipeline_error, self.imu_missing
        poses = sum(lookups.values())
        return {"state": state, "imu_missing": list(missing),
                "pose_rate_hz": round(self.rate.rate(), 3),
                "capture_to_publish": self.capture_to_publish.snapshot(),
                "receive_to_publish": self.receive_to_publish.snapshot(),
                "frame_way_ms": self.frame_way.snapshot(),
                "stages_ms": self.stages.snapshot(),
                "frames_tracked": counts.get("frames_tracked", 0),
                "imu_bundles": counts.get("imu_bundles", 0),
                "poses": poses, "states": states,
                "lookup_share": {k: v / poses for k, v in sorted(lookups.items())},
                "calibrations": counts.get("calibrations", 0),
                "tracker_rebuilds": counts.get("tracker_rebuilds", 0),
                "pipeline_errors": counts.get("pipeline_errors", 0),
                "last_pipeline_error": error,
                "process": process_figures()}


class LiveTracker:
    """``on_imu``/``on_depth`` take a decoded message, its stream key and local
    receive time; ``on_depth`` and ``idle`` return the pose message to publish
    (``idle`` only when one is due without depth).  ``info`` may run on another
    thread; everything else runs on the service's main thread."""

    def __init__(self, name: str, make_tracker: Callable[[Intrinsics], Tracker],
                 settings: LiveSettings = LiveSettings(), clock: Callable[[], float] = time.time,
                 default_intrinsics: Intrinsics | None = None,
                 calibrating: Calibrating | None = None):
        self.name = name
        self.settings = settings
        self._make_tracker = make_tracker
        self.calibrating = calibrating   # the actor calibration, when given no actor
        self.intrinsics = default_intrinsics or kinect_v1()
        self.session = TrackingSession(make_tracker(self.intrinsics), name, clock=clock,
                                       calibrating=calibrating)
        self.times = StreamTimes(settings.trust_clocks)
        self.idle_policy = IdlePolicy(settings)
        self.figures = LiveFigures()
        self._newest_imu: tuple[float, float] | None = None  # (its stamp, stamp on our clock)
        self._clock = clock
        self._tracked_at: float | None = None   # when the newest depth pose was made

    @property
    def tracker(self) -> Tracker:
        return self.session.tracker

    def on_imu(self, key: str, bundle: schema.ImuBundle, t_recv: float) -> None:
        t_local = self.times.local(key, bundle.t, t_recv)
        self.session.on_imu(dataclasses.replace(bundle, t=t_local))
        self.idle_policy.last_imu, self._newest_imu = t_recv, (bundle.t, t_local)
        self.figures.count("imu_bundles")

    def on_depth(self, key: str, frame: schema.DepthFrame,
                 t_recv: float) -> schema.PoseMessage | None:
        intr = frame.intrinsics()
        if intr != self.intrinsics:
            log.info("camera %s: %dx%d, fx %.1f: tracker rebuilt for it", frame.sensor,
                     intr.width, intr.height, intr.fx)
            make = self._make_tracker if self.calibrating is None else self.calibrating.factory
            self.session.tracker = make(intr)
            self.intrinsics = intr
            self.figures.count("tracker_rebuilds")
        t_local = self.times.local(key, frame.t, t_recv)
        t_start = self._clock()
        # The session pairs IMU readings on the frame's t: give it the frame on our
        # clock; the pose keeps the sender's stamp (DESIGN §5: the capture time).
        try:
            msg, result = self.session.on_depth(dataclasses.replace(frame, t=t_local),
                                                stamp=frame.t)
        except ValueError as exc:
            # A frame a stage's input checks refuse: counted and skipped; the next frame
            # is tracked afresh and the service keeps running.
            self.figures.pipeline_error(f"{type(exc).__name__}: {exc}")
            log.warning("frame %d of %s not tracked: %s: %s", frame.seq, key,
                        type(exc).__name__, exc)
            return None
        self.idle_policy.last_depth = t_recv
        self.figures.pose(msg, result, t_recv)
        way = self.figures.frame_way
        way.add("capture_to_receive", t_recv - frame.t)   # raw stamps, as capture_to_publish
        way.add("receive_to_start", t_start - t_recv)
        self._tracked_at = self._clock()
        way.add("tracking", self._tracked_at - t_start)
        return msg

    def sent(self, t_sent: float) -> None:
        """The pose of the frame ``on_depth`` just tracked left for the wire at
        ``t_sent``: its encoding and publishing, the last step of its way here."""
        if self._tracked_at is not None:
            self.figures.frame_way.add("encode_and_put", t_sent - self._tracked_at)
            self._tracked_at = None

    def idle_wait(self, now: float) -> float:
        """Seconds until ``idle`` may have a pose to publish."""
        return self.idle_policy.wait(now)

    def idle(self, now: float) -> schema.PoseMessage | None:
        """Without depth frames for ``depth_timeout_s``: an ``imu_only`` pose at
        ``imu_only_hz`` while IMU bundles arrive (and t0 was done), else a ``lost``
        pose at LOST_HZ; None when depth is flowing or no pose is due yet."""
        if not self.idle_policy.due(now):
            return None
        made, stamp = None, now
        if self.idle_policy.imu_flowing(now):
            stamp, t_local = self._newest_imu
            made = self.session.imu_only(t_local, stamp)
        msg, result = made if made is not None else self.session.held(stamp)
        self.figures.pose(msg, result, None)
        return msg

    def recalibrate(self) -> None:
        """Re-initialise (t0) now: the next frontal frame fixes the alignment again; a
        tracker that calibrates its actor starts that again too."""
        self.session.recalibrate()
        self.figures.count("calibrations")
        log.info("re-initialised (t0): waiting for a frontal frame%s",
                 "" if self.calibrating is None else "; actor calibration restarted")

    def info(self) -> dict:
        drift = self.session.tracker.drift
        figures = self.figures.snapshot()
        cal = self.calibrating
        if cal is not None:
            figures["calibration"] = cal.snapshot()
            if cal.active:
                figures["state"] = "calibrating"
        fitted = self.session.tracker.model.fitted
        return {**figures, "clock_offsets": self.times.clocks.snapshot(),
                # The skeleton tracked with now (the estimate, once calibrated).
                "actor_skeleton": fitted.actor.to_meta(), "girth": fitted.girth,
                "trust_clocks": self.settings.trust_clocks,
                # Each IMU's heading correction (common.tracker.drift); None when off.
                "imu_heading_offsets_deg": None if drift is None else
                dict(zip(IMU_NAMES, np.degrees(drift.offset).round(2).tolist()))}
