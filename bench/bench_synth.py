"""Foundation figures: LBS + render per frame for both meshes, synth frames/s, MB per minute.

Run: .venv/bin/python bench/bench_synth.py [--data DIR]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from common import config
from common.body import BodyModel
from common.camera import kinect_v1
from common.motion import load_motion
from common.render import new_result, render_into
from common.sim.rig import RigSettings, SyntheticRig
from common.sim.synthesis import synthesize

CLIP = "cmu_mb/05/05_02.bvh.gz"


def _ms(samples: list[float]) -> str:
    a = np.asarray(samples) * 1000
    return f"median {np.median(a):6.3f} ms  p95 {np.percentile(a, 95):6.3f} ms"


def skin_and_render(data: Path, frames: int = 300) -> None:
    motion = load_motion(data / "mocap" / CLIP)
    intr = kinect_v1()
    times = motion.times[0] + np.arange(frames) / 30.0
    for mesh in ("render", "tracker"):
        body = BodyModel.load(mesh, data=data)
        rig = SyntheticRig(motion, body, seed=0, bvh_start=float(times[0]),
                           bvh_end=float(times[-1]), t0=0.0, settings=RigSettings())
        roots, locals_ = rig.pose_cam(times)
        out = new_result(intr)
        verts = np.empty_like(body.verts)
        lbs, ren = [], []
        for k in range(-5, frames):  # the first five warm the JIT up
            i = max(k, 0)
            t0 = time.perf_counter()
            rig.body.skin(roots[i], locals_[i], out=verts)
            t1 = time.perf_counter()
            render_into(out, verts, body.tris, intr)
            t2 = time.perf_counter()
            if k >= 0:
                lbs.append(t1 - t0)
                ren.append(t2 - t1)
        print(f"{mesh:8s} mesh {len(body.verts):6d} verts {len(body.tris):6d} tris: "
              f"FK+LBS {_ms(lbs)} | render {_ms(ren)} | "
              f"total median {np.median(np.add(lbs, ren)) * 1000:.3f} ms")


def synth_rate(data: Path, seconds: float = 10.0) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.rec"
        synthesize(data / "mocap" / CLIP, out, data=data, seconds=1.0, show_progress=False)  # JIT
        report = synthesize(data / "mocap" / CLIP, out, data=data, seconds=seconds,
                            show_progress=False)
    print(f"synth: {report.frames} frames in {report.wall_s:.2f} s = {report.fps:.1f} frames/s "
          f"({report.fps / 30.0:.2f}x real time), recording {report.mb_per_minute:.1f} MB per minute "
          f"(depth u16+zlib, imu {report.imu_bundles / report.seconds:.0f} Hz, truth)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data")
    args = ap.parse_args()
    data = config.data_dir(args.data)
    skin_and_render(data)
    synth_rate(data)


if __name__ == "__main__":
    main()
