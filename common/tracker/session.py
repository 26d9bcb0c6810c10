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

from common.skeleton import JOINTS, PARENTS
from common.tracker.imu_sync import ImuBuffer
from common.tracker.pipeline import Tracker, TrackResult
from common.wire import schema


class TrackingSession:
    def __init__(self, tracker: Tracker, source: str, clock=time.time):
        self.tracker = tracker
        self.source = source
        self.imu = ImuBuffer()
        self._clock = clock
        self._seq = 0

    def on_imu(self, bundle: schema.ImuBundle) -> None:
        self.imu.add(bundle.t, bundle.names, bundle.quat, bundle.ok)

    def on_depth(self, frame: schema.DepthFrame,
                 stamp: float | None = None) -> tuple[schema.PoseMessage, TrackResult]:
        """Track ``frame`` with the IMU readings at ``frame.t``; the pose carries
        ``stamp`` (default ``frame.t``: a service pairs on its own clock and stamps
        with the sender's)."""
        sample = self.imu.at(frame.t) if self.tracker.uses_imu else None
        result = self.tracker.process(frame.image_u16(), frame.scale, sample)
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
        msg = schema.PoseMessage(
            type="pose", source=self.source, seq=self._seq, t=stamp, t_pub=self._clock(),
            joints=JOINTS, parents=PARENTS, position=result.positions,
            rotation=result.rotations, state=result.state, lookup=result.lookup,
            visibility=result.visibility, energy=result.energy, imu_missing=result.imu_missing)
        self._seq += 1
        return msg

    def recalibrate(self) -> None:
        self.tracker.reset()
