"""The accuracy benchmark (docs/benchmark.md): hold-out clips -> recordings -> every variant.

Run: .venv/bin/python bench/benchmark.py [--out DIR] [--variants hdb odb ...] [--data DIR]
                                         [--protocol holdout|paper]

Synthesises each sequence once (cached in OUT/recordings, seed fixed), then
runs ``fusepose eval`` for every variant and prints a markdown table of the
mean joint error (mm) per sequence and variant, writing JSON and plots into OUT.

``--set other`` runs eight further clips instead (``OTHER_SEQUENCES``: other
kinds of motion, 10 s each), tracked with a database of every clip but the
benchmark's and these eight, built once into OUT: a check of a choice made
on the ten on motion it was not made on (docs/benchmark.md, "The hidden
pull").  Its default OUT is ``.cache/benchmark-other``.

Two database protocols:
- ``holdout`` (default): the cached database, which holds no frame of any
  benchmark clip (``database.HOLDOUT``);
- ``paper``: as the paper's Sect. 8 composes its database (44,000 poses of
  other people plus 6,000 "recorded along with the evaluation data set …
  similar types of motion, but not part of the evaluation set"): the
  default database plus the frames of the held-out takes that lie more than
  ``MARGIN_S`` outside every benchmark window.  Results go to OUT/paper.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from common import config

# name, clip, BVH start (s), seconds, group.  The group is measured, not guessed:
# "turning" = more than a quarter of the frames have the Hips more than 45° away
# from facing the camera (truth; bench/benchmark.py --groups prints the shares).
SEQUENCES = (
    ("d1_traffic", "cmu_daz/13/13_26.bvh.gz", 0.0, 20.0, "turning"),
    ("d1_drink", "cmu_daz/13/13_09.bvh.gz", 0.0, 9.0, "frontal"),
    ("d2_boxing", "cmu_daz/13/13_18.bvh.gz", 0.0, 20.0, "turning"),
    ("d3_kick", "cmu_daz/10/10_02.bvh.gz", 0.0, 3.0, "frontal"),
    ("d3_sit_stand", "cmu_daz/14/14_31.bvh.gz", 5.8, 11.0, "turning"),
    ("d4_laugh", "cmu_daz/14/14_18.bvh.gz", 8.8, 16.0, "frontal"),
    ("d5_pirouette", "cmu_mb/05/05_02.bvh.gz", 0.0, 9.3, "frontal"),
    ("d6_turns", "cmu_mb/06/06_10.bvh.gz", 3.1, 6.2, "turning"),
    ("d6_sideways", "cmu_mb/06/06_08.bvh.gz", 0.0, 2.8, "frontal"),
    ("d6_circle", "cmu_mb/03/03_03.bvh.gz", 0.0, 20.0, "turning"),
)
# The second set (``--set other``): none of its clips is in the benchmark or in its
# database; groups measured as above.
OTHER_SEQUENCES = (
    ("v_wash", "cmu_daz/14/14_12.bvh.gz", 0.0, 10.0, "frontal"),
    ("v_jacks", "cmu_daz/13/13_31.bvh.gz", 0.0, 10.0, "frontal"),
    ("v_stool_chin", "cmu_daz/14/14_30.bvh.gz", 5.0, 10.0, "turning"),
    ("v_arabesque", "cmu_mb/05/05_04.bvh.gz", 0.0, 10.0, "turning"),
    ("v_dribble", "cmu_mb/06/06_13.bvh.gz", 5.0, 10.0, "turning"),
    ("v_laugh", "cmu_daz/13/13_15.bvh.gz", 0.0, 10.0, "frontal"),
    ("v_reach", "cmu_daz/13/13_10.bvh.gz", 0.0, 10.0, "frontal"),
    ("v_jete", "cmu_mb/05/05_18.bvh.gz", 0.0, 10.0, "frontal"),
)
VARIANTS = ("hdb", "odb", "idb", "depth", "imu", "hdbi", "hdbr", "dense")
SEED = 2013
OTHER_SEED = 7
TURNED_DEG = 45.0
MARGIN_S = 1.0  # paper protocol: frames this close to a benchmark window stay out


def turned_share(rec: Path) -> float:
    """Share of frames whose true Hips heading is more than TURNED_DEG off facing the camera."""
    import numpy as np

    from common.wire.recording import read_messages
    from common.tracker.features import heading_of

    h = np.array([heading_of(m.rotation[0]) for _, _, m in read_messages(rec, "fusepose/truth")])
    off = np.degrees(np.abs(np.angle(np.exp(1j * (h - np.pi)))))
    return float(np.mean(off > TURNED_DEG))


def fusepose(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "services.cli", *args], check=True)


def make_recordings(out: Path, data: str | None, synth_options: tuple[str, ...] = (),
                    sequences=SEQUENCES, seed: int = SEED) -> list[Path]:
    """The sequences' recordings in OUT/recordings, synthesised once (with
    ``synth_options``, e.g. ("--imu-drift", "30"), when given)."""
    recs = []
    for name, clip, start, seconds, _ in sequences:
        rec = out / "recordings" / f"{name}.rec"
        if not rec.exists():
            rec.parent.mkdir(parents=True, exist_ok=True)
            extra = (["--data", data] if data else []) + list(synth_options)
            fusepose("synth", clip, "-o", str(rec), "--seed", str(seed), "--start",
                     str(max(start, 1 / 120)), "--seconds", str(seconds), *extra)
        recs.append(rec)
    return recs


def other_database(out: Path, data: str | None) -> Path:
    """The database of ``--set other``: every clip but the benchmark's and the set's,
    built once into OUT."""
    from common.tracker.database import HOLDOUT, PoseDatabase, clip_files

    path = out / "posedb-other.npz"
    if not path.exists():
        kept = {Path(clip).name[:-len(".bvh.gz")] for _, clip, _, _, _ in OTHER_SEQUENCES}
        names = [n for n in clip_files(config.data_dir(data)) if n not in HOLDOUT and n not in kept]
        print(f"set other: a database of {len(names)} clips (without the benchmark's and "
              f"the set's)")
        PoseDatabase.build(data, clips=names).save(path)
    return path


def outside_windows(db, margin_s: float = MARGIN_S):
    """Mask of the poses of ``db`` (held-out clips) outside every benchmark window ± margin."""
    import numpy as np

    keep = np.ones(len(db), dtype=bool)
    t = db.frame / 120.0  # BVH frames are 120 Hz
    for _, clip, start, seconds, _ in SEQUENCES:
        name = Path(clip).name[:-len(".bvh.gz")]
        if name not in db.clip_names:
            continue
        inside = (db.clip == db.clip_names.index(name)) & \
            (t > start - margin_s) & (t < start + seconds + margin_s)
        keep &= ~inside
    return keep


def paper_database(out: Path, data: str | None) -> Path:
    """The database of the paper protocol (module doc), built once into OUT/paper."""
    from common.tracker.database import HOLDOUT, PoseDatabase

    path = out / "paper" / "posedb-paper.npz"
    if path.exists():
        return path
    base = PoseDatabase.load_or_build(data=data)
    takes = PoseDatabase.build(data, clips=sorted(HOLDOUT))
    extra = takes.subset(outside_windows(takes))
    per_clip = {n: int((extra.clip == i).sum()) for i, n in enumerate(extra.clip_names)}
    print(f"paper protocol: {len(base)} poses + {len(extra)} of the held-out takes outside "
          f"the benchmark windows (±{MARGIN_S:g} s): {per_clip}")
    meta = {**base.meta, "protocol": "paper", "margin_s": MARGIN_S, "takes_outside": per_clip}
    PoseDatabase.concat([base, extra], meta=meta).save(path)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--set", choices=("benchmark", "other"), default="benchmark",
                    help="the ten sequences, or the eight other clips (module doc)")
    ap.add_argument("--out", help="results (default .cache/benchmark, or benchmark-other)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--data")
    ap.add_argument("--protocol", choices=("holdout", "paper"), default="holdout",
                    help="which database the variants track with (module doc)")
    ap.add_argument("--groups", action="store_true", help="print the turned shares and stop")
    ap.add_argument("--depth-noise", type=float, metavar="FACTOR",
                    help="synthesise with the depth noise scaled (give its own --out)")
    ap.add_argument("--imu-drift", type=float, metavar="DEG_PER_MIN",
                    help="synthesise with this IMU heading drift (give its own --out)")
    ap.add_argument("--imu-mount", type=float, metavar="DEG",
                    help="synthesise with the IMUs mounted up to DEG off (give its own --out)")
    ap.add_argument("--body", metavar="PRESET|k=v,...",
                    help="synthesise the actor with this body shape (give its own --out)")
    ap.add_argument("--eval-option", action="append", default=[], metavar="OPT",
                    help="passed on to fusepose eval (repeatable), e.g. --eval-option=--drift-correction")
    args = ap.parse_args()
    other = args.set == "other"
    if other and args.protocol == "paper":
        ap.error("--set other has its own database: no --protocol paper")
    out = Path(args.out or config.cache_dir() / ("benchmark-other" if other else "benchmark"))
    sequences = OTHER_SEQUENCES if other else SEQUENCES
    synth = [(f"--{k.replace('_', '-')}", str(v)) for k, v in
             (("depth_noise", args.depth_noise), ("imu_drift", args.imu_drift),
              ("imu_mount", args.imu_mount), ("body", args.body)) if v is not None]
    recs = make_recordings(out, args.data, tuple(x for pair in synth for x in pair),
                           sequences, OTHER_SEED if other else SEED)
    if args.groups:
        for rec in recs:
            print(f"{rec.stem:<14} {turned_share(rec):.2f} of frames > {TURNED_DEG:.0f}° off frontal")
        return
    extra = (["--data", args.data] if args.data else []) + args.eval_option
    if args.protocol == "paper":
        extra += ["--db", str(paper_database(out, args.data))]
        out = out / "paper"
    if other:
        extra += ["--db", str(other_database(out, args.data))]
    for v in args.variants:
        fusepose("eval", *map(str, recs), "--variant", v, "--json", str(out / f"{v}.json"),
                 "--plots", str(out / "plots"), *extra)
    # Every variant measured so far, so a partial rerun still prints the whole table.
    table = {v: json.loads((out / f"{v}.json").read_text()) for v in VARIANTS
             if (out / f"{v}.json").exists()}
    print_table(table, sequences)


def _error(variant: str, seq: dict) -> float:
    """The imu variant has no root position (no depth): it is scored root-relative."""
    return seq["root_relative_mean_mm"] if variant == "imu" else seq["mean_mm"]


def print_table(table: dict, sequences=SEQUENCES) -> None:
    names = [s[0] for s in sequences]
    groups = {s[0]: s[4] for s in sequences}
    print("| sequence | group | " + " | ".join(table) + " |")
    print("|---|---|" + "---|" * len(table))
    for n in names:
        cells = []
        for v, res in table.items():
            seq = next((s for s in res["sequences"] if s["sequence"] == n), None)
            cells.append(f"{_error(v, seq):.0f}" if seq and seq.get("frames") else "–")
        print(f"| {n} | {groups[n]} | " + " | ".join(cells) + " |")
    for g in ("frontal", "turning"):
        cells = []
        for v, res in table.items():
            vals = [_error(v, s) for s in res["sequences"] if groups[s["sequence"]] == g and s.get("frames")]
            cells.append(f"{sum(vals) / len(vals):.0f}" if vals else "–")
        print(f"| **mean {g}** | | " + " | ".join(cells) + " |")
    means = [sum(_error(v, s) for s in r["sequences"]) / len(r["sequences"]) for v, r in table.items()]
    print("| **mean all** | | " + " | ".join(f"{m:.0f}" for m in means) + " |")
    print("| **frames/s** | | " + " | ".join(f"{r['fps']:.0f}" for r in table.values()) + " |")


if __name__ == "__main__":
    main()
