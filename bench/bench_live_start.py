"""Tracking that starts mid-motion: recordings of the live replay stack, tracked offline.

The live tracker starts wherever the person is in their motion.  This runs the
end-to-end tests' stack (tests/stack.py: router, replay gateways looping 4 s of
the demo's dance, tracker) on loopback, records ``--windows`` stretches of
``--seconds`` with ``fusepose record``, spaced so each starts at another phase
of the loop, and tracks each offline with ``fusepose eval`` for every variant
given, printing the mean joint error per stretch and the phase it starts at
(the frame of the looped recording its first truth pose is).

Run: .venv/bin/python bench/bench_live_start.py [--windows N] [--variants dense hdbi]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from stack import ReplayStack  # noqa: E402  (the tests' stack, reused as it is)

from common.wire import schema  # noqa: E402
from common.wire.recording import RecordingReader  # noqa: E402


def truth_positions(path: Path) -> np.ndarray:
    out = []
    for key, _t, payload in RecordingReader(path):
        try:
            m = schema.decode(payload, key=key)
        except schema.SchemaError:
            continue
        if isinstance(m, schema.PoseMessage) and m.type == "truth":
            out.append(m.position)
    return np.array(out)


def phase(path: Path, loop: np.ndarray) -> int:
    """The frame of the looped recording that the stretch's first truth pose is."""
    first = truth_positions(path)[0]
    return int(np.linalg.norm(loop - first, axis=2).mean(1).argmin())


def mean_error(rec: Path, db: Path, variant: str, out: Path) -> float:
    subprocess.run([sys.executable, "-m", "services.cli", "eval", str(rec), "--db", str(db),
                    "--variant", variant, "--json", str(out)], cwd=ROOT, check=True,
                   capture_output=True, timeout=300)
    return json.loads(out.read_text())["sequences"][0]["mean_mm"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--variants", nargs="+", default=["dense"])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        stack = ReplayStack(tmp).start()
        recs = []
        try:
            for i in range(args.windows):
                rec = tmp / f"stretch{i}.rec"
                subprocess.run([sys.executable, "-m", "services.cli", "record", "-o", str(rec),
                                "--seconds", str(args.seconds), "--name", f"stretch{i}",
                                *stack.net], cwd=ROOT, check=True, capture_output=True,
                               timeout=120)
                recs.append(rec)
                time.sleep(0.37 * (i % 3))   # move the next start to another phase
                print(f"recorded stretch {i + 1}/{args.windows}", file=sys.stderr, flush=True)
        finally:
            stack.stop()
        loop = truth_positions(stack.recording)
        print("| stretch | starts at frame | " + " | ".join(args.variants) + " |")
        print("|---|---|" + "---|" * len(args.variants))
        errors = {v: [] for v in args.variants}
        for i, rec in enumerate(recs):
            row = [mean_error(rec, stack.db, v, tmp / f"{v}{i}.json") for v in args.variants]
            for v, e in zip(args.variants, row):
                errors[v].append(e)
            print(f"| {i} | {phase(rec, loop)} of {len(loop)} | "
                  + " | ".join(f"{e:.1f}" for e in row) + " |", flush=True)
        print("| **mean** | | " + " | ".join(f"**{np.mean(errors[v]):.1f}**"
                                            for v in args.variants) + " |")
        print("| worst | | " + " | ".join(f"{np.max(errors[v]):.1f}" for v in args.variants)
              + " |")


if __name__ == "__main__":
    main()
