"""The actor calibration against the true actor, per recording (docs/benchmark.md).

Tracks each recording with ``--actor recording`` (the meta's skeleton: the
truth), ``template`` (the uncalibrated start) and ``estimate`` (calibrated
from its first seconds, as a tracker given no actor does), and prints per
recording: the mean joint error of each over all frames, and over the frames
after the estimate took over (the template tracks the first seconds while the
calibration collects: what a user standing in front of the camera at start-up
would not notice), the bone-length errors of the estimate (all 15 bones
between evaluation joints; the 8 limb bones), its girth, the data it used
and its compute time.

Run: .venv/bin/python bench/bench_calibration.py REC... [--variant V] [--json OUT]
     .venv/bin/python bench/bench_calibration.py --table OUT.json...   (merge and print)
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common import config
from common.tracker.database import PoseDatabase
from common.tracker.variants import DEFAULT_VARIANT
from services.eval import track_recording

MODES = ("recording", "template", "estimate")


def _mean_from(result: dict, t_from: float | None) -> float | None:
    """Mean joint error (mm) over the counted frames captured after ``t_from``."""
    if t_from is None:
        return None
    seq = result["_errors"]
    keep = seq.counted & (seq.t > t_from)
    return float(seq.camera[keep].mean() * 1000) if keep.any() else None


def measure(rec: Path, db: PoseDatabase, variant: str, data: Path) -> dict:
    runs = {m: track_recording(rec, db, variant, data, actor=m) for m in MODES}
    cal = runs["estimate"]["calibration"]
    est = cal["estimate"] or {}
    switched = cal.get("switched_t")
    row = {"sequence": rec.stem, "calibration": cal["state"],
           "girth": est.get("girth"), "frames": est.get("frames"), "data_s": est.get("data_s"),
           "compute_s": est.get("compute_s"),
           "bones_mm": {m: runs[m].get("bone_error_mm") for m in ("template", "estimate")},
           "limb_bones_mm": {m: runs[m].get("limb_bone_error_mm")
                             for m in ("template", "estimate")}}
    row["mean_mm"] = {m: runs[m]["mean_mm"] for m in MODES}
    row["after_mm"] = {m: _mean_from(runs[m], switched) for m in MODES}
    return row


def print_table(rows: list[dict]) -> None:
    def f(x, fmt="{:.0f}"):
        return "–" if x is None else fmt.format(x)

    print("| sequence | recording | template | estimate | after: recording | estimate | "
          "bones template → estimate | limbs template → estimate | girth | data s | compute s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        m, a, b, lb = r["mean_mm"], r["after_mm"], r["bones_mm"], r["limb_bones_mm"]
        print(f"| {r['sequence']} | {f(m['recording'])} | {f(m['template'])} | "
              f"{f(m['estimate'])} | {f(a['recording'])} | {f(a['estimate'])} | "
              f"{f(b['template'])} → {f(b['estimate'])} | {f(lb['template'])} → "
              f"{f(lb['estimate'])} | {f(r['girth'], '{:.2f}')} | {f(r['data_s'], '{:.1f}')} | "
              f"{f(r['compute_s'], '{:.1f}')} |")
    for key in ("mean_mm", "after_mm"):
        done = [r for r in rows if r[key]["estimate"] is not None and r["after_mm"]["estimate"]]
        if done:
            means = {m: np.mean([r[key][m] for r in done]) for m in MODES}
            print(f"{key} over the {len(done)} calibrated sequences: " + ", ".join(
                f"{m} {v:.1f}" for m, v in means.items())
                + f" (estimate / recording {means['estimate'] / means['recording']:.2f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("recordings", nargs="*", type=Path)
    ap.add_argument("--variant", default=DEFAULT_VARIANT)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--table", nargs="+", type=Path, help="merge these outputs and print")
    ap.add_argument("--data")
    args = ap.parse_args()
    if args.table:
        rows = [r for path in args.table for r in json.loads(path.read_text())]
        print_table(sorted(rows, key=lambda r: r["sequence"]))
        return
    data = config.data_dir(args.data)
    db = PoseDatabase.load_or_build(data=data)
    rows = measure_all([lambda rec=rec: measure(rec, db, args.variant, data)
                        for rec in args.recordings], args.json)
    print_table(rows)


def measure_all(measures, json_out: Path | None) -> list[dict]:
    """Each measurement's row, printed as JSON when it is done (a long run shows its
    progress and keeps what it measured), and all of them into ``json_out``."""
    rows = []
    for measure_one in measures:
        rows.append(measure_one())
        print(json.dumps(rows[-1]), flush=True)
    if json_out:
        json_out.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
