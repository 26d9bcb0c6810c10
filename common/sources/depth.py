"""Depth sources: the synthetic Kinect, Intel RealSense, OpenNI2 cameras.

The device sources read the camera's own depth in its native units and
intrinsics; the camera-space convention of DESIGN §3 (+x to the camera's
left, +y up, image not mirrored) is that of both SDKs' pinhole model with
the signs of ``common.camera``, so pixels and fx, fy, cx, cy pass through
unchanged.  Lens distortion is ignored (RealSense depth streams have none).
A frame is stamped with the host clock when it arrives minus ``latency``
(exposure to delivery), the same rule as the IMU gateway.
"""
from __future__ import annotations

import math
import time

import numpy as np

from common.sources import (DeviceLost, Outgoing, Source, SourceError, SourceExhausted,
                            SourceUnavailable, Tally, Wait, optional_import)
from common.wire import schema

POLL_S = 0.2          # longest block on a device, so a stop is honoured quickly
LOST_AFTER_S = 2.0    # no frame for this long: the camera is gone


def _frame_messages(frame: schema.DepthFrame, truth: schema.PoseMessage | None) -> list[Outgoing]:
    out = [Outgoing("depth", frame.sensor, schema.encode(frame), frame.t)]
    if truth is not None:
        out.append(Outgoing("truth", truth.source, schema.encode(truth), truth.t))
    return out


class SyntheticDepth(Source):
    """Renders the looping rig live at its frame rate (newest wins: a late frame
    is skipped, never queued).  Frame k is captured at ``rig.frame_time(k)``:
    the source sleeps until that instant on the host clock, then renders it,
    so ``t`` is the capture time and the message leaves a render later."""

    kind = "synthetic"

    def __init__(self, rig):
        self.rig = rig
        self._next: int | None = None
        self.tally = Tally()

    def open(self) -> None:
        self.rig.frame(0)  # loads the compiled kernels before the first real frame

    def read(self, wait: Wait) -> list[Outgoing]:
        rig = self.rig
        due = math.ceil((time.time() - rig.t0) * rig.settings.fps)
        if self._next is not None and due > self._next + 1:
            self.tally.add("skipped_frames", due - self._next - 1)
        k = due if self._next is None else max(self._next, due - 1)
        if not wait(max(0.0, rig.frame_time(k) - time.time())):
            return []
        frame, truth = rig.frame(k)
        self._next = k + 1
        self.tally.add("frames")
        return _frame_messages(frame, truth)

    def describe(self) -> dict:
        s = self.rig.settings
        return {"source": self.kind, "sensor": s.depth_sensor, "fps": s.fps,
                "width": s.width, "height": s.height, "encoding": s.encoding,
                **self.rig.summary()}

    def stats(self) -> dict:
        return self.tally.snapshot()


class _DeviceDepth(Source):
    """What the two camera sources share: settings, stamping, loss detection."""

    def __init__(self, *, sensor: str, device: str | None, width: int, height: int,
                 fps: int, encoding: str, latency_s: float):
        if encoding not in schema.DEPTH_ENCODINGS:
            raise SourceError(f"depth encoding {encoding!r}: expected one of "
                              f"{', '.join(schema.DEPTH_ENCODINGS)}")
        self.sensor, self.device = sensor, device
        self.width, self.height, self.fps = width, height, fps
        self.encoding, self.latency_s = encoding, latency_s
        self.tally = Tally()
        self._seq = 0
        self._last_frame = time.monotonic()
        self._intr: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy
        self._scale = 0.001

    def _frame(self, image: np.ndarray, t_arrival: float) -> list[Outgoing]:
        fx, fy, cx, cy = self._intr
        frame = schema.DepthFrame.from_image(
            np.ascontiguousarray(image, dtype=np.uint16), sensor=self.sensor, seq=self._seq,
            t=t_arrival - self.latency_s, fx=fx, fy=fy, cx=cx, cy=cy, scale=self._scale,
            encoding=self.encoding)
        self._seq += 1
        self._last_frame = time.monotonic()
        self.tally.add("frames")
        return _frame_messages(frame, None)

    def _no_frame(self) -> list[Outgoing]:
        if time.monotonic() - self._last_frame > LOST_AFTER_S:
            raise DeviceLost(f"{self.kind}: no depth frame for {LOST_AFTER_S:.0f} s")
        return []

    def describe(self) -> dict:
        out = {"source": self.kind, "sensor": self.sensor, "device": self.device,
               "width": self.width, "height": self.height, "fps": self.fps,
               "encoding": self.encoding, "latency_s": self.latency_s, "scale": self._scale}
        if self._intr is not None:
            out.update(zip(("fx", "fy", "cx", "cy"), self._intr))
        return out

    def stats(self) -> dict:
        return self.tally.snapshot()


class RealSenseDepth(_DeviceDepth):
    """An Intel RealSense camera through ``pyrealsense2`` (z16 depth stream);
    ``device`` selects a serial number, else the first camera.  With ``recording``
    (a ``.bag``, or ``.db3`` as librealsense 2.59 writes them) librealsense plays
    that file in real time instead, at its own resolution, intrinsics and depth
    scale; at its end the source is exhausted, unless ``loop``."""

    kind = "realsense"

    def __init__(self, *, recording: str | None = None, loop: bool = False, **settings):
        super().__init__(**settings)
        self.recording, self.loop = recording, loop
        self._playback = None
        self._paused = False

    def open(self) -> None:
        rs = optional_import("pyrealsense2", "pyrealsense2")
        if self.recording is not None:
            return self._play(rs)
        ctx = rs.context()
        serials = [d.get_info(rs.camera_info.serial_number) for d in ctx.query_devices()]
        if not serials:
            raise SourceUnavailable("no depth camera found (no RealSense device connected)")
        if self.device is not None and self.device not in serials:
            raise SourceUnavailable(f"no depth camera found with serial {self.device} "
                                    f"(RealSense devices: {', '.join(serials)})")
        config = rs.config()
        if self.device is not None:
            config.enable_device(self.device)
        config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        self._pipe = rs.pipeline(ctx)
        try:
            profile = self._pipe.start(config)
        except RuntimeError as exc:
            raise SourceUnavailable(f"RealSense cannot stream depth {self.width}x{self.height} "
                                    f"at {self.fps} Hz: {exc}") from None
        self._started(rs, profile)

    def _play(self, rs) -> None:
        """Open the recording for its stream's settings, then stop: playback starts at
        the first read, since the gateway opens its source before its zenoh session
        and real-time playback would drop the frames of that wait (librealsense's
        pause and resume repeat and reorder frames)."""
        self._started(rs, self._start_playback())
        self._pipe.stop()
        self._paused = True

    def _start_playback(self):
        # A pipeline and config of its own each time: a restarted one plays nothing.
        rs = optional_import("pyrealsense2", "pyrealsense2")
        config = rs.config()
        config.enable_device_from_file(str(self.recording), repeat_playback=self.loop)
        self._pipe = rs.pipeline()
        try:
            profile = self._pipe.start(config)
        except RuntimeError as exc:
            raise SourceUnavailable(f"librealsense cannot play {self.recording}: {exc}") from None
        self._playback = profile.get_device().as_playback()
        self._playback.set_real_time(True)
        return profile

    def _started(self, rs, profile) -> None:
        self._scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        self._intr = (float(intr.fx), float(intr.fy), float(intr.ppx), float(intr.ppy))
        self.width, self.height = int(intr.width), int(intr.height)
        self._rs = rs
        self._last_frame = time.monotonic()

    def read(self, wait: Wait) -> list[Outgoing]:
        if self._paused:
            self._start_playback()
            self._paused = False
        try:
            frames = self._pipe.wait_for_frames(int(POLL_S * 1000))
        except RuntimeError:  # a timeout, or the camera went away
            if (self._playback is not None
                    and self._playback.current_status() == self._rs.playback_status.stopped):
                raise SourceExhausted(f"end of the RealSense recording {self.recording}") \
                    from None
            return self._no_frame()
        t_arrival = time.time()
        depth = frames.get_depth_frame()
        if not depth:
            return self._no_frame()
        return self._frame(np.asanyarray(depth.get_data()), t_arrival)

    def close(self) -> None:
        pipe, self._pipe = getattr(self, "_pipe", None), None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:
                pass  # already stopped, or the camera is gone


class OpenNIDepth(_DeviceDepth):
    """A Kinect v1, Asus Xtion or Orbbec camera through OpenNI2 (the ``openni``
    package; the OpenNI2 runtime is found through OPENNI2_REDIST or the system
    library folders).  ``device`` selects a URI, else the first camera.
    Depth in 1 mm units, mirroring off; fx, fy from the stream's fields of view."""

    kind = "openni"

    def open(self) -> None:
        openni2 = optional_import("openni.openni2", "openni")
        try:
            openni2.initialize()
        except Exception as exc:  # the package raises its own types, or OSError from ctypes
            raise SourceUnavailable(f"the OpenNI2 runtime cannot be loaded ({exc}); "
                                    "set OPENNI2_REDIST to its folder") from None
        uris = [u.decode() if isinstance(u, bytes) else u for u in openni2.Device.enumerate_uris()]
        if not uris:
            openni2.unload()
            raise SourceUnavailable("no depth camera found (OpenNI2 sees no device)")
        if self.device is not None and self.device not in uris:
            openni2.unload()
            raise SourceUnavailable(f"no depth camera found at {self.device} "
                                    f"(OpenNI2 devices: {', '.join(uris)})")
        self._openni2 = openni2
        try:
            self._start(openni2, (self.device or uris[0]).encode())
        except Exception as exc:
            self.close()
            raise SourceUnavailable(f"OpenNI2 cannot stream depth {self.width}x{self.height} "
                                    f"at {self.fps} Hz: {exc}") from None

    def _start(self, openni2, uri: bytes) -> None:
        self._dev = openni2.Device(uri)
        stream = self._dev.create_depth_stream()
        if stream is None:
            raise SourceUnavailable("the OpenNI2 device has no depth sensor")
        stream.set_video_mode(openni2.VideoMode(
            pixelFormat=openni2.PIXEL_FORMAT_DEPTH_1_MM, resolutionX=self.width,
            resolutionY=self.height, fps=self.fps))
        stream.set_mirroring_enabled(False)
        stream.start()
        self._stream = stream
        fx = self.width / 2.0 / math.tan(stream.get_horizontal_fov() / 2.0)
        fy = self.height / 2.0 / math.tan(stream.get_vertical_fov() / 2.0)
        self._intr = (fx, fy, (self.width - 1) / 2.0, (self.height - 1) / 2.0)
        self._scale = 0.001
        self._last_frame = time.monotonic()

    def read(self, wait: Wait) -> list[Outgoing]:
        openni2 = self._openni2
        try:
            if openni2.wait_for_any_stream([self._stream], POLL_S) is None:
                return self._no_frame()
            frame = self._stream.read_frame()
            t_arrival = time.time()
            image = np.frombuffer(frame.get_buffer_as_uint16(), dtype=np.uint16)
            image = image.reshape(frame.height, frame.width).copy()
        except Exception as exc:  # OpenNIError: the device is gone or broken
            raise DeviceLost(f"openni: {exc}") from None
        return self._frame(image, t_arrival)

    def close(self) -> None:
        openni2 = getattr(self, "_openni2", None)
        if openni2 is None:
            return
        for name in ("_stream", "_dev"):
            handle = getattr(self, name, None)
            setattr(self, name, None)
            try:
                if handle is not None:
                    handle.close()
            except Exception:  # a vanished device may refuse to close cleanly
                pass
        openni2.unload()
        self._openni2 = None
