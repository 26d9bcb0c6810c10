"""The dense generative stage's cost against the person's size in the image (320x240).

Scene: a real pose (CMU 13_18, boxing, at 1.5 s) on the tracker mesh, its hips
4.0 m down to 1.2 m from the camera, rendered with a wall 1.5 m behind them.
Per distance, ms per frame (median, p95) on one thread, JIT excluded:
``DenseImage.observe`` (the frame's part: depth in metres, the nearest-pixel
transform over the person's box, the data samples) and one
``DenseSolver.solve`` (3 Levenberg-Marquardt iterations over every
parameter) from the truth perturbed by 3-4 cm and ~5° per joint, with the
person's pixel count and the transform's box.

Run it pinned to one core: ``taskset -c 1 .venv/bin/python bench/bench_dense_size.py``.
"""
from __future__ import annotations

import time

import numpy as np

from common import config
from common.body import BodyModel
from common.motion import load_motion
from common.render import new_result, render_into
from common.sim.rig import SyntheticRig
from common.skeleton import N_PARAMS, local_to_params
from common.tracker.dense import DenseImage, DenseSolver
from common.tracker.energy import PoseModel

DISTANCES = (4.0, 3.5, 3.0, 2.5, 2.0, 1.7, 1.5, 1.2)
REPEATS = 40
CLIP, T = "cmu_daz/13/13_18.bvh.gz", 1.5
ALL = np.arange(N_PARAMS, dtype=np.int32)


def stats(ms) -> str:
    return f"{np.median(ms):6.2f} {np.percentile(ms, 95):6.2f}"


def frame(rig, pose, truth, z):
    """The pose with its hips ``z`` from the camera: (params, mask, points, pixels, depth)."""
    params = truth.copy()
    params[2] += z - pose.joints(truth)[0][0, 2]
    out = render_into(new_result(rig.intr), pose.skin(params),
                      rig.body.model.tris.astype(np.int32), rig.intr)
    mask = out.depth > 0
    pixels = np.flatnonzero(mask.reshape(-1)).astype(np.int32)
    points = rig.intr.back_project(out.depth).reshape(-1, 3)[pixels]
    depth = np.where(mask, np.round(out.depth * 1e3), (z + 1.5) * 1e3).astype(np.uint16)
    return params, mask, points, pixels, depth


def main():
    motion = load_motion(config.data_dir() / "mocap" / CLIP)
    rig = SyntheticRig(motion, BodyModel.load("tracker"), seed=0, bvh_start=T - 0.5,
                       bvh_end=T + 0.5, t0=0.0)
    truth = local_to_params(*rig.pose_cam(np.array([T])), rig.body.actor)[0]
    pose = PoseModel(rig.body)
    solver = DenseSolver(pose, rig.intr)
    dense = DenseImage(rig.intr)
    rng = np.random.default_rng(3)
    print(f"dense stage against person size, {rig.intr.width}x{rig.intr.height}, "
          f"{REPEATS} frames per distance, one thread; ms median p95")
    print(f"{'hips':>5} {'pixels':>6} {'box px':>6} | {'observe':>13} | {'solve':>13}")
    warm = True
    for z in DISTANCES:
        params, mask, points, pixels, depth = frame(rig, pose, truth, z)
        if warm:
            solver.solve(params, dense.observe(mask, points, pixels, depth, 1e-3), ALL)
            warm = False
        t_obs, t_solve = np.empty(REPEATS), np.empty(REPEATS)
        for k in range(REPEATS):
            start = params.copy()
            start[:3] += rng.normal(0, 0.03, 3)
            start[6:] += rng.normal(0, 0.08, N_PARAMS - 6)
            t = time.perf_counter()
            image = dense.observe(mask, points, pixels, depth, 1e-3)
            t_obs[k] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            solver.solve(start, image, ALL)
            t_solve[k] = (time.perf_counter() - t) * 1e3
        b = image.box
        print(f"{z:5.2f} {len(pixels):6d} {(b[1] - b[0]) * (b[3] - b[2]):6d} | "
              f"{stats(t_obs):>13} | {stats(t_solve):>13}", flush=True)


if __name__ == "__main__":
    main()
