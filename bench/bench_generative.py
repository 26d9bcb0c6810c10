"""Time tracker stages 5-7 (visibility, two local optimisations, late fusion) and
measure how well they recover the pose, on simulated frames (320x240).

Scene: mocap clips placed before the simulated Kinect (``common.sim.rig``),
one of them turned sideways, rendered with the *render* mesh (the tracker
fits its own, coarser mesh) and passed through the depth model; stages 1-2
(segmentation, 50 geodesic extrema) as the pipeline runs them.  The
discriminative stage is stood in for by perturbing the truth: X^DB = truth
with 6 joints turned by 10-15° and the root moved by ~5 cm, X_S^DB = truth
with 10 joints turned by 3-6°; X^last = the previous frame's fused pose (the
first frame starts from X^DB alone).  Prints ms per stage (median, p95) over
all frames on one thread, JIT and each clip's first frame excluded, and the
joint errors (mean over the 16 evaluation joints against the truth) of X^DB
and of the result.
"""
from __future__ import annotations

import time
from collections import defaultdict

import numpy as np

from common import quat
from common.body import BodyModel
from common.config import data_dir
from common.motion import load_motion
from common.render import new_result, render_into
from common.sim.depth_model import DEPTH_SCALE
from common.sim.rig import SyntheticRig
from common.skeleton import EVAL_INDEX, N_PARAMS, local_to_params
from common.tracker.energy import PoseModel, correspond, observe
from common.tracker.fusion import fuse
from common.tracker.geodesic import geodesic_extrema
from common.tracker.optimize import Solver, SolverParams
from common.tracker.segmentation import Segmenter
from common.tracker.visibility import VisibilityModel

# (clip, start s, extra turn of the actor about the vertical, degrees): boxing and
# waving facing the camera, and boxing turned 75° (the left side away: occlusions).
CLIPS = (("cmu_daz/13/13_18.bvh.gz", 4.0, 0.0), ("cmu_daz/13/13_26.bvh.gz", 6.0, 0.0),
         ("cmu_daz/13/13_18.bvh.gz", 4.0, 75.0))
FRAMES = 90            # per clip, at 30 frames/s
ROTATIONS = np.arange(6, N_PARAMS)
SETTINGS = SolverParams()


def perturb(rng, x, n_joints, deg, root_m):
    x = x.copy()
    picks = rng.choice(ROTATIONS, n_joints, replace=False)
    x[picks] += rng.choice([-1, 1], n_joints) * np.radians(rng.uniform(*deg, n_joints))
    x[:3] += root_m * rng.normal(size=3) / np.sqrt(3)
    return x


def joint_error_mm(pose: PoseModel, x, truth) -> float:
    a, b = pose.joints(x)[0][EVAL_INDEX], pose.joints(truth)[0][EVAL_INDEX]
    return float(np.linalg.norm(a - b, axis=1).mean() * 1e3)


def depth_frame(rig, root, local, rng, buffers):
    """The render mesh in pose (root, local) through the Kinect model: uint16 mm."""
    verts = rig.body.skin(root, local)
    render_into(buffers, verts, rig.body.tris, rig.intr)
    return rig.depth_model.apply(buffers.depth, rig.intr, rng)


def run_clip(path, start, turn_deg, tracker, render_mesh, stats, rng):
    motion = load_motion(data_dir() / "mocap" / path)
    rig = SyntheticRig(motion, render_mesh, seed=1, bvh_start=start,
                       bvh_end=start + FRAMES / 30.0, t0=0.0)
    turn = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(turn_deg))
    buffers = new_result(rig.intr)
    fitted = tracker.fit(motion.skeleton)
    stats["clips"].append(defaultdict(list, name=f"{motion.name}, turned {turn_deg:.0f}°"))
    vis_model = VisibilityModel(fitted, rig.intr)
    pose = vis_model.pose
    solver = Solver(pose, SETTINGS)
    segmenter = Segmenter(rig.intr)
    x_last = None
    for k in range(FRAMES):
        root, local = rig.pose_cam(rig.bvh_time([rig.frame_time(k)]))
        local[0, 0] = quat.mul(turn, local[0, 0])    # turns the body about its hips
        truth = local_to_params(root, local, motion.skeleton)[0]
        seg = segmenter.segment(depth_frame(rig, root[0], local[0], rng, buffers), DEPTH_SCALE)
        extrema = geodesic_extrema(seg.mask, seg.points, 50).points
        x_db = perturb(rng, truth, 6, (10, 15), 0.05)
        x_s_db = perturb(rng, truth, 10, (3, 6), 0.0)

        t = time.perf_counter()
        obs = observe(seg.points, extrema)
        t_grid = (time.perf_counter() - t) * 1e3
        vis = vis_model.evaluate(x_db)
        out = fuse(x_db, x_last, x_s_db, obs, vis, solver)
        x_last = out.params
        t = time.perf_counter()
        correspond(pose, x_db, vis.model_vertices, obs, vis.surface)
        t_exact = (time.perf_counter() - t) * 1e3
        if k == 0:
            continue   # JIT, room fit
        for name in ("skin", "render", "visibility", "extrema", "total"):
            stats[f"visibility model: {name}"].append(vis.timings[name])
        stats["cloud grid (observe)"].append(t_grid)
        stats["exact correspondences, both terms"].append(t_exact)
        for name, res in out.results.items():
            stats[f"optimisation from X^{name.upper() if name == 'db' else name}"].append(res.ms)
        stats["fusion total (both optimisations)"].append(out.timings["total"])
        stats["stages 5-7"].append(vis.timings["total"] + out.timings["total"])
        clip = stats["clips"][-1]
        clip["X^DB"].append(joint_error_mm(pose, x_db, truth))
        clip["fused, X^DB branch only"].append(
            joint_error_mm(pose, out.results["db"].params, truth))
        clip["fused"].append(joint_error_mm(pose, out.params, truth))
        clip["X^last chosen"].append(out.which == "last")
        clip["visible parts"].append(len(vis.visible_parts))


def main():
    tracker, render_mesh = BodyModel.load("tracker"), BodyModel.load("render")
    stats = defaultdict(list)
    rng = np.random.default_rng(0)
    for path, start, turn in CLIPS:
        run_clip(path, start, turn, tracker, render_mesh, stats, rng)
    n = len(stats["stages 5-7"])
    print(f"stages 5-7, 320x240, {n} frames of {len(CLIPS)} clips, one thread")
    for key, values in stats.items():
        if key == "clips":
            continue
        ms = np.array(values)
        print(f"  {key:<40} median {np.median(ms):6.3f} ms   p95 {np.percentile(ms, 95):6.3f} ms")
    print(f"  {'':<40} {1e3 / np.median(stats['stages 5-7']):6.0f} frames/s (median, stages 5-7)")
    print("joint error (mean of the 16 evaluation joints), mm: mean / median / p95")
    for clip in stats["clips"]:
        print(f"  {clip['name']}: X^last chosen in {np.mean(clip['X^last chosen']):.0%} of frames, "
              f"visible parts {np.mean(clip['visible parts']):.2f} of 5")
        for key in ("X^DB", "fused, X^DB branch only", "fused"):
            e = np.array(clip[key])
            print(f"    {key:<38} {e.mean():6.1f} {np.median(e):6.1f} {np.percentile(e, 95):6.1f}")


if __name__ == "__main__":
    main()
