"""Tracker stages 1-2 against the person's size in the image (320x240): 2k to 40k pixels.

Scene: the body model's render mesh in its rest pose (A-pose) facing the
camera at 4.0 m down to 0.6 m, a few turns (±30°) and small sideways steps
per distance, rendered and passed through the Kinect v1 model of
``common.sim.depth_model`` (its near limit lowered to 0.3 m so that the nearest
bodies are measured).  The person's pixels are the body's pixels the sensor
measured (``segment_rendered`` on the noisy depth with the body's mask), so
every distance gives the graph stage 2 would see; the Segmenter, whose room
model is refitted once the person hides half the room, is timed apart.

Per distance, ms per frame (median, p95) on one thread, JIT excluded:
- 50 geodesic extrema before (``max_pixels=None``: the full graph at any
  size) and after (the default pixel budget), the two alternated frame by
  frame on the same frames, so the machine's drift hits both alike;
- the same for the visibility model's call (the body's clean virtual depth
  image, ``step`` 2);
- segmentation (a Segmenter fitted on the empty room), with the pixel count
  it finds (less than the body's where its room model no longer holds).

Run it pinned to one core: ``taskset -c 1 .venv/bin/python bench/bench_person_size.py``.
"""
from __future__ import annotations

import time

import numpy as np

from common import quat
from common.body import BodyModel
from common.camera import kinect_v1
from common.render import render
from common.sim.depth_model import DEPTH_SCALE, DepthSensorModel, KinectParams
from common.tracker.geodesic import PIXEL_BUDGET, extrema_from_depth, geodesic_extrema
from common.tracker.segmentation import Segmenter, segment_rendered

from bench_geodesic import timed   # bench/ is on the path when run as a script

DISTANCES = (4.0, 3.5, 3.0, 2.5, 2.2, 2.0, 1.8, 1.6, 1.4, 1.2, 1.0, 0.9, 0.8, 0.7, 0.6)
SCENES = 6   # views per distance
REPEATS = 10  # timings per view and variant
CAMERA_HEIGHT = 0.95


def scenes(intr, body, rest, sensor, z, rng):
    """(noisy uint16 depth, person Segmentation, clean depth in metres) per view at distance z."""
    out = []
    for _ in range(SCENES):
        turn = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), rng.uniform(-np.pi / 6, np.pi / 6))
        verts = quat.rotate(turn, rest) + [rng.uniform(-0.05, 0.05) * z, 0.0, z]
        clean = render(verts, body.tris, intr).depth
        raw = sensor.apply(clean, intr, rng)
        depth_m = raw * DEPTH_SCALE
        out.append((raw, segment_rendered(depth_m, intr, (clean > 0) & (raw > 0)), clean))
    return out


def alternated(before, after, n: int) -> tuple[np.ndarray, np.ndarray]:
    """ms of before(i) and after(i) for i < n, the two taken in turn (which goes first alternates)."""
    a, b = np.empty(n), np.empty(n)
    for i in range(n):
        for k in ((0, 1) if i % 2 == 0 else (1, 0)):
            t = time.perf_counter()
            (before if k == 0 else after)(i)
            (a if k == 0 else b)[i] = (time.perf_counter() - t) * 1e3
    return a, b


def stats(ms: np.ndarray) -> str:
    return f"{np.median(ms):5.2f} {np.percentile(ms, 95):5.2f}"


def main():
    intr = kinect_v1()
    body = BodyModel.load("render")
    # Face the camera: the mesh faces +Z, the camera looks along +Z.
    rest = quat.rotate(quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi), body.verts)
    rest[:, 1] -= rest[:, 1].min() + CAMERA_HEIGHT
    sensor = DepthSensorModel(KinectParams(min_depth=0.3))
    rng = np.random.default_rng(0)
    empty_room = sensor.apply(np.zeros((intr.height, intr.width)), intr, rng)
    n = SCENES * REPEATS
    print(f"stages 1-2 against person size, {intr.width}x{intr.height}, pixel budget {PIXEL_BUDGET}, "
          f"{SCENES} views x {REPEATS} per distance, one thread; ms median p95")
    print(f"{'dist':>5} {'pixels':>6} {'step':>4} {'verts':>5} | {'extrema before':>14} "
          f"{'after':>11} | {'model step 2 before':>19} {'after':>11} {'step':>4} | "
          f"{'segmentation':>12} {'its px':>6}")
    warm = True
    for z in DISTANCES:
        views = scenes(intr, body, rest, sensor, z, rng)
        if warm:  # JIT, both paths
            for raw, s, clean in views[:1]:
                geodesic_extrema(s.mask, s.points, max_pixels=None)
                geodesic_extrema(s.mask, s.points, max_pixels=1000)
                extrema_from_depth(clean, intr, step=2, max_pixels=1000)
            warm = False
        ext = [geodesic_extrema(s.mask, s.points) for _, s, _ in views]
        model = [extrema_from_depth(c, intr, step=2) for _, _, c in views]
        before, after = alternated(
            lambda i: geodesic_extrema(views[i % SCENES][1].mask, views[i % SCENES][1].points,
                                       max_pixels=None),
            lambda i: geodesic_extrema(views[i % SCENES][1].mask, views[i % SCENES][1].points), n)
        m_before, m_after = alternated(
            lambda i: extrema_from_depth(views[i % SCENES][2], intr, step=2, max_pixels=None),
            lambda i: extrema_from_depth(views[i % SCENES][2], intr, step=2), n)
        seg = Segmenter(intr)
        seg.segment(empty_room, DEPTH_SCALE)  # fits the room
        seg_px = [seg.segment(raw, DEPTH_SCALE).n for raw, _, _ in views]
        t_seg = timed(lambda i: seg.segment(views[i % SCENES][0], DEPTH_SCALE), n)
        pixels = int(np.median([s.n for _, s, _ in views]))
        verts = int(np.median([np.isfinite(e.dist_first_pass).sum() for e in ext]))
        print(f"{z:5.2f} {pixels:6d} {max(e.step for e in ext):4d} {verts:5d} | "
              f"{stats(before):>14} {stats(after):>11} | {stats(m_before):>19} {stats(m_after):>11} "
              f"{max(e.step for e in model):4d} | {stats(t_seg):>12} {int(np.median(seg_px)):6d}",
              flush=True)


if __name__ == "__main__":
    main()
