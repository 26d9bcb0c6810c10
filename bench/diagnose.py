"""Where the hdb error comes from, stage by stage (docs/benchmark.md, "Stage by stage").

Run: .venv/bin/python bench/diagnose.py [REC ...] [--variant hdb] [--sweep] [--coverage]
(default: the benchmark's recordings in .cache/benchmark/recordings).

Tracks each recording as ``fusepose eval`` does and, per counted frame
(truth ``in_view`` >= 0.9), compares with the truth:

- the database poses the lookup handed on (X^DB, the chosen one, and X_S^DB,
  the inertial one), placed by the pipeline, and the final pose: mean error
  over the 16 evaluation joints, camera space and root-relative;
- the root heading of X^DB (from the root IMU after t0) and of the final pose;
- the truth projected onto the tracker's 42 parameters (what the model can
  reach at best) and Eq. 3 in that pose against Eq. 3 in the final pose,
  both with the frame's own correspondence set: when the truth has the lower
  energy the solver stopped short of it; when the final pose has the lower
  energy, the energy itself prefers a wrong pose.

``--sweep``: on the frames where the optical hit was taken, the root-relative
error of the optical and the inertial hit, and what Eq. 8 would keep for a
grid of (τ1, τ2).  ``--coverage``: the best database pose for each truth frame
(ideal features, heading-aligned, root-relative), a floor for any lookup.
``--oracle``: track with that best pose as both lookups' hit (X^DB = X_S^DB),
a ceiling for what any lookup can give the rest of the pipeline.
"""
from __future__ import annotations

import argparse
import math
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from common import config, quat
from common.skeleton import EVAL_INDEX, Skeleton, local_to_params
from common.tracker import lookup
from common.tracker.database import PoseDatabase
from common.tracker.energy import energy
from common.tracker.factory import tracker_factory
from common.tracker.features import heading_of, heading_quat
from common.tracker.metrics import IN_VIEW_MIN
from common.tracker.session import TrackingSession
from common.tracker.variants import NAMES as VARIANTS
from common.wire import schema
from common.wire.recording import RecordingReader, read_messages

DEFAULT_DIR = config.cache_dir() / "benchmark" / "recordings"


SWEEP_TAU1 = (1.15, 0.6, 0.3, 0.15)   # m
SWEEP_TAU2 = (4.0, 2.0, 1.0, 0.6)     # rad


class OracleLookup(lookup.LookupStage):
    """Stage 4 with the truth: after t0 both hits are the database pose nearest the
    truth of the frame being tracked (``truth``, set before it)."""

    def __init__(self, adb, variant, **kwargs):
        super().__init__(adb, variant, **kwargs)
        self.truth: schema.PoseMessage | None = None
        self._tree = pose_tree(relative_joints(adb))

    def __call__(self, ext, centroid, heading, imu_quats=None, ok=None) -> lookup.LookupResult:
        found = super().__call__(ext, centroid, heading, imu_quats, ok)
        if self.truth is None or found.inertial is None:  # before t0: as the tracker does
            return found
        _, index = self._tree.query(normalised_truth(self.truth).reshape(-1))
        hit = lookup.Hit(int(index), 0.0)
        return lookup.LookupResult(hit, hit, "inertial")


def relative_joints(adb) -> np.ndarray:
    """(P, 16, 3): each database pose's evaluation joints relative to its Hips."""
    return adb.positions[:, EVAL_INDEX] - adb.positions[:, :1]


def pose_tree(rel: np.ndarray) -> cKDTree:
    """A tree over whole poses of :func:`relative_joints` (one row per pose)."""
    return cKDTree(rel.reshape(len(rel), -1))


def normalised_truth(m: schema.PoseMessage) -> np.ndarray:
    """The truth's evaluation joints relative to its Hips, its heading turned away."""
    return quat.rotate(heading_quat(-heading_of(m.rotation[0])),
                       m.position[EVAL_INDEX] - m.position[0])


def truth_params(truth: schema.PoseMessage) -> np.ndarray:
    g = truth.rotation
    local = np.array([g[0] if p < 0 else quat.mul(quat.conj(g[p]), g[j])
                      for j, p in enumerate(truth.parents)])
    return local_to_params(truth.position[None, 0], local[None])[0]


def joint_error(model, params, truth: schema.PoseMessage, relative: bool = False) -> float:
    pos, _ = model.joints(params)
    a, b = pos[EVAL_INDEX], truth.position[EVAL_INDEX]
    if relative:
        a, b = a - pos[0], b - truth.position[0]
    return float(np.linalg.norm(a - b, axis=1).mean() * 1000)


def heading_deg(model, params) -> float:
    _, rot = model.joints(params)
    front = quat.rotate(rot[0], np.array([0.0, 0.0, 1.0]))
    return math.degrees(math.atan2(front[0], front[2]))


def angle_gap(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def frame_row(model, result, truth: schema.PoseMessage) -> dict:
    trace = result.trace
    xt = truth_params(truth)
    vis, obs = trace.visibility, trace.observation
    # The sparse energy (Eq. 3-5); a dense frame keeps no sparse observation.
    truth_lower = float("nan") if obs is None else float(
        energy(model, xt, vis.model_vertices, obs, vis.surface).value
        < energy(model, result.params, vis.model_vertices, obs, vis.surface).value)
    head_t = heading_deg(model, xt)
    row = {"which": trace.which, "lookup": result.lookup,
           "truth_lower": truth_lower,
           "head_db": angle_gap(heading_deg(model, trace.x_db), head_t),
           "head_final": angle_gap(heading_deg(model, result.params), head_t),
           "reach": joint_error(model, xt, truth)}
    if trace.lookup.eps is not None:   # Eq. 8 chose in this frame
        row.update(eps=trace.lookup.eps, delta=trace.lookup.delta)
    for name, params in (("final", result.params), ("x_db", trace.x_db), ("x_s", trace.x_s_db)):
        row[name] = joint_error(model, params, truth)
        row[f"{name}_rel"] = joint_error(model, params, truth, relative=True)
    return row


def diagnose(path: Path, db: PoseDatabase, variant: str, data: Path,
             oracle: bool = False) -> list[dict]:
    reader = RecordingReader(path)
    make = tracker_factory(Skeleton.from_meta(reader.meta["actor"]), db, variant, data)
    messages = []
    for key, _t, payload in reader:
        try:
            messages.append(schema.decode(payload, key=key))
        except schema.SchemaError:
            continue
    truth = {round(m.t, 6): m for m in messages
             if isinstance(m, schema.PoseMessage) and m.type == "truth"}
    session, stage, rows = None, None, []
    for m in messages:
        if isinstance(m, schema.ImuBundle) and session is not None:
            session.on_imu(m)
        elif isinstance(m, schema.DepthFrame):
            if session is None:
                s = make.settings
                stage = OracleLookup(make.adb, make.variant, tau1=s.tau1, tau2=s.tau2) \
                    if oracle else None
                session = TrackingSession(make(m.intrinsics(), stage), "diagnose")
            t = truth.get(round(m.t, 6))
            if stage is not None:
                stage.truth = t
            _, result = session.on_depth(m)
            if t is not None and t.in_view >= IN_VIEW_MIN and result.trace.fusion is not None:
                rows.append(frame_row(session.tracker.model, result, t))
    return rows


COLUMNS = ("final", "final_rel", "x_db", "x_db_rel", "x_s", "x_s_rel", "reach",
           "head_db", "head_final")


def summary(name: str, rows: list[dict]) -> str:
    mean = {c: np.mean([r[c] for r in rows]) for c in COLUMNS}
    bad = [r for r in rows if r["final"] > 80.0]
    lower = np.mean([r["truth_lower"] for r in rows])
    lower_bad = np.mean([r["truth_lower"] for r in bad]) if bad else float("nan")
    last = Counter(r["which"] for r in rows)["last"] / len(rows)
    cells = " | ".join(f"{mean[c]:.0f}" for c in COLUMNS)
    return (f"| {name} | {cells} | {lower:.0%} | {len(bad) / len(rows):.0%} | {lower_bad:.0%} "
            f"| {last:.0%} |")


def sweep(rows: list[dict]) -> None:
    """What Eq. 8 keeps of the optical hits for a grid of thresholds."""
    rows = [r for r in rows if r["lookup"] == "optical" and "eps" in r]
    if not rows:
        print("no frame took the optical hit")
        return
    eps, delta = (np.array([r[k] for r in rows]) for k in ("eps", "delta"))
    opt, ine = (np.array([r[k] for r in rows]) for k in ("x_db_rel", "x_s_rel"))
    print(f"\n{len(rows)} frames took the optical hit: optical {opt.mean():.0f} mm, inertial "
          f"{ine.mean():.0f} mm, optical better in {np.mean(opt < ine):.0%}, oracle "
          f"{np.minimum(opt, ine).mean():.0f} mm (root-relative)")
    print("| τ1 (m) | τ2 (rad) | optical kept | lookup error (mm) |\n|---|---|---|---|")
    for t1 in SWEEP_TAU1:
        for t2 in SWEEP_TAU2:
            keep = (eps < t1) & (delta < t2)
            print(f"| {t1} | {t2} | {keep.mean():.0%} | {np.where(keep, opt, ine).mean():.0f} |")


def coverage(path: Path, db: PoseDatabase, data: Path) -> str:
    """Mean and p90 distance (mm) from each truth frame to its best database pose."""
    adb = tracker_factory(Skeleton.from_meta(RecordingReader(path).meta["actor"]), db, "hdb",
                          data).adb
    rel = relative_joints(adb)
    tree = pose_tree(rel)
    gaps = []
    for _, _, m in read_messages(path, "fusepose/truth"):
        if m.in_view < IN_VIEW_MIN:
            continue
        p = normalised_truth(m)
        _, i = tree.query(p.reshape(-1))
        gaps.append(np.linalg.norm(rel[i] - p, axis=1).mean() * 1000)
    return f"| {path.stem} | {np.mean(gaps):.0f} | {np.percentile(gaps, 90):.0f} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="*", type=Path)
    ap.add_argument("--variant", default="hdb", choices=VARIANTS)
    ap.add_argument("--sweep", action="store_true", help="also sweep Eq. 8's thresholds")
    ap.add_argument("--coverage", action="store_true",
                    help="only the database coverage floor per sequence")
    ap.add_argument("--oracle", action="store_true",
                    help="track with the best database pose as the lookups' hit")
    ap.add_argument("--data", help="data folder (default: $FUSEPOSE_DATA or ../shared/data)")
    args = ap.parse_args()
    recs = args.recordings or sorted(DEFAULT_DIR.glob("*.rec"))
    if not recs:
        raise SystemExit("no recordings (run bench/benchmark.py first, or name them)")
    data = config.data_dir(args.data)
    db = PoseDatabase.load_or_build(data=data)
    if args.coverage:
        print("| sequence | best database pose, mean (mm) | p90 (mm) |\n|---|---|---|")
        for rec in recs:
            print(coverage(rec, db, data), flush=True)
        return
    every = []
    print("| sequence | final | final rel. | X^DB | X^DB rel. | X_S^DB | X_S^DB rel. | reach "
          "| heading X^DB (°) | heading final (°) | E(truth) < E(final) | frames > 80 mm "
          "| of these E(truth) < E(final) | X^last wins |")
    print("|" + "---|" * 14)
    for rec in recs:
        rows = diagnose(rec, db, args.variant, data, args.oracle)
        every += rows
        print(summary(rec.stem, rows), flush=True)
    if args.sweep:
        sweep(every)


if __name__ == "__main__":
    main()
