"""Derive the actor calibration's template proportions and prior from the mocap data.

For every subject in the data folder (its first clip's skeleton) prints the
ratios of :data:`common.tracker.calibration.RATIOS` to the default clip's
skeleton: the height of the T-pose's Head joint above its lowest joint, then
each length ratio's bones (widths across the body only), each divided by the
height ratio so that it says proportion, not size.  Then, over the cmu_mb
subjects (seven people on one rig convention; the cmu_daz subjects share a
single figure whose joints sit elsewhere in the body, see docs/benchmark.md),
the geometric mean of each ratio (the template's proportions) and the standard
deviation of its logarithm (the prior's spread), as the tuples to paste into
``common/tracker/calibration.py``.

Run: python bench/derive_proportions.py [--data DIR]
"""
from __future__ import annotations

import argparse

import numpy as np

from common import config
from common.bvh import load_bvh
from common.motion import motion_from_bvh
from common.skeleton import INDEX, PARENTS, fk_reference
from common.tracker.calibration import SCALED, RATIOS
from common.tracker.factory import default_clip_actor

MIN_SPREAD = 0.03   # seven subjects do not pin a spread below this


def height(offsets: np.ndarray) -> float:
    local = np.zeros((1, len(offsets), 4))
    local[..., 0] = 1.0
    pos = fk_reference(PARENTS, offsets, np.zeros((1, 3)), local)[0][0]
    return float(pos[INDEX["Head"], 1] - pos[:, 1].min())


def ratios(offsets: np.ndarray, base: np.ndarray) -> np.ndarray:
    """RATIOS of ``offsets`` to ``base``: the height, then proportions (girth: 1)."""
    h = height(offsets) / height(base)
    out = [h]
    for name in RATIOS[1:-1]:
        joints, axes = SCALED[name]
        a = sum(np.linalg.norm(offsets[INDEX[j], list(axes)]) for j in joints)
        b = sum(np.linalg.norm(base[INDEX[j], list(axes)]) for j in joints)
        out.append(a / b / h)
    return np.array(out + [1.0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data")
    args = ap.parse_args()
    data = config.data_dir(args.data)
    base = default_clip_actor(data).offsets
    rows = {}
    for subject in sorted(p for p in (data / "mocap").glob("*/*") if p.is_dir()):
        clip = sorted(subject.glob("*.bvh*"))[0]
        rows[f"{subject.parent.name}/{subject.name}"] = ratios(
            motion_from_bvh(load_bvh(clip)).skeleton.offsets, base)
    print("subject       " + " ".join(f"{n[:9]:>9}" for n in RATIOS[:-1]))
    for name, r in rows.items():
        print(f"{name:<13} " + " ".join(f"{x:9.3f}" for x in r[:-1]))
    logs = np.log(np.array([r for name, r in rows.items() if name.startswith("cmu_mb/")]))
    mean, spread = np.exp(logs.mean(axis=0)), np.maximum(logs.std(axis=0), MIN_SPREAD)
    # girth: not in a skeleton; adults of BMI 18-35 span about ±18 % of the average
    # circumference (it grows with √BMI)
    spread[-1] = 0.15
    print("TEMPLATE_RATIOS =", tuple(round(float(x), 3) for x in mean))
    print("PRIOR_SPREAD =", tuple(round(float(x), 3) for x in spread))


if __name__ == "__main__":
    main()
