"""Pose database and lookup (tracker stage 4): build, retarget, query times, lookup accuracy.

1. Build the full database (every clip but HOLDOUT) and time it; time
   ``for_actor`` (retargeting to one actor + kd-trees).
2. Query times (median, p95) of optical_lookup, inertial_lookup and delta.
3. Lookup accuracy on the held-out clips, per clip and overall: mean error
   (mm) over the 16 evaluation joints of the optical hit, the inertial hit
   and the Eq. 8 choice against the truth (BVH joint positions), both
   normalised (Hips at the origin, heading removed), so it is the pose error
   alone.  "oracle" is the database pose nearest the truth in those joint
   positions: what no lookup can beat.
   - ideal: features of the truth pose itself (tips and visible centroid of
     the actor's tracker mesh, virtual sensors), true heading;
   - real: the synthetic rig of ``fusepose synth`` (render mesh, Kinect
     model, IMU model), stages 1-2 (segmentation, 50 geodesic extrema), the
     point-cloud centroid, heading from the root IMU aligned once at the
     first frame with the truth (as the paper's t0), ε̄ learnt online; only
     frames with in_view >= 0.9.  Also the camera-space error of the chosen
     pose put back with ``pose_in_camera``, the labelling accuracy of the
     extrema and the centroid error of the visible-surface model.

    python bench/bench_lookup.py [--stride N] [--seconds S] [--clips 13_18 ...] [--db PATH]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import cKDTree

from common import quat
from common.body import BodyModel
from common.config import data_dir
from common.motion import load_motion
from common.sensors import MOUNTS, virtual_sensors
from common.sim.depth_model import DEPTH_SCALE
from common.sim.rig import SyntheticRig
from common.skeleton import EVAL_INDEX, PARENTS, fk, local_to_params, params_to_local
from common.tracker import lookup as lk
from common.tracker.database import HOLDOUT, BuildSettings, PoseDatabase, clip_files
from common.tracker.features import (END_EFFECTORS, BodySurface, heading_of, heading_quat,
                                     optical_feature, to_normalised)
from common.tracker.geodesic import geodesic_extrema
from common.tracker.segmentation import Segmenter

LABEL_RADIUS_M = 0.15  # an extremum this near a true tip counts as that end effector


def pose_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean evaluation-joint distance (…,) of joint sets (…, 23, 3), Hips aligned."""
    a = a - a[..., :1, :]
    b = b - b[..., :1, :]
    return np.linalg.norm(a[..., EVAL_INDEX, :] - b[..., EVAL_INDEX, :], axis=-1).mean(-1)


def normalised_truth(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Joint positions (N, 23, 3) with the Hips at the origin and the heading removed."""
    turn = heading_quat(-heading_of(rot[:, 0]))
    return quat.rotate(turn[:, None], pos - pos[:, :1])


def timed(fn, args) -> np.ndarray:
    out = np.empty(len(args))
    for i, a in enumerate(args):
        t = time.perf_counter()
        fn(*a)
        out[i] = time.perf_counter() - t
    return out * 1e3


def line(label: str, ms: np.ndarray) -> str:
    return f"  {label:<26} median {np.median(ms):7.3f} ms   p95 {np.percentile(ms, 95):7.3f} ms"


class Oracle:
    """Nearest database pose in Hips-relative joint positions."""

    def __init__(self, adb):
        rel = adb.positions - adb.positions[:, :1]
        self.tree = cKDTree(rel[:, EVAL_INDEX].reshape(len(rel), -1))

    def __call__(self, truth_n: np.ndarray) -> np.ndarray:
        return self.tree.query(truth_n[:, EVAL_INDEX].reshape(len(truth_n), -1))[1]


# ------------------------------------------------------------------ ideal features

def ideal(adb, motion, body, stride: int) -> dict:
    times = motion.times[::4 * stride]  # 30 Hz / stride
    root, local = motion.sample(times)
    pos, rot = fk(motion.skeleton, root, local)
    truth_n = normalised_truth(pos, rot)
    params = local_to_params(root, local, motion.skeleton)
    params[:, [0, 2, 3]] = 0.0
    ppos, prot = fk(motion.skeleton, *params_to_local(params))
    surface = BodySurface.of(body.fit(motion.skeleton))
    tips, centre = surface.tips(ppos, prot), surface.centre(ppos, prot)
    rng = np.random.default_rng(0)
    opt, lab = [], []
    for i in range(len(times)):
        shuffled = rng.permutation(len(END_EFFECTORS))
        hit = lk.optical_lookup(adb, tips[i][shuffled], centre[i], 0.0)
        opt.append(hit.index)
        lab.append(np.array_equal(shuffled[list(hit.labelling)], np.arange(len(END_EFFECTORS))))
    direct = adb.optical_tree.query(optical_feature(tips, centre))[1]
    readings = virtual_sensors(rot)
    ine = [lk.inertial_lookup(adb, q).index for q in readings]
    db_pos = adb.positions
    return {"n": len(times),
            "optical": pose_error(db_pos[opt], truth_n), "optical_true_labels": pose_error(db_pos[direct], truth_n),
            "inertial": pose_error(db_pos[ine], truth_n), "oracle": pose_error(db_pos[Oracle(adb)(truth_n)], truth_n),
            "labels_ok": np.mean(lab)}


# ------------------------------------------------------------------ realistic features

def realistic(adb, motion, render_body, tracker_body, stride: int, seconds: float, seed: int) -> dict:
    start, end = float(motion.times[0]), min(float(motion.times[-1]), float(motion.times[0]) + seconds)
    rig = SyntheticRig(motion, render_body, seed=seed, bvh_start=start, bvh_end=end, t0=0.0)
    surface = BodySurface.of(tracker_body.fit(motion.skeleton))
    seg = Segmenter(rig.intr)
    eps_bar = lk.EpsBar()
    frames = int(np.floor((end - start) * rig.settings.fps)) + 1
    rows, imu, q_root0, g_root0 = [], None, None, None
    for k in range(frames):
        bundles = rig.imu_until(rig.frame_time(k))
        imu = bundles[-1].quat if bundles else imu
        depth, truth = rig.frame(k)
        s = seg.segment(depth.image_u16(), DEPTH_SCALE)
        if imu is None or k % stride:
            continue
        true_pos, true_rot = truth.position, truth.rotation
        if q_root0 is None:  # t0: the one alignment of root IMU and camera (paper Sect. 4)
            q_root0, g_root0 = imu[0], virtual_sensors(true_rot[None])[0, 0]
        q_x_root = quat.mul(g_root0, quat.mul(quat.conj(q_root0), imu[0]))
        heading = float(heading_of(quat.mul(q_x_root, quat.conj(MOUNTS[0]))))
        if truth.in_view < 0.9 or s.n < 300:
            continue
        e = geodesic_extrema(s.mask, s.points, n_extrema=50)
        if e.m < 5:
            continue
        rows.append(_frame_row(adb, surface, e, s.centroid, heading, imu, true_pos, true_rot, eps_bar))
    if not rows:
        return {"n": 0}
    out = {key: np.array([r[key] for r in rows]) for key in rows[0]}
    out["n"] = len(rows)
    return out


def _frame_row(adb, surface, e, centroid, heading, imu, true_pos, true_rot, eps_bar) -> dict:
    truth_n = normalised_truth(true_pos[None], true_rot[None])[0]
    opt = lk.optical_lookup(adb, e.points, centroid, heading)
    ine = lk.inertial_lookup(adb, imu)
    eps_bar.offer(e.eps, lk.hits_agree(adb, opt, ine))
    eps = lk.epsilon(e.eps, eps_bar.value) if eps_bar.ready else np.inf
    d = lk.delta(adb, opt.index, imu)
    choice = lk.select(eps, d)
    chosen = opt if choice == "optical" else ine
    # Truth tips/centre on the tracker mesh of the true (camera-space) pose.
    local = quat.mul(quat.conj(true_rot[PARENTS]), true_rot)
    local[0] = true_rot[0]
    tpos, trot = fk(adb.skeleton, true_pos[0] - adb.skeleton.offsets[0], local)
    tips = surface.tips(tpos[None], trot[None])[0]
    view = -tpos[0] / np.linalg.norm(tpos[0])
    view = view - view[1] * np.array([0.0, 1.0, 0.0])
    centre = surface.centre(tpos[None], trot[None], view / np.linalg.norm(view))[0]
    near = np.linalg.norm(e.points[:5, None] - tips[None], axis=-1)
    truth_label = np.where(near.min(1) < LABEL_RADIUS_M, near.argmin(1), -1)
    heuristic = lk.label_extrema(to_normalised(e.points[:5], centroid, heading))
    cam = lk.pose_in_camera(adb, chosen.index, heading, centroid)
    cpos, _ = fk(adb.skeleton, *[a[0] for a in params_to_local(cam[None])])
    return {"optical": pose_error(adb.positions[opt.index], truth_n),
            "inertial": pose_error(adb.positions[ine.index], truth_n),
            "chosen": pose_error(adb.positions[chosen.index], truth_n),
            "truth_n": truth_n,
            "optical_chosen": choice == "optical",
            "camera": np.linalg.norm(cpos[EVAL_INDEX] - true_pos[EVAL_INDEX], axis=-1).mean(),
            "five_tips": np.array_equal(np.sort(truth_label), np.arange(5)),
            "labels_ok": np.array_equal(truth_label[heuristic], np.arange(5)),
            "hit_labels_ok": np.array_equal(truth_label[list(opt.labelling)], np.arange(5)),
            "centroid_err": centroid - centre, "heading_err": np.degrees(
                abs(np.remainder(heading - heading_of(true_rot[0]) + np.pi, 2 * np.pi) - np.pi))}


# ------------------------------------------------------------------ main

def mm(x) -> str:
    return f"{1e3 * np.mean(x):6.0f}" if len(x) else "     -"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stride", type=int, default=2, help="use every N-th 30 Hz frame")
    ap.add_argument("--seconds", type=float, default=10.0, help="realistic: seconds per clip")
    ap.add_argument("--clips", nargs="*", default=sorted(HOLDOUT))
    ap.add_argument("--db", help="use this database file instead of building one")
    ap.add_argument("--rate", type=float, default=BuildSettings.rate_hz)
    ap.add_argument("--dedup", type=float, default=BuildSettings.dedup_m)
    ap.add_argument("--playground-dedup", type=float, default=BuildSettings.playground_dedup_m)
    ap.add_argument("--no-real", action="store_true", help="ideal features only")
    args = ap.parse_args()
    data = data_dir()
    files = clip_files(data)
    tracker_body = BodyModel.load("tracker")
    if args.db:
        db = PoseDatabase.load(args.db)
        print(f"database {args.db}: {len(db)} poses")
    else:
        t = time.perf_counter()
        db = PoseDatabase.build(data, progress=False, settings=BuildSettings(args.rate, args.dedup, args.playground_dedup))
        print(f"build: {len(db)} poses from {db.meta['sampled']} sampled ({len(db.clip_names)} clips, "
              f"{args.rate:g} Hz, dedup {1e3 * args.dedup:g} mm, playground {1e3 * args.playground_dedup:g} mm) "
              f"in {time.perf_counter() - t:.1f} s")
    motions = {c: load_motion(files[c]) for c in args.clips}
    first = motions[args.clips[0]]
    t = time.perf_counter()
    adb = db.for_actor(first.skeleton, tracker_body)
    print(f"for_actor ({args.clips[0]}'s skeleton, kd-trees included): {time.perf_counter() - t:.2f} s")
    query_times(adb, first, tracker_body)
    render_body = BodyModel.load("render")
    totals: dict[str, list] = {}
    print("\nlookup error, mean over 16 joints, Hips aligned, heading removed (mm)")
    print(f"  {'clip':<7}{'mode':<6}{'frames':>7}{'optical':>8}{'inert.':>8}{'chosen':>8}{'oracle':>8}"
          f"{'camera':>8}  labels  opt.share")
    for c in args.clips:
        m = motions[c]
        a = adb if m is first else db.for_actor(m.skeleton, tracker_body)
        r = ideal(a, m, tracker_body, args.stride)
        _add(totals, "ideal", r)
        print(f"  {c:<7}{'ideal':<6}{r['n']:>7}{mm(r['optical']):>8}{mm(r['inertial']):>8}{'':>8}"
              f"{mm(r['oracle']):>8}{'':>8}  {r['labels_ok']:.2f}    (true labels {mm(r['optical_true_labels'])})")
        if args.no_real:
            continue
        r = realistic(a, m, render_body, tracker_body, args.stride, args.seconds, seed=1)
        if r["n"] == 0:
            print(f"  {c:<7}{'real':<6}      0 frames in view")
            continue
        r["oracle"] = pose_error(a.positions[Oracle(a)(r["truth_n"])], r["truth_n"])
        _add(totals, "real", r)
        print(f"  {c:<7}{'real':<6}{r['n']:>7}{mm(r['optical']):>8}{mm(r['inertial']):>8}"
              f"{mm(r['chosen']):>8}{mm(r['oracle']):>8}{mm(r['camera']):>8}  {_ratio(r)}"
              f"    {r['optical_chosen'].mean():.2f}")
    print("\noverall (frame-weighted)")
    for mode, r in totals.items():
        cat = {k: np.concatenate(v) for k, v in r.items()}
        extra = ""
        if mode == "real":
            ce = cat["centroid_err"]
            five = cat["five_tips"]
            extra = (f"\n    labelling: first five extrema on the five tips in {five.mean():.2f} of frames; "
                     f"there the heuristic is right in {cat['labels_ok'][five].mean():.2f}, the hit's "
                     f"labelling in {cat['hit_labels_ok'][five].mean():.2f}; optical error there "
                     f"{mm(cat['optical'][five])} mm"
                     f"\n    optical chosen {cat['optical_chosen'].mean():.2f}; camera-space error "
                     f"{mm(cat['camera'])} mm; heading error median {np.median(cat['heading_err']):.1f} deg"
                     f"\n    point-cloud centroid - visible-surface model: mean {np.round(1e3 * ce.mean(0))} mm, "
                     f"rms {np.round(1e3 * np.sqrt((ce ** 2).mean(0)))} mm")
            print(f"  real : {len(cat['optical'])} frames  optical {mm(cat['optical'])}  inertial "
                  f"{mm(cat['inertial'])}  chosen {mm(cat['chosen'])}  oracle {mm(cat['oracle'])}{extra}")
        else:
            print(f"  ideal: {len(cat['optical'])} frames  optical {mm(cat['optical'])} (true labels "
                  f"{mm(cat['optical_true_labels'])})  inertial {mm(cat['inertial'])}  oracle "
                  f"{mm(cat['oracle'])}  labelling right {np.mean(cat['labels_ok']):.2f}")


def _ratio(r) -> str:
    five = r["five_tips"]
    return f"{r['labels_ok'][five].mean():.2f}" if five.any() else "  - "


def _add(totals, mode, r) -> None:
    for k, v in r.items():
        if k in ("n", "truth_n"):
            continue
        totals.setdefault(mode, {}).setdefault(k, []).append(np.atleast_1d(v) if np.ndim(v) == 0
                                                             else np.asarray(v))


def query_times(adb, motion, body) -> None:
    """Query times on the clip's own poses (ideal features, so the trees do real work)."""
    times = motion.times[::8][:300]
    pos, rot = fk(motion.skeleton, *motion.sample(times))
    readings = virtual_sensors(rot)
    surface = BodySurface.of(body.fit(motion.skeleton))
    tips, centre = surface.tips(pos, rot), surface.centre(pos, rot)
    heading = heading_of(rot[:, 0])
    args_o = [(adb, tips[i], centre[i], heading[i]) for i in range(len(times))]
    args_i = [(adb, readings[i]) for i in range(len(times))]
    lk.optical_lookup(*args_o[0])
    print(f"query times over {len(times)} poses ({len(adb)} in the database)")
    print(line("optical_lookup (12 labels)", timed(lk.optical_lookup, args_o)))
    print(line("inertial_lookup", timed(lk.inertial_lookup, args_i)))
    print(line("delta (Eq. 7)", timed(lambda a, q: lk.delta(a, 0, q), args_i)))


if __name__ == "__main__":
    main()
