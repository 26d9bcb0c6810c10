"""Message-level driver of the tracker: what a live tracker service does per message.

IMU bundles go into a short buffer; each depth frame is tracked with the IMU
readings interpolated to its capture time and becomes a pose message.  The
offline evaluation (``fusepose eval``) and the tracker service both use this
class, so offline figures measure the live code path.  It is the one place
that builds and numbers pose messages: of tracked frames, and of the poses a
service publishes without a depth frame (IMU-only, or the held pose while lost).
"""
from __future__ import annotations

import time

from common.prediction import joint_velocities, smoothed
from common.skeleton import JOINTS, PARENTS
from common.tracker.calibrating import Calibrating
from common.tracker.imu_sync import ImuBuffer
from common.tracker.pipeline import Tracker, TrackResult
from common.wire import schema


class TrackingSession:
    """``calibrating``: the actor calibration's cycle when the session was given no
    actor (its frames are offered after each tracked frame; its poses are "init" until
    the estimate's tracker takes over)."""

    def __init__(self, tracker: Tracker, source: str, clock=time.time,
                 calibrating: Calibrating | None = None):
        self.tracker = tracker
        self.source = source
        self.calibrating = calibrating
        self.imu = ImuBuffer()
        self._clock = clock
        self._seq = 0
        self._previous: tuple | None = None   # (positions, rotations, t) of the last pose
        self._rates: tuple | None = None      # its (velocity, angular velocity)

    def on_imu(self, bundle: schema.ImuBundle) -> None:
        self.imu.add(bundle.t, bundle.names, bundle.quat, bundle.ok)

    def on_depth(self, frame: schema.DepthFrame,
                 stamp: float | None = None) -> tuple[schema.PoseMessage, TrackResult]:
        """Track ``frame`` with the IMU readings at ``frame.t``; the pose carries
        ``stamp`` (default ``frame.t``: a service pairs on its own clock and stamps
        with the sender's)."""
        sample = self.imu.at(frame.t) if self.tracker.uses_imu else None
        depth = frame.image_u16()
        result = self.tracker.process(depth, frame.scale, sample)
        cal = self.calibrating
        if cal is not None and cal.active:
            estimate = cal.step(self.tracker, frame.t, result, depth, frame.scale, sample)
            if estimate is not None:
                self.tracker = estimate
            if result.state != "lost":
                result.state = "init"   # tracked on the template actor
        return self.message(result, frame.t if stamp is None else stamp), result

    def imu_only(self, t_imu: float, stamp: float) -> tuple[schema.PoseMessage, TrackResult] | None:
        """The IMUs' pose at ``t_imu`` (the buffer's clock), stamped ``stamp``; None when
        the tracker cannot make one (see ``Tracker.imu_only``)."""
        result = self.tracker.imu_only(self.imu.at(t_imu))
        return None if result is None else (self.message(result, stamp), result)

    def held(self, stamp: float) -> tuple[schema.PoseMessage, TrackResult]:
        """The last pose, as "lost"."""
        result = self.tracker.held()
        return self.message(result, stamp), result

    def message(self, result: TrackResult, stamp: float) -> schema.PoseMessage:
        """The pose message of ``result``, with the joints' velocities from the pose
        before when there is one (not across a lost pose or a gap)."""
        rates = None
        if result.state == "lost":
            self._previous = None
        else:
            if self._previous is not None:
                rates = joint_velocities(*self._previous, result.positions, result.rotations,
                                         stamp)
                rates = smoothed(self._rates, rates)
            self._previous = (result.positions, result.rotations, stamp)
        self._rates = rates
        msg = schema.PoseMessage(
            type="pose", source=self.source, seq=self._seq, t=stamp, t_pub=self._clock(),
            joints=JOINTS, parents=PARENTS, position=result.positions,
            rotation=result.rotations, state=result.state, lookup=result.lookup,
            visibility=result.visibility, energy=result.energy, imu_missing=result.imu_missing,
            velocity=None if rates is None else rates[0],
            angular_velocity=None if rates is None else rates[1])
        self._seq += 1
        return msg

    def recalibrate(self) -> None:
        """t0 again, and with a calibration cycle the actor too."""
        self.tracker.reset()
        if self.calibrating is not None:
            self.calibrating.restart()
