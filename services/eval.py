"""``fusepose eval REC...``: offline tracking of recordings, scored against their truth.

The recordings are replayed message by message through the same
``TrackingSession`` the tracker service runs; truth messages are kept aside
for scoring and never reach the tracker.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from common import config
from common.sensors import IMU_NAMES
from common.skeleton import EVAL_JOINTS, Skeleton
from common.tracker.database import DatabaseError, PoseDatabase
from common.tracker.dense import DenseParams, add_arm_starts_argument
from common.tracker.drift import DriftParams
from common.tracker.calibration import BONES, LIMB_BONES, bone_lengths
from common.tracker.factory import (TrackerBuildError, TrackerFactory, calibrating_factory,
                                    template_actor, tracker_factory)
from common.tracker.metrics import IN_VIEW_MIN, SequenceErrors, joint_errors
from common.tracker.pipeline import TrackerSettings
from common.tracker.session import TrackingSession
from common.tracker.variants import DEFAULT_VARIANT, NAMES as VARIANTS
from common.wire import schema
from common.wire.recording import RecordingError, RecordingReader, RecordingWriter

PLOT_JOINTS = ("Head", "LeftHand", "RightHand", "LeftForeArm", "RightForeArm",
               "LeftFoot", "RightFoot", "LeftLeg", "RightLeg", "Spine1")


ACTORS = ("recording", "estimate", "template")


def add_parser(sub) -> None:
    p = sub.add_parser("eval", help="track recordings offline and score them against truth")
    p.add_argument("recordings", nargs="+", metavar="REC")
    p.add_argument("--variant", choices=VARIANTS, default=DEFAULT_VARIANT,
                   help=f"tracker variant (default: {DEFAULT_VARIANT})")
    p.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    p.add_argument("--poses-out", metavar="REC",
                   help="write the tracked poses (one recording; with several inputs, "
                        "REC gets the input's name appended)")
    p.add_argument("--plots", metavar="DIR", help="error-over-time PNG per sequence")
    p.add_argument("--db", help="pose database (default: built and cached when missing)")
    p.add_argument("--drop-sensor", metavar="NAME", action="append", default=[],
                   choices=IMU_NAMES, help="track as if this IMU were silent for the whole "
                                           "recording (its readings reported failed, as the "
                                           "gateway's --drop-sensor does); repeatable")
    p.add_argument("--drift-correction", action="store_true",
                   help="correct each forearm and lower-leg IMU's heading drift from the depth "
                        "fit (for sensors that drift tens of degrees a minute; "
                        "docs/tracker_stages.md)")
    p.add_argument("--threads", type=config.positive_int, default=TrackerSettings.threads,
                   metavar="N", help="threads the dense stage solves a frame's starts on at "
                                     f"once (default: {TrackerSettings.threads}; 1: one "
                                     "after another; the poses are the same)")
    add_arm_starts_argument(p)
    p.add_argument("--actor", choices=ACTORS, default="recording",
                   help="the skeleton the tracker gets: recording (the meta's actor, the "
                        "default: the truth, for ablations), estimate (calibrated from the "
                        "sensors' first seconds, as the live tracker does with no actor "
                        "option: the realistic protocol) or template (the uncalibrated start)")
    p.add_argument("--data", help="data folder (default: $FUSEPOSE_DATA or ../shared/data)")


def _poses_path(arg: str, rec: Path, many: bool) -> Path:
    out = Path(arg)
    return out.with_name(f"{out.stem}-{rec.stem}{out.suffix}") if many else out


WARM_UP_FRAMES = 20


def warm_up(reader: RecordingReader, make: TrackerFactory) -> None:
    """Track the first frames once with a throwaway tracker, so the timed run measures
    the pipeline, not numba's compilation."""
    session, frames = None, 0
    for key, t_recv, payload in reader:
        try:
            msg = schema.decode(payload)
        except schema.SchemaError:
            continue
        if isinstance(msg, schema.DepthFrame):
            if session is None:
                session = TrackingSession(make(msg.intrinsics()), "warm-up")
            session.on_depth(msg)
            frames += 1
            if frames >= WARM_UP_FRAMES:
                return
        elif isinstance(msg, schema.ImuBundle) and session is not None:
            session.on_imu(msg)


def silenced(bundle: schema.ImuBundle, drop: frozenset[str]) -> schema.ImuBundle:
    """The bundle with the IMUs ``drop`` reported failed."""
    return dataclasses.replace(bundle, quat=bundle.quat.copy(),
                               ok=bundle.ok & ~np.isin(bundle.names, list(drop)))


def track_recording(path: Path, db: PoseDatabase, variant: str, data: Path,
                    poses_out: Path | None = None, drop: frozenset[str] = frozenset(),
                    settings: TrackerSettings = TrackerSettings(),
                    actor: str = "recording") -> dict:
    """Track one recording as a live tracker would and score it against its truth.
    ``actor`` (ACTORS): whose skeleton the tracker gets: the recording's meta (the
    truth, for ablations), an estimate from the sensors (the actor calibration, as a
    tracker given no actor makes it live), or the template it starts from."""
    reader = RecordingReader(path)
    make, calibrating = _actor_factory(reader, path, db, variant, data, settings, actor)
    warm_up(reader, make)
    counters = schema.RejectCounter()
    session = None
    truth: dict[float, schema.PoseMessage] = {}
    tracked: list[tuple[schema.PoseMessage, object]] = []
    records: list[tuple[str, float, bytes]] = []
    pipeline_s = 0.0
    source = f"eval-{variant}"
    try:
        for key, t_recv, payload in reader:
            try:
                msg = schema.decode(payload, counters, key=key)
            except schema.SchemaError:
                continue
            if isinstance(msg, schema.ImuBundle):
                if session is not None:
                    session.on_imu(silenced(msg, drop) if drop else msg)
            elif isinstance(msg, schema.DepthFrame):
                if session is None:
                    session = TrackingSession(make(msg.intrinsics()), source=source,
                                              clock=lambda: t_recv, calibrating=calibrating)
                began = time.perf_counter()
                pose, result = session.on_depth(msg)
                pipeline_s += time.perf_counter() - began
                tracked.append((pose, result))
                records.append((f"fusepose/pose/{source}", t_recv, schema.encode(pose)))
            elif msg.type == "truth":
                truth[round(msg.t, 6)] = msg
    finally:
        if poses_out is not None:
            # Written at the end, so the meta holds the actor the calibration estimated.
            _write_poses(poses_out, reader.meta, path, source, variant,
                         _tracker_meta(session, make, variant, actor), records)
    # The calibration's solve ran in line here; live it has a thread of its own.
    solve_s = calibrating.solve_s if calibrating is not None else 0.0
    scores = _score(path, variant, tracked, truth, pipeline_s - solve_s, counters)
    return {**scores, **_actor_scores(reader.meta, session, make, actor)}


def _actor_factory(reader, path, db, variant, data, settings, actor):
    """The first trackers' factory, and the calibration cycle when ``actor`` is estimate."""
    if actor == "estimate":
        calibrating = calibrating_factory(db, variant, data, settings)
        return calibrating.factory, calibrating
    if actor == "template":
        return tracker_factory(template_actor(data), db, variant, data, settings), None
    if "actor" not in reader.meta:
        raise RecordingError(f"{path}: its meta has no actor skeleton (DESIGN §6); "
                             "track it with --actor estimate")
    return tracker_factory(Skeleton.from_meta(reader.meta["actor"]), db, variant, data,
                           settings), None


def _tracker_meta(session, make, variant: str, actor: str) -> dict:
    """What the pose recording's meta says of the tracker: the skeleton it tracked with
    at the end (the estimate, once calibrated) and how it got it."""
    cal = None if session is None else session.calibrating
    factory = make if cal is None else cal.factory
    meta = {"actor": factory.actor.to_meta(), "variant": variant, "actor_mode": actor,
            "girth": factory.fitted.girth}
    if cal is not None:
        meta["calibration"] = cal.snapshot()
    return meta


def _write_poses(out: Path, meta: dict, path: Path, source: str, variant: str, tracker: dict,
                 records: list) -> None:
    with RecordingWriter(out, {**meta, "tracker_variant": variant, "tracked_from": path.name,
                               "trackers": {source: tracker}}) as writer:
        for key, t_recv, payload in records:
            writer.write(key, t_recv, payload)


def _actor_scores(meta: dict, session, make, actor: str) -> dict:
    """The actor mode, the calibration's figures, and the skeleton's bone-length error
    against the recording's actor (scoring only: the tracker never read it)."""
    out = {"actor": actor}
    cal = None if session is None else session.calibrating
    if cal is not None:
        out["calibration"] = cal.snapshot()
    used = (make if cal is None else cal.factory).actor
    if "actor" in meta:
        err = np.abs(bone_lengths(used) - bone_lengths(Skeleton.from_meta(meta["actor"])))
        out["bone_error_mm"] = float(err.mean() * 1000)
        out["limb_bone_error_mm"] = float(err[list(LIMB_BONES)].mean() * 1000)
        out["bone_errors_mm"] = {f"{a}-{b}": round(float(e) * 1000, 1)
                                 for (a, b), e in zip(BONES, err)}
    return out


def _score(path, variant, tracked, truth, pipeline_s, counters) -> dict:
    pairs = [(p, r, truth.get(round(p.t, 6))) for p, r in tracked]
    pairs = [x for x in pairs if x[2] is not None]
    if not pairs:
        raise RecordingError(f"{path}: no depth frame with a matching truth message")
    pos = np.stack([p.position for p, _, _ in pairs])
    tru = np.stack([t.position for _, _, t in pairs])
    cam, rel = joint_errors(pos, tru)
    counted = np.array([t.in_view >= IN_VIEW_MIN for _, _, t in pairs])
    seq = SequenceErrors(t=np.array([p.t for p, _, _ in pairs]), camera=cam, relative=rel,
                         counted=counted)
    lookups = Counter(p.lookup for p, _, _ in pairs)
    states = Counter(p.state for p, _, _ in pairs)
    stages = defaultdict(list)
    for _, r, _ in pairs:
        for name, ms in r.timings_ms.items():
            stages[name].append(ms)
    n = len(tracked)
    return {"sequence": path.stem, "recording": str(path), "variant": variant,
            **seq.summary(), "frames_total": n,
            "lookup_share": {k: v / len(pairs) for k, v in sorted(lookups.items())},
            "states": dict(sorted(states.items())),
            # frames whose tracking used the IMUs (t0 aligned and readings there)
            "imu_share": float(np.mean([r.trace.aligned for _, r, _ in pairs])),
            "fps": n / pipeline_s if pipeline_s > 0 else 0.0,
            "stage_ms": {k: float(np.mean(v)) for k, v in stages.items()},
            "rejected": counters.snapshot()["rejected"], "_errors": seq}


def plot_errors(result: dict, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seq: SequenceErrors = result["_errors"]
    rows = [EVAL_JOINTS.index(j) for j in PLOT_JOINTS]
    t = seq.t - seq.t[0]
    err = np.where(seq.counted[:, None], seq.camera[:, rows] * 1000, np.nan)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    im = ax.imshow(err.T, aspect="auto", cmap="magma_r", vmin=0, vmax=200,
                   extent=(t[0], t[-1], len(rows) - 0.5, -0.5), interpolation="nearest")
    ax.set_yticks(range(len(rows)), PLOT_JOINTS, fontsize=8)
    ax.set_title(f"{result['sequence']} ({result['variant']}): joint error over time, "
                 f"mean {result.get('mean_mm', float('nan')):.1f} mm", fontsize=10)
    fig.colorbar(im, ax=[ax, ax2], label="error (mm)")
    mean = np.full(len(t), np.nan)
    mean[seq.counted] = seq.camera[seq.counted].mean(axis=1) * 1000
    ax2.plot(t, mean, lw=1)
    ax2.set_ylabel("mean (mm)", fontsize=8)
    ax2.set_xlabel("time (s)")
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    data = config.data_dir(args.data)
    try:
        db = PoseDatabase.load(Path(args.db)) if args.db else PoseDatabase.load_or_build(data=data)
    except DatabaseError as exc:
        print(f"fusepose eval: {exc}", file=sys.stderr)
        return 2
    settings = TrackerSettings(drift=DriftParams() if args.drift_correction else None,
                               threads=args.threads,
                               dense=DenseParams(arm_starts=args.arm_starts))
    results = []
    many = len(args.recordings) > 1
    for rec in map(Path, args.recordings):
        out = _poses_path(args.poses_out, rec, many) if args.poses_out else None
        try:
            r = track_recording(rec, db, args.variant, data, out, frozenset(args.drop_sensor),
                                settings, args.actor)
        except RecordingError as exc:  # its message names the file already
            print(f"fusepose eval: {exc}", file=sys.stderr)
            return 2
        except (TrackerBuildError, ValueError) as exc:
            print(f"fusepose eval: {rec}: {exc}", file=sys.stderr)
            return 2
        results.append(r)
        print(f"{r['sequence']:<24} {args.variant:<6} {r.get('mean_mm', float('nan')):7.1f} mm "
              f"(root-relative {r.get('root_relative_mean_mm', float('nan')):6.1f} mm) "
              f"{r['frames']:5d} frames  optical {r['lookup_share'].get('optical', 0):.2f}  "
              f"{r['fps']:6.1f} frames/s" + _actor_line(r))
        if args.plots:
            Path(args.plots).mkdir(parents=True, exist_ok=True)
            plot_errors(r, Path(args.plots) / f"{r['sequence']}-{args.variant}.png")
    summary = {**_summary(results, args.variant), "dropped_sensors": sorted(args.drop_sensor)}
    print(f"{'mean':<24} {args.variant:<6} {summary['mean_mm']:7.1f} mm  {summary['fps']:.1f} frames/s")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0


def _actor_line(r: dict) -> str:
    if r["actor"] == "recording":
        return ""
    cal = r.get("calibration") or {}
    est = cal.get("estimate") or {}
    bones = (f"  bones {r['bone_error_mm']:.1f} mm (limbs {r['limb_bone_error_mm']:.1f})"
             if "bone_error_mm" in r else "")
    mounts = (", mounts " + " ".join(f"{n} {d:.0f}°" for n, d in est["mount_deg"].items())
              if "mount_deg" in est else "")
    return (f"  actor {r['actor']}{bones}" + (f" (calibration {cal['state']}, {est['frames']} "
            f"frames over {est['data_s']:.1f} s, {est['compute_s']:.1f} s compute{mounts})"
            if est else f" (calibration {cal['state']})" if cal else ""))


def _summary(results: list[dict], variant: str) -> dict:
    frames = sum(r["frames_total"] for r in results)
    seconds = sum(r["frames_total"] / r["fps"] for r in results if r["fps"] > 0)
    seqs = [{k: v for k, v in r.items() if not k.startswith("_")} for r in results]
    return {"variant": variant, "fps": frames / seconds if seconds else 0.0,
            "mean_mm": float(np.mean([r["mean_mm"] for r in results if r["frames"]])),
            "sequences": seqs}
