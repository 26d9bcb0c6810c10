"""The actor calibration's cycle in a tracking session: collect, solve, switch.

A session that was given no actor tracks on the template (the tracker built
from ``factory``) while :class:`Calibrating` collects its frames
(``common.tracker.calibration``); once enough are there it solves for the
actor, builds the tracker of the estimate through ``rebuild`` and hands it to
the session, which carries on with it from the same alignment and last pose.
``fusepose eval`` solves in line (the frames after it are tracked on the
estimate); the live service solves on a worker thread while the template keeps
tracking, so no frame waits for the solve.  ``restart`` (the ``calibrate``
queryable) begins again; a solve still running then is dropped.
"""
from __future__ import annotations

import threading
import time
from typing import Callable

from common.body import BodyModel
from common.camera import Intrinsics
from common.skeleton import Skeleton
from common.tracker.calibration import (CalibrationParams, CalibrationResult, CalibrationWindow,
                                        calibrate)
from common.tracker.pipeline import Tracker, TrackResult

# (estimate) -> a factory of trackers for it: intrinsics -> Tracker
Rebuild = Callable[[CalibrationResult], Callable[[Intrinsics], Tracker]]


class Calibrating:
    """States: collecting, solving, done (the estimate tracks), failed (the template
    stays; ``error`` says why)."""

    def __init__(self, body: BodyModel, template: Skeleton,
                 factory: Callable[[Intrinsics], Tracker], rebuild: Rebuild,
                 params: CalibrationParams = CalibrationParams(), background: bool = False):
        self.body, self.template, self.params = body, template, params
        self.factory = factory          # trackers of the current actor: template, then estimate
        self._rebuild = rebuild
        self._background = background
        self._lock = threading.Lock()
        self._generation = 0
        self.result: CalibrationResult | None = None
        self.error: str | None = None
        self.switched_t: float | None = None   # capture time of the last frame before the switch
        self.solve_s = 0.0                     # wall time of the solves and rebuilds so far
        # (generation, factory, tracker, result) of a finished solve; factory None: it failed
        self._made: tuple | None = None
        self._begin()

    def _begin(self) -> None:
        self.state = "collecting"
        self.window = CalibrationWindow(self.params)

    @property
    def active(self) -> bool:
        """Collecting or solving: the session's poses are the template's."""
        return self.state in ("collecting", "solving")

    def restart(self) -> None:
        """Calibrate again from the next frame on (a solve in flight is dropped)."""
        with self._lock:
            self._generation += 1
            self._made = None
        self.error = self.switched_t = None
        self._begin()

    def step(self, tracker: Tracker, t: float, result: TrackResult, depth, scale: float,
             imu=None) -> Tracker | None:
        """After ``tracker`` tracked a frame (``result``, capture time ``t``, the raw IMU
        readings ``imu`` it was given): offer it; returns the estimate's tracker once
        there is one (it took over ``tracker``'s last pose, and its alignment unless
        the mounting estimate gave a new one), else None."""
        if self.state == "collecting":
            self._collect(tracker, t, result, depth, scale, imu)
        if self.state == "solving":
            return self._take(tracker, t)
        return None

    def _collect(self, tracker, t, result, depth, scale, imu) -> None:
        seg = result.trace.segmentation
        if seg is not None:
            seg = tracker.segmenter.with_attached(seg)   # the frame just segmented
        usable = result.state != "lost"
        self.window.offer(t, seg, depth, scale, result.params if usable else None,
                          result.visibility, imu)
        if self.window.ready:
            self.state = "solving"
            args = (self.window.frames, tracker.vis_model.intr, tracker.segmenter.up(),
                    self._generation)
            if self._background:
                threading.Thread(target=self._solve, args=args, name="actor-calibration",
                                 daemon=True).start()
            else:
                self._solve(*args)
        elif self.window.failed:
            self.state = "failed"
            self.error = (f"only {len(self.window.frames)} frames showed the whole body in "
                          f"{self.window.elapsed:.0f} s; tracking on the template actor")

    def _solve(self, frames, intr: Intrinsics, up, generation: int) -> None:
        began = time.perf_counter()
        try:
            result = calibrate(frames, self.body, self.template, intr, self.params, up)
            factory = self._rebuild(result)
            made = (generation, factory, factory(intr), result)
        except Exception as exc:  # noqa: BLE001 - a failed solve leaves the template tracking
            made = (generation, None, None, f"{type(exc).__name__}: {exc}")
        with self._lock:
            self.solve_s += time.perf_counter() - began
            if generation == self._generation:
                self._made = made

    def _take(self, tracker: Tracker, t: float) -> Tracker | None:
        with self._lock:
            made, self._made = self._made, None
        if made is None:
            return None
        _, factory, new, outcome = made
        if new is None:
            self.state, self.error = "failed", f"calibration failed: {outcome}"
            return None
        if new.vis_model.intr != tracker.vis_model.intr:   # the camera changed meanwhile
            new = factory(tracker.vis_model.intr)
        new.adopt(tracker)
        if outcome.mounts is not None:
            new.use_mounts(outcome.mounts)
        self.factory, self.result, self.state = factory, outcome, "done"
        self.switched_t = t
        return new

    def snapshot(self) -> dict:
        w = self.window
        return {"state": self.state, "frames": len(w.frames), "frames_wanted": self.params.n_frames,
                "data_s": round(w.elapsed, 2), "error": self.error, "switched_t": self.switched_t,
                "estimate": None if self.result is None else self.result.to_info()}
