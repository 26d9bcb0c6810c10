"""``fusepose synth``: a BVH clip -> a recording of depth, imu and truth messages."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common import config
from common.body_shape import ShapeError, parse_shape
from common.sensors import SensorModelError
from common.sim.synthesis import SynthError, synthesize


def main(args: argparse.Namespace) -> int:
    try:
        shape = parse_shape(args.body)
    except ShapeError as exc:
        print(f"fusepose synth: --body {args.body!r}: {exc}", file=sys.stderr)
        return 2
    data = config.data_dir(args.data)
    try:
        report = synthesize(config.resolve_bvh(args.bvh, data), Path(args.output), data=data,
                            seed=args.seed, start=args.start, seconds=args.seconds,
                            fps=args.fps, preview=Path(args.preview) if args.preview else None,
                            shape=shape, depth_noise=args.depth_noise)
    except (SynthError, SensorModelError) as exc:
        print(f"fusepose synth: {exc}", file=sys.stderr)
        return 2
    print(report.format())
    return 0
