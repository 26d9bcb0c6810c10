"""IMUs strapped on at any angle: the mounting estimate against the truth (docs/benchmark.md).

Tracks each sequence twice with ``--actor estimate`` (the calibration a tracker
given no actor runs, which now also estimates the mounts): from the recording
with the default mounts (up to 5° off) and from the same sequence synthesised
with ``--imu-mount DEG`` (same seed, so the same motion, noise and mount
axes).  Prints per sequence the mean joint error of both over the whole clip
and over the frames after the estimate took over, and how far the estimated
mounts are from the true ones (the meta's ``noise.imu_realised.mount_errors``,
which the tracker never reads): the whole rotation, and the bone axis alone
(what the forearms' direction term and the inertial lookup read; a twist
about the bone leaves it).

Run: .venv/bin/python bench/bench_mounting.py --base DIR --mounted DIR [--variant V]
         [--json OUT] [SEQUENCE...]
(DIR: a folder of the benchmark's recordings, e.g. .cache/benchmark-base/recordings
and .cache/bench-mount90/recordings as bench/benchmark.py --imu-mount 90 writes it.)
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from common import config
from common.sensors import BONE_AXIS, IMU_NAMES
from common.tracker.database import PoseDatabase
from common.tracker.mounting import angle_deg, bone_axis_deg
from common.tracker.variants import DEFAULT_VARIANT
from common.wire.recording import RecordingReader
from services.eval import track_recording

from bench_calibration import measure_all   # bench/ is this script's folder


def _after(result: dict) -> float | None:
    """Mean joint error (mm) over the counted frames after the estimate took over."""
    switched = result["calibration"].get("switched_t")
    seq = result["_errors"]
    keep = seq.counted & (seq.t > switched) if switched is not None else None
    return float(seq.camera[keep].mean() * 1000) if keep is not None and keep.any() else None


def _mount_errors(result: dict, rec: Path) -> dict | None:
    est = (result["calibration"].get("estimate") or {}).get("mounts")
    if est is None:
        return None
    truth = np.array(RecordingReader(rec).meta["noise"]["imu_realised"]["mount_errors"])
    est = np.array(est)
    return {"truth_deg": angle_deg(truth, [1.0, 0, 0, 0]).round(1).tolist(),
            "full_deg": angle_deg(est, truth).round(1).tolist(),
            "axis_deg": bone_axis_deg(est, truth, BONE_AXIS).round(1).tolist()}


def measure(name: str, base: Path, mounted: Path, db, variant: str, data: Path) -> dict:
    row = {"sequence": name}
    for label, rec in (("base", base), ("mounted", mounted)):
        r = track_recording(rec, db, variant, data, actor="estimate")
        row[label] = {"mean_mm": r["mean_mm"], "after_mm": _after(r),
                      "calibration": r["calibration"]["state"],
                      "mounts": _mount_errors(r, rec)}
    return row


def print_table(rows: list[dict]) -> None:
    def f(x):
        return "–" if x is None else f"{x:.0f}"

    print("| sequence | default mounts | mounted | ratio | after: default | mounted | "
          "mount error, whole (" + ", ".join(IMU_NAMES) + ") | bone axis |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        b, m = r["base"], r["mounted"]
        err = m["mounts"]
        cells = ("–", "–") if err is None else (
            ", ".join(f"{x:.0f}" for x in err["full_deg"]),
            ", ".join(f"{x:.0f}" for x in err["axis_deg"]))
        print(f"| {r['sequence']} | {f(b['mean_mm'])} | {f(m['mean_mm'])} | "
              f"{m['mean_mm'] / b['mean_mm']:.2f} | {f(b['after_mm'])} | {f(m['after_mm'])} | "
              f"{cells[0]} | {cells[1]} |")
    whole = [np.mean([r[k]["mean_mm"] for r in rows]) for k in ("base", "mounted")]
    print(f"whole clips, {len(rows)} sequences: {whole[0]:.1f} -> {whole[1]:.1f} mm "
          f"({whole[1] / whole[0]:.2f}x)")
    done = [r for r in rows if r["base"]["after_mm"] and r["mounted"]["after_mm"]]
    if done:
        after = [np.mean([r[k]["after_mm"] for r in done]) for k in ("base", "mounted")]
        print(f"after the switch, {len(done)} sequences: {after[0]:.1f} -> {after[1]:.1f} mm "
              f"({after[1] / after[0]:.2f}x)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("sequences", nargs="*", help="recording names (default: all in --base)")
    ap.add_argument("--base", type=Path, required=True)
    ap.add_argument("--mounted", type=Path, required=True)
    ap.add_argument("--variant", default=DEFAULT_VARIANT)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--data")
    args = ap.parse_args()
    data = config.data_dir(args.data)
    db = PoseDatabase.load_or_build(data=data)
    names = args.sequences or sorted(p.stem for p in args.base.glob("*.rec"))
    rows = measure_all([lambda n=n: measure(n, args.base / f"{n}.rec", args.mounted / f"{n}.rec",
                                            db, args.variant, data) for n in names], args.json)
    print_table(rows)


if __name__ == "__main__":
    main()
