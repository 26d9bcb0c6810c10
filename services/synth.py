"""``fusepose synth``: a BVH clip -> a recording of depth, imu and truth messages."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common import config
from common.body_shape import ShapeError, parse_shape
from common.sensors import SensorModelError
from common.sim.imu_model import ImuParams
from common.sim.synthesis import SynthError, synthesize


def imu_params(drift: float | None, mount: float | None) -> ImuParams:
    """The IMU model with ``--imu-drift`` / ``--imu-mount`` where given."""
    given = {"drift_deg_per_min": drift, "mount_error_deg": mount}
    return ImuParams(**{k: v for k, v in given.items() if v is not None})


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
                            shape=shape, depth_noise=args.depth_noise,
                            imu=imu_params(args.imu_drift, args.imu_mount))
    except (SynthError, SensorModelError) as exc:   # a bad --imu-* value among them
        print(f"fusepose synth: {exc}", file=sys.stderr)
        return 2
    print(report.format())
    return 0
