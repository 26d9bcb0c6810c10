"""Time tracker stages 1-2: person segmentation and 50 geodesic extrema per frame (320x240).

Scene: the body model's render mesh in its rest pose (A-pose), turned and
moved a little from frame to frame (yaw ±60°, 2.5-3.0 m, ±0.3 m sideways),
rendered and passed through the Kinect v1 model of ``common.sim.depth_model``
(floor, back wall at 4.2 m, noise, shadow, flying pixels).  Prints ms per
frame (median, p95) over FRAMES frames on one thread, JIT and the first
(background-fitting) frame excluded, for segmentation, extrema on the full
graph (step 1) and on every second row and column (step 2), and the two
stages together as frames/s.
"""
from __future__ import annotations

import time

import numpy as np

from common import quat
from common.body import BodyModel
from common.camera import kinect_v1
from common.render import render
from common.sim.depth_model import DEPTH_SCALE, DepthSensorModel
from common.tracker.geodesic import geodesic_extrema
from common.tracker.segmentation import Segmenter

FRAMES = 300
SCENES = 30  # distinct depth frames, cycled
CAMERA_HEIGHT = 0.95


def frames(intr, seed: int = 0) -> list[np.ndarray]:
    body = BodyModel.load("render")
    # Face the camera: the mesh faces +Z, the camera looks along +Z.
    facing = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi)
    rest = quat.rotate(facing, body.verts)
    rest[:, 1] -= rest[:, 1].min() + CAMERA_HEIGHT
    rng = np.random.default_rng(seed)
    sensor = DepthSensorModel()
    out = []
    for _ in range(SCENES):
        turn = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), rng.uniform(-np.pi / 3, np.pi / 3))
        verts = quat.rotate(turn, rest) + [rng.uniform(-0.3, 0.3), 0.0, rng.uniform(2.5, 3.0)]
        clean = render(verts, body.tris, intr).depth
        out.append(sensor.apply(clean, intr, rng))
    return out


def timed(fn, n: int) -> np.ndarray:
    ms = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fn(i)
        ms[i] = (time.perf_counter() - t) * 1e3
    return ms


def report(label: str, ms: np.ndarray) -> None:
    print(f"  {label:<34} median {np.median(ms):6.3f} ms   p95 {np.percentile(ms, 95):6.3f} ms")


def main():
    intr = kinect_v1()
    depth = frames(intr)
    seg = Segmenter(intr)
    segs = [seg.segment(d, DEPTH_SCALE) for d in depth]  # first frame fits the room; JIT
    for step in (1, 2):
        geodesic_extrema(segs[0].mask, segs[0].points, step=step)
    sizes = np.array([s.n for s in segs])
    print(f"stages 1-2, {intr.width}x{intr.height}, {FRAMES} frames over {SCENES} views, one thread")
    print(f"  person pixels: median {int(np.median(sizes))}, range {sizes.min()}-{sizes.max()}")
    t_seg = timed(lambda i: seg.segment(depth[i % SCENES], DEPTH_SCALE), FRAMES)
    report("segmentation", t_seg)
    for step in (1, 2):
        t_geo = timed(lambda i: geodesic_extrema(segs[i % SCENES].mask, segs[i % SCENES].points,
                                                 n_extrema=50, step=step), FRAMES)
        report(f"50 geodesic extrema, step {step}", t_geo)
        both = t_seg + t_geo
        report(f"segmentation + extrema, step {step}", both)
        print(f"  {'':<34} {1e3 / np.median(both):6.0f} frames/s (median)")


if __name__ == "__main__":
    main()
