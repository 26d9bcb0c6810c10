"""Pose prediction: how far ahead a client can extrapolate the tracked poses.

Tracks each recording as ``fusepose eval`` does (its pose messages carry the
joints' velocities), then for each pose k and each horizon Δ compares with the
truth at t_k + Δ (joint positions interpolated linearly between the truth's
frames; at 30 Hz that bends a hand's path by at most a few mm): the pose
extrapolated by ``clients.api.Pose.predict(Δ)`` and, for reference, the pose
held unchanged.  "Added" is the predicted pose's error at Δ minus the tracked
pose's error at its own time (0 ms).  Mean over the evaluation joints and the
frames with ``in_view`` ≥ 0.9 that have a pose the frame before.

Run: .venv/bin/python bench/bench_prediction.py REC... [--variant V]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from clients.api import Pose
from common import config
from common.skeleton import EVAL_INDEX
from common.tracker.database import PoseDatabase
from common.tracker.metrics import IN_VIEW_MIN
from common.tracker.variants import DEFAULT_VARIANT
from common.wire.recording import read_messages
from services.eval import track_recording

HORIZONS_MS = (10, 20, 40)


def truth_at(times: np.ndarray, positions: np.ndarray, t: float) -> np.ndarray | None:
    k = int(np.searchsorted(times, t))
    if k == 0 or k >= len(times):
        return None
    w = (t - times[k - 1]) / (times[k] - times[k - 1])
    return (1 - w) * positions[k - 1] + w * positions[k]


def measure(rec: Path, db: PoseDatabase, variant: str, data: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "poses.rec"
        track_recording(rec, db, variant, data, out)
        poses = [m for _, _, m in read_messages(out, "fusepose/pose")]
    truth = [m for _, _, m in read_messages(rec, "fusepose/truth")]
    times = np.array([m.t for m in truth])
    tpos = np.stack([m.position for m in truth])
    counted = {round(m.t, 6): m.position for m in truth if m.in_view >= IN_VIEW_MIN}
    err = {("now", 0): []}
    for h in HORIZONS_MS:
        err[("held", h)], err[("predicted", h)] = [], []
    for msg in poses:
        now = counted.get(round(msg.t, 6))
        if msg.velocity is None or now is None:
            continue
        later = {h: truth_at(times, tpos, msg.t + h / 1000) for h in HORIZONS_MS}
        if any(v is None for v in later.values()):
            continue
        err[("now", 0)].append(_mean_error(msg.position, now))
        pose = Pose(msg, msg.t)
        for h, tp in later.items():
            err[("held", h)].append(_mean_error(msg.position, tp))
            err[("predicted", h)].append(_mean_error(pose.predict(h / 1000)[0], tp))
    return {"sequence": rec.stem, "frames": len(err[("now", 0)]),
            **{f"{kind}_{h}ms": float(np.mean(v)) * 1000 for (kind, h), v in err.items()}}


def _mean_error(p: np.ndarray, truth: np.ndarray) -> float:
    return float(np.linalg.norm(p[EVAL_INDEX] - truth[EVAL_INDEX], axis=1).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("recordings", nargs="+", type=Path)
    ap.add_argument("--variant", default=DEFAULT_VARIANT)
    ap.add_argument("--data")
    args = ap.parse_args()
    data = config.data_dir(args.data)
    db = PoseDatabase.load_or_build(data=data)
    rows = [measure(rec, db, args.variant, data) for rec in args.recordings]
    head = " | ".join(f"{h} ms held / predicted / added" for h in HORIZONS_MS)
    print(f"| sequence | frames | 0 ms | {head} |")
    print("|---|---|---|" + "---|" * len(HORIZONS_MS))
    for r in rows + [_mean_row(rows)]:
        cells = " | ".join(f"{r[f'held_{h}ms']:.1f} / {r[f'predicted_{h}ms']:.1f} / "
                           f"{r[f'predicted_{h}ms'] - r['now_0ms']:+.1f}" for h in HORIZONS_MS)
        print(f"| {r['sequence']} | {r['frames']} | {r['now_0ms']:.1f} | {cells} |")


def _mean_row(rows: list[dict]) -> dict:
    keys = [k for k in rows[0] if k.endswith("ms")]
    return {"sequence": "**mean**", "frames": sum(r["frames"] for r in rows),
            **{k: float(np.mean([r[k] for r in rows])) for k in keys}}


if __name__ == "__main__":
    main()
