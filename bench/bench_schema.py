"""Encode/decode timings of every message type (prints; asserts nothing).

    python bench/bench_schema.py [--repeat N]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from common.skeleton import JOINTS, PARENTS
from common.wire import schema


def scene_depth(rng: np.random.Generator, width=320, height=240) -> np.ndarray:
    """A Kinect-like scene in metres: back wall, floor, a person-sized blob,
    depth noise growing with distance, a few holes."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    depth = np.full((height, width), 4.0)
    floor = v > 0.55 * height
    depth[floor] = np.minimum(4.0, 1.2 * height / (v[floor] - 0.45 * height))
    person = ((u - 160) / 45) ** 2 + ((v - 120) / 100) ** 2 < 1
    depth[person] = 2.5 - 0.2 * np.sqrt(np.clip(1 - ((u[person] - 160) / 45) ** 2, 0, 1))
    depth += rng.normal(scale=0.0015 * depth ** 2)
    depth[rng.random(depth.shape) < 0.02] = 0.0
    return depth


def per_call_us(fn, repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=500)
    repeat = parser.parse_args().repeat
    rng = np.random.default_rng(0)
    metres = scene_depth(rng)
    q = rng.normal(size=(len(JOINTS), 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pose = schema.PoseMessage("pose", "tracker0", 0, 1.0, 1.01, JOINTS, PARENTS,
                              rng.normal(size=(len(JOINTS), 3)), q, "tracking", "optical",
                              {p: 1.0 for p in schema.BODY_PARTS}, 0.5)
    imu = schema.ImuBundle("body0", 0, 1.0, ("root", "larm", "rarm", "lleg", "rleg", "head"),
                           q[:6], np.ones(6, dtype=bool))
    print(f"median per call over {repeat} calls, microseconds")
    print(f"{'message':<18}{'bytes':>9}{'build':>9}{'encode':>9}{'decode':>9}{'enc+dec':>9}")
    for encoding in schema.DEPTH_ENCODINGS:
        def build():
            return schema.DepthFrame.from_image(metres, sensor="cam0", seq=0, t=1.0, fx=287.5,
                                                fy=287.5, cx=159.5, cy=119.5, encoding=encoding)
        row(f"depth {encoding}", build, repeat)
    row("imu (6)", lambda: imu, repeat)
    row("pose (23 joints)", lambda: pose, repeat)


def row(name: str, build, repeat: int) -> None:
    msg = build()
    payload = schema.encode(msg)
    t_build = per_call_us(build, repeat)
    t_enc = per_call_us(lambda: schema.encode(msg), repeat)
    t_dec = per_call_us(lambda: schema.decode(payload), repeat)
    print(f"{name:<18}{len(payload):>9}{t_build:>9.1f}{t_enc:>9.1f}{t_dec:>9.1f}{t_enc + t_dec:>9.1f}")


if __name__ == "__main__":
    main()
