"""What each term of the dense energy buys: the benchmark's recordings tracked with
variant ``dense`` as configured, then with one term's weight set to 0 at a time,
and with the arm starts of late fusion off (``DenseParams.arm_starts``; every
other setting has them as ``--arm-starts MODE`` says, screened by default).

Run: .venv/bin/python bench/bench_dense_ablation.py [--recordings DIR] [--db FILE]
                                                   [--terms model hidden arm_starts ...]
                                                   [--arm-starts MODE] [--jobs N]

``--recordings`` defaults to the benchmark's (``bench/benchmark.py`` writes them),
``--db`` to the cached default database.  Prints a markdown table of the mean
joint error (mm) per sequence and setting, and the mean over the sequences.
``--jobs 2`` tracks two settings at a time (accuracy only: the frames/s of
parallel runs are not comparable).
"""
from __future__ import annotations

import argparse
import dataclasses
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from common import config
from common.tracker.dense import ARM_STARTS, DenseParams, DenseWeights

TERMS = ("model", "silhouette", "data", "hidden", "orient", "temporal")


def track_all(recordings: list[str], db_path: str | None, data: str, params: DenseParams
              ) -> dict[str, float]:
    """Mean joint error (mm) per recording with these dense settings."""
    from common.tracker.database import PoseDatabase
    from common.tracker.pipeline import TrackerSettings
    from services.eval import track_recording

    db = PoseDatabase.load(Path(db_path)) if db_path else PoseDatabase.load_or_build(data=data)
    settings = TrackerSettings(dense=params)
    return {Path(r).stem: track_recording(Path(r), db, "dense", Path(data),
                                          settings=settings)["mean_mm"] for r in recordings}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--recordings", default=str(config.cache_dir() / "benchmark" / "recordings"))
    ap.add_argument("--db", help="pose database (default: the cached default database)")
    ap.add_argument("--data")
    ap.add_argument("--terms", nargs="+", default=[*TERMS, "arm_starts"],
                    choices=[*TERMS, "arm_starts"])
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--arm-starts", choices=ARM_STARTS, default=DenseParams.arm_starts,
                    help="the arm starts of every setting but the last column's (off)")
    args = ap.parse_args()
    recs = sorted(str(p) for p in Path(args.recordings).glob("*.rec"))
    if not recs:
        raise SystemExit(f"no recordings (*.rec) in {args.recordings}: run bench/benchmark.py")
    data = str(config.data_dir(args.data))
    base = DenseParams(arm_starts=args.arm_starts)
    settings = {"dense": base}
    settings |= {f"no {t}": dataclasses.replace(
        base, weights=dataclasses.replace(DenseWeights(), **{t: 0.0}))
        for t in args.terms if t in TERMS}
    if "arm_starts" in args.terms and args.arm_starts != "off":
        settings["no arm starts"] = dataclasses.replace(base, arm_starts="off")
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        futures = {name: pool.submit(track_all, recs, args.db, data, w)
                   for name, w in settings.items()}
        table = {name: f.result() for name, f in futures.items()}
    names = list(table)
    print("| sequence | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for seq in table["dense"]:
        print(f"| {seq} | " + " | ".join(f"{table[n][seq]:.1f}" for n in names) + " |")
    means = [sum(table[n].values()) / len(table[n]) for n in names]
    print("| **mean** | " + " | ".join(f"{m:.1f}" for m in means) + " |")


if __name__ == "__main__":
    main()
