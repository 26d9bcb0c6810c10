"""The ``fusepose`` console script (DESIGN §7)."""
from __future__ import annotations

import argparse
import importlib
import sys

from common.config import DataError


# Commands with a parser of their own: the module's add_parser(subparsers) and main(args).
COMMAND_MODULES = {
    "demo": "services.demo", "db": "services.db", "eval": "services.eval",
    "gateway": "services.gateway", "router": "services.router", "tracker": "services.tracker",
    "vmc": "clients.vmc",
    "osc": "clients.osc_trackers",
    "ros2": "clients.ros2",
    "view": "clients.viewer.server",
    "record": "clients.recorder",
    "export": "clients.export",
}


def _add_data(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", help="data folder (default: $FUSEPOSE_DATA or ../shared/data)")


def _build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``command`` only that command's module is imported (each
    pulls in its own dependencies, numba and matplotlib among them, which
    would cost every other command seconds of start-up)."""
    parser = argparse.ArgumentParser(prog="fusepose", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("synth", help="BVH clip -> recording with depth, imu and truth")
    p.add_argument("bvh", help="BVH file (absolute, or relative to the data folder's mocap/)")
    p.add_argument("-o", "--output", required=True, help="recording to write")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", type=float, default=None,
                   help="BVH time in s of the first frame (default: first frame after the T-pose)")
    p.add_argument("--seconds", type=float, default=None, help="length (default: whole clip)")
    p.add_argument("--fps", type=float, default=30.0, help="depth frame rate")
    p.add_argument("--preview", metavar="DIR", help="write a few PNG frames into DIR")
    p.add_argument("--body", default="average", metavar="PRESET|k=v,...",
                   help="actor body shape: average (default), slim, heavy, muscular, female, "
                        "male, or MakeHuman macro values gender, age, muscle, weight, "
                        "proportions (0-1; age 0.5-1), e.g. heavy,gender=1")
    p.add_argument("--depth-noise", type=float, default=1.0, metavar="FACTOR",
                   help="scale the depth sensor's disparity noise (default: 1, the Kinect v1 "
                        "model's; 2 doubles it)")
    p.add_argument("--imu-drift", type=float, default=None, metavar="DEG_PER_MIN",
                   help="the IMUs' heading drift: each sensor's rate drawn from a normal of this "
                        "standard deviation (default: 2, the IMU model's)")
    p.add_argument("--imu-mount", type=float, default=None, metavar="DEG",
                   help="each IMU strapped on rotated from its nominal mount by up to DEG "
                        "degrees about a random axis (default: 5, the IMU model's; the drawn "
                        "rotations go into the meta, which the tracker never reads)")
    _add_data(p)

    p = sub.add_parser("info", help="streams, rates, duration and gaps of a recording")
    p.add_argument("recording")

    chosen = [command] if command in COMMAND_MODULES else list(COMMAND_MODULES)
    for name in chosen:
        importlib.import_module(COMMAND_MODULES[name]).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _build_parser(argv[0] if argv else None).parse_args(argv)
    try:
        module = importlib.import_module(
            COMMAND_MODULES.get(args.command, f"services.{args.command}"))
        return module.main(args)
    except (DataError, FileNotFoundError) as exc:
        print(f"fusepose {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fusepose {args.command}: interrupted", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
