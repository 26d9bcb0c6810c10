"""Whole-pipeline speed of tracker variants, measured in turns on the same recordings.

Tracks each recording with every variant in turn (sequence by sequence, so a
slow stretch of a shared machine hits the variants alike), for ``--rounds``
rounds, as ``fusepose eval`` does (the tracking session's time per depth
frame, JIT warm-up excluded).  Prints per round and variant the frames/s
over all frames (frames / pipeline seconds) and the mean stage times, then
per variant the median and the best round, and the ratio of their frame
times per round (the figure least moved by the machine's load).

Run it pinned to one core:
``taskset -c 0 .venv/bin/python bench/bench_variant_speed.py --variants hdbi dense``
(default recordings: the benchmark's, ``bench/benchmark.py`` makes them).
``--variants dense/threads=1 dense/threads=2`` compares the dense stage's
starts solved one after another and at once, ``dense/arm_starts=off dense
dense/arm_starts=all`` the stage without its arm starts, screened (the default)
and every one solved (``DenseParams.arm_starts``, ``screen_iter``),
``dense/arm_search=off`` without the cone's arm proposals (``arm_search``); settings
join with commas (``dense/threads=2,arm_starts=off``).
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from common import config
from common.tracker.database import PoseDatabase
from common.tracker.dense import ARM_STARTS, DenseParams
from common.tracker.pipeline import TrackerSettings
from common.tracker.variants import NAMES
from services.eval import track_recording


def configuration(text: str) -> tuple[str, TrackerSettings]:
    """``VARIANT`` or ``VARIANT/KEY=VALUE,...`` (keys ``threads``, a count,
    ``arm_starts``, off, screened or all, ``screen_iter``, a count, and ``arm_search``,
    on or off): a variant and
    the settings it runs with."""
    name, _, rest = text.partition("/")
    if name not in NAMES:
        raise argparse.ArgumentTypeError(f"unknown variant {name!r} (choose from {NAMES})")
    threads, dense = TrackerSettings.threads, DenseParams()
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        if key == "threads" and value.isdigit() and int(value) >= 1:
            threads = int(value)
        elif key == "arm_starts" and value in ARM_STARTS:
            dense = dataclasses.replace(dense, arm_starts=value)
        elif key == "screen_iter" and value.isdigit():
            dense = dataclasses.replace(dense, screen_iter=int(value))
        elif key == "arm_search" and value in ("on", "off"):
            dense = dataclasses.replace(dense, arm_search=value == "on")
        else:
            raise argparse.ArgumentTypeError(
                f"expected VARIANT/threads=N, arm_starts={'|'.join(ARM_STARTS)}, "
                f"screen_iter=N or arm_search=on|off, got {text!r}")
    return name, TrackerSettings(threads=threads, dense=dense)


def one_round(recs, db, variants, data) -> dict:
    """Per configuration (``--variants``' text): (frames, seconds, stage ms summed over
    frames)."""
    out = {v: [0, 0.0, {}] for v in variants}
    for rec in recs:
        for v in variants:
            name, settings = configuration(v)
            o = track_recording(rec, db, name, data, settings=settings)
            n = o["frames_total"]
            acc = out[v]
            acc[0] += n
            acc[1] += n / o["fps"]
            for stage, ms in o["stage_ms"].items():
                acc[2][stage] = acc[2].get(stage, 0.0) + ms * n
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["hdbi", "dense"],
                    help="variants, each VARIANT or VARIANT/KEY=VALUE,... with threads=N (the "
                         "dense stage's threads), arm_starts=off|screened|all, screen_iter=N, "
                         "arm_search=on|off")
    ap.add_argument("--recordings", type=Path,
                    default=config.cache_dir() / "benchmark/recordings")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--data", help="data folder (default: $FUSEPOSE_DATA or ../shared/data)")
    args = ap.parse_args(argv)
    for v in args.variants:
        try:
            configuration(v)
        except argparse.ArgumentTypeError as exc:
            ap.error(str(exc))
    recs = sorted(args.recordings.glob("*.rec"))
    if not recs:
        raise SystemExit(f"no recordings in {args.recordings}: run bench/benchmark.py first")
    data = config.data_dir(args.data)
    db = PoseDatabase.load_or_build(data=data)
    fps = {v: [] for v in args.variants}
    started = time.perf_counter()
    for k in range(args.rounds):
        res = one_round(recs, db, args.variants, data)
        for v, (n, secs, stages) in res.items():
            fps[v].append(n / secs)
            per_stage = " ".join(f"{s} {ms / n:.2f}" for s, ms in stages.items())
            print(f"round {k + 1} {v:16s} {n / secs:6.1f} frames/s  ms: {per_stage}", flush=True)
    print(f"\n{len(recs)} recordings, {args.rounds} rounds, "
          f"{time.perf_counter() - started:.0f} s")
    for v, f in fps.items():
        print(f"{v:16s} frames/s median {np.median(f):6.1f}  best {max(f):6.1f}  "
              f"rounds {' '.join(f'{x:.1f}' for x in f)}")
    base = args.variants[0]
    for v in args.variants[1:]:
        ratio = [fb / fv for fb, fv in zip(fps[base], fps[v])]
        print(f"{v} frame time / {base}'s per round: {' '.join(f'{r:.2f}' for r in ratio)}")


if __name__ == "__main__":
    main()
