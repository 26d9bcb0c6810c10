"""Time the Kinect depth sensor model per 320×240 frame (prints figures, asserts nothing)."""
from __future__ import annotations

import math
import time

import numpy as np

from common.camera import kinect_v1
from common.kernels import depth_noise
from common.sim.depth_model import DepthSensorModel, KinectParams


def _person(intr) -> np.ndarray:
    """A rough standing figure: an ellipsoidal torso and legs at about 2.5 m."""
    v, u = np.mgrid[0:intr.height, 0:intr.width].astype(np.float64)
    body = ((u - 160) / 28) ** 2 + ((v - 100) / 55) ** 2 < 1.0
    legs = (np.abs(np.abs(u - 160) - 12) < 8) & (v > 140) & (v < 225)
    depth = np.zeros(u.shape)
    depth[body | legs] = 2.5 - 0.15 * np.sqrt(np.clip(1 - ((u - 160) / 28) ** 2, 0, 1))[body | legs]
    return depth


def _time(fn, repeat: int) -> tuple[float, float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times), 1e3 * float(np.median(times))


def main(repeat: int = 300) -> None:
    intr = kinect_v1()
    model = DepthSensorModel()
    rng = np.random.default_rng(1)
    person = _person(intr)
    model.apply(person, intr, rng)  # JIT / cache load
    p = KinectParams()
    h, w = intr.height, intr.width
    z = depth_noise.nearest_surface(person, model.background(intr), np.empty((h, w)))
    bits = rng.bit_generator.random_raw(z.size).reshape(z.shape)
    a = p.native_disparity_scale(intr)
    native = p.native_width / intr.width
    shadow = np.empty((h, w), dtype=np.uint8)
    shadow_args = (z, intr.fx * p.projector_x, p.edge_jump_px / native, p.shadow_tol_px / native,
                   shadow)
    depth_noise.projector_shadow(*shadow_args)
    lit = np.empty((h, w))
    edge_args = (z, shadow.copy(), bits, intr.fx, intr.fy, intr.cx, intr.cy, a, p.edge_jump_px,
                 p.edge_dropout, p.flying_prob, math.radians(p.grazing_deg), p.grazing_dropout,
                 np.empty((h + 2, w + 2)), lit)
    depth_noise.edge_effects(*edge_args)
    table = depth_noise.normal_table()
    noise = depth_noise.normals_from_bits(bits, table, np.empty((h, w)))
    out = np.empty((h, w))
    stages = {
        "random bits": lambda: rng.bit_generator.random_raw(z.size),
        "nearest_surface": lambda: depth_noise.nearest_surface(person, model.background(intr), out),
        "projector_shadow": lambda: depth_noise.projector_shadow(*shadow_args),
        "edge_effects": lambda: depth_noise.edge_effects(*edge_args),
        "normals_from_bits": lambda: depth_noise.normals_from_bits(bits, table, out),
        "measure_mm": lambda: depth_noise.measure_mm(lit, noise, a, p.disparity_sigma,
                                                     float(p.subpixel), p.min_depth, p.max_depth),
        "apply (whole frame)": lambda: model.apply(person, intr, rng),
    }
    print(f"Kinect v1 model, {intr.width}x{intr.height}, {repeat} runs: min / median ms")
    for name, fn in stages.items():
        best, med = _time(fn, repeat)
        print(f"  {name:22s} {best:6.3f} / {med:6.3f}")


if __name__ == "__main__":
    main()
