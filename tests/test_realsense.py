"""RealSense recordings through the real librealsense (pyrealsense2): a recording
written with its software device and recorder from synthetic depth frames,
played by the gateway pixel for pixel, and cameras of other intrinsics than a
Kinect's (a D415 at 640x480, a D435 at 848x480) tracked end to end."""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyrealsense2 as rs   # the test extra installs it (it needs libusb-1.0-0)
import pytest

from common import config
from common.body import BodyModel
from common.camera import Intrinsics
from common.config import DEFAULT_CLIP, resolve_bvh
from common.motion import load_motion
from common.sim.rig import RigSettings, SyntheticRig
from common.sources import SourceExhausted
from common.sources.depth import RealSenseDepth
from common.tracker.database import PoseDatabase
from common.tracker.factory import tracker_factory
from common.tracker.live import LiveTracker
from common.tracker.metrics import joint_errors
from common.wire import schema
from common.wire.recording import read_messages
from stack import STACK_DB_CLIPS, synth_recording

ROOT = Path(__file__).resolve().parent.parent
HANG_BOUND_S = 45.0
# RealSense depth streams: a D415's at 640x480 (not a Kinect's focal length or centre)
# and a D435's at 848x480 (a 90° wide view).
CAMERAS = {"D415": Intrinsics(width=640, height=480, fx=604.8, fy=604.6, cx=321.7, cy=243.1),
           "D435": Intrinsics(width=848, height=480, fx=421.0, fy=421.0, cx=423.5, cy=239.5)}


def write_db3(path: Path, images: list[np.ndarray], intr: Intrinsics, scale: float,
              fps: int = 30) -> None:
    """A RealSense recording of these depth images, as librealsense itself writes it
    (a software device recorded by rs.recorder).  The recorder stamps each frame as it
    comes, so the frames are fed at ``fps``, as a camera would."""
    dev = rs.software_device()
    sensor = dev.add_sensor("Depth")
    ri = rs.intrinsics()
    ri.width, ri.height, ri.fx, ri.fy, ri.ppx, ri.ppy = (intr.width, intr.height, intr.fx,
                                                         intr.fy, intr.cx, intr.cy)
    ri.model, ri.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.fps, vs.bpp, vs.fmt = rs.stream.depth, 0, 0, fps, 2, rs.format.z16
    vs.width, vs.height, vs.intrinsics = intr.width, intr.height, ri
    profile = sensor.add_video_stream(vs)
    sensor.add_read_only_option(rs.option.depth_units, scale)
    recorder = rs.recorder(str(path), dev)
    sensor.open(profile)
    sensor.start(rs.syncer())
    began = time.monotonic()
    for k, image in enumerate(images):
        time.sleep(max(0.0, began + k / fps - time.monotonic()))
        frame = rs.software_video_frame()
        frame.pixels = np.ascontiguousarray(image, dtype=np.uint16)
        frame.stride, frame.bpp = 2 * intr.width, 2
        frame.timestamp, frame.frame_number = k * 1000.0 / fps, k
        frame.domain = rs.timestamp_domain.hardware_clock
        frame.profile = profile.as_video_stream_profile()
        sensor.on_video_frame(frame)
    sensor.stop()
    sensor.close()
    del recorder   # the file is complete once the recorder is gone


def test_the_gateway_plays_a_recording_pixel_for_pixel(tmp_path):
    import zenoh
    from common.net.transport import free_port, loopback_args, loopback_config

    frames = [m for _, _, m in read_messages(synth_recording(tmp_path / "s.rec", seconds=1.5),
                                              "fusepose/depth")]
    written = [f.image_u16() for f in frames]
    intr = frames[0].intrinsics()
    write_db3(tmp_path / "cam.db3", written, intr, frames[0].scale)
    port, prefix, got = free_port(), f"fprs{os.getpid()}", []
    with zenoh.open(loopback_config(listen=port)) as session:
        session.declare_subscriber(f"{prefix}/depth/*", lambda s: got.append(
            schema.decode_depth(s.payload.to_bytes())))
        done = subprocess.run(
            [sys.executable, "-m", "services.gateway", "depth", "--source", "realsense",
             "--recording", str(tmp_path / "cam.db3"), "--prefix", prefix,
             *loopback_args(connect=[port])],
            cwd=ROOT, capture_output=True, text=True, timeout=HANG_BOUND_S)
        time.sleep(0.3)
    assert done.returncode == 0, done.stderr      # the end of the recording ends it
    assert len(got) == len(written)
    for f, image in zip(got, written):
        assert (f.width, f.height, f.fx, f.fy, f.cx, f.cy) == pytest.approx(
            (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy))
        assert f.scale == pytest.approx(frames[0].scale) and f.sensor == "realsense0"
        np.testing.assert_array_equal(f.image_u16(), image)
    # played in real time: 1.5 s of frames take about that long
    assert got[-1].t - got[0].t == pytest.approx((len(got) - 1) / 30, abs=0.3)


@pytest.mark.parametrize("camera", sorted(CAMERAS))
def test_a_realsense_camera_of_its_own_intrinsics_is_tracked_end_to_end(tmp_path, camera):
    intr = CAMERAS[camera]
    data = config.data_dir()
    motion = load_motion(resolve_bvh(DEFAULT_CLIP, data))
    start = float(motion.times[0])
    rig = SyntheticRig(motion, BodyModel.load("render", data=data), seed=3, bvh_start=start,
                       bvh_end=start + 4.0, t0=0.0,
                       settings=RigSettings(width=intr.width, height=intr.height,
                                            intrinsics=intr, encoding="u16"))
    n = 90
    rendered = [rig.frame(k) for k in range(n)]
    write_db3(tmp_path / "cam.db3", [d.image_u16() for d, _ in rendered], intr, 0.001)
    source = RealSenseDepth(recording=str(tmp_path / "cam.db3"), sensor="cam", device=None,
                            width=640, height=480, fps=30, encoding="u16", latency_s=0.0)
    source.open()
    played = []
    try:
        while True:
            played += [schema.decode_depth(o.payload) for o in source.read(lambda _: True)
                       if o.kind == "depth"]
    except SourceExhausted:
        pass
    finally:
        source.close()
    got = played[0].intrinsics()
    assert len(played) == n and (got.width, got.height) == (intr.width, intr.height)
    assert (got.fx, got.fy, got.cx, got.cy) == pytest.approx((intr.fx, intr.fy, intr.cx, intr.cy))
    db = PoseDatabase.build(data, clips=STACK_DB_CLIPS, progress=False)
    live = LiveTracker("trk", tracker_factory(motion.skeleton, db, "hdbi", data))
    bundles = [b for k in range(n) for b in rig.imu_until(rig.frame_time(k))]
    poses, b = [], 0
    for k, frame in enumerate(played):
        t = rig.frame_time(k)
        while b < len(bundles) and bundles[b].t <= t:
            live.on_imu("fusepose/imu/body0", bundles[b], bundles[b].t)
            b += 1
        # the recording's frame, on the rig's clock (stamps are the playback's arrival)
        poses.append(live.on_depth("fusepose/depth/cam", dataclasses.replace(frame, t=t), t))
    truth = [truth for _, truth in rendered]
    tracked = [(p, tr) for p, tr in zip(poses, truth) if p.state == "tracking"]
    assert len(tracked) >= 0.7 * n
    cam, _ = joint_errors(np.stack([p.position for p, _ in tracked]),
                          np.stack([tr.position for _, tr in tracked]))
    print(f"\n[realsense] {camera} {intr.width}x{intr.height}: {cam.mean() * 1000:.1f} mm "
          f"over {len(tracked)} frames")
    assert cam.mean() < 0.08
