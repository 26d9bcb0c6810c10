"""Body shapes: MakeHuman's macro modifiers applied to the base mesh.

A shape is the five macro values gender, age, muscle, weight and proportions
(MakeHuman's own scale, 0-1; 0.5 everywhere is MakeHuman's default human,
which is ``base.obj`` unchanged).  Its mesh is ``base.obj`` plus the corner
targets of ``data/body/targets/macrodetails/``, each weighted by the product
of the per-modifier interpolation weights that ``macro.json`` describes.
See docs/simulation.md ("Body shapes").
"""
from __future__ import annotations

import gzip
import json
import math
from dataclasses import astuple, dataclass, fields
from itertools import product
from pathlib import Path

import numpy as np

from common.config import DataError

__all__ = ["AVERAGE", "MACRO_KEYS", "PRESETS", "TARGET_DIR", "BodyShape", "ShapeError",
           "parse_shape", "read_target", "shape_offsets", "shape_targets", "target_weights"]

TARGET_DIR = "targets/macrodetails"
MACRO_KEYS = ("gender", "age", "muscle", "weight", "proportions")
_BASE_VERTICES = 19158
# The data holds the adult targets only ("young" = MakeHuman age 0.5, 25 years;
# "old" = 1.0, 90 years); younger ages would need the baby and child targets.
_MIN_AGE = 0.5


class ShapeError(ValueError):
    """A body shape that cannot be made (bad --body text or value)."""


@dataclass(frozen=True)
class BodyShape:
    """MakeHuman macro values (0-1; age 0.5-1); the defaults are the average body."""

    gender: float = 0.5       # 0 female, 1 male
    age: float = 0.5          # 0.5 = 25 years, 1 = 90 years
    muscle: float = 0.5
    weight: float = 0.5
    proportions: float = 0.5  # 0 uncommon, 0.5 regular, 1 ideal

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
                raise ShapeError(f"body {f.name}={v!r} is outside 0-1")
            object.__setattr__(self, f.name, float(v))
        if self.age < _MIN_AGE:
            raise ShapeError(f"body age={self.age:g}: only adult ages 0.5 (25 years) to 1 "
                             f"(90 years) have targets in the data")

    @property
    def preset(self) -> str | None:
        """The name of the preset with these values, if any."""
        return next((name for name, s in PRESETS.items() if s == self), None)

    def label(self) -> str:
        return self.preset or ",".join(f"{k}={v:g}" for k, v in zip(MACRO_KEYS, astuple(self)))

    def to_meta(self) -> dict:
        return {"preset": self.preset, **dict(zip(MACRO_KEYS, astuple(self)))}


AVERAGE = BodyShape()
# Values and why: docs/simulation.md ("Body shapes").
PRESETS: dict[str, BodyShape] = {
    "average": AVERAGE,
    "slim": BodyShape(weight=0.0),
    "heavy": BodyShape(muscle=0.25, weight=1.0),
    "muscular": BodyShape(muscle=1.0, weight=0.7),
    # The data's average female and male targets are empty (MakeHuman's gender
    # shape proper is in its race targets, not shipped): gender shows through
    # the other modifiers' corners, so these take the gender's ideal proportions.
    "female": BodyShape(gender=0.0, proportions=1.0),
    "male": BodyShape(gender=1.0, proportions=1.0),
}


def parse_shape(text: str) -> BodyShape:
    """``PRESET``, ``k=v,...`` or ``PRESET,k=v,...`` (keys not given keep the preset's,
    else the average's value)."""
    items = [t.strip() for t in str(text).split(",")]
    if not items[0]:
        raise ShapeError(f"empty body shape (presets: {', '.join(PRESETS)}; or k=v,... with k "
                         f"in {', '.join(MACRO_KEYS)})")
    values = {}
    if "=" not in items[0]:
        name = items.pop(0)
        if name not in PRESETS:
            raise ShapeError(f"unknown body preset {name!r} (presets: {', '.join(PRESETS)})")
        values = dict(zip(MACRO_KEYS, astuple(PRESETS[name])))
    given = set()
    for item in items:
        key, sep, raw = (s.strip() for s in item.partition("="))
        if not sep:
            raise ShapeError(f"body {item!r}: expected k=v (a preset can only come first)")
        if key not in MACRO_KEYS:
            raise ShapeError(f"unknown body key {key!r} (keys: {', '.join(MACRO_KEYS)})")
        if key in given:
            raise ShapeError(f"body key {key!r} given twice")
        try:
            values[key] = float(raw)
        except ValueError:
            raise ShapeError(f"body {key}={raw!r} is not a number") from None
        given.add(key)
    return BodyShape(**values)


# ------------------------------------------------------------ targets

def _read_macro(target_dir: Path) -> dict:
    try:
        with open(target_dir / "macro.json") as fh:
            return json.load(fh)["macrotargets"]
    except (OSError, ValueError, KeyError) as exc:
        raise DataError(f"cannot read {target_dir / 'macro.json'}: {exc}") from exc


def _category_weights(parts: list[dict], value: float) -> dict[str, float]:
    """Weights of a modifier's categories: linear between the two ends of the part holding value.

    A part's nominal ends are where it and its neighbours meet: macro.json
    widens the outer ends to -0.01 / 1.01 and leaves a small gap between parts
    (e.g. 0.49998 / 0.49999), so a part starts at its ``lowest`` rounded to
    4 places (at least 0) and ends where the next one starts (the last at 1).
    """
    starts = [max(0.0, round(p["lowest"], 4)) for p in parts] + [1.0]
    k = max(i for i in range(len(parts)) if starts[i] <= value)
    t = min((value - starts[k]) / (starts[k + 1] - starts[k]), 1.0)
    out = {parts[k]["low"]: 1.0 - t, parts[k]["high"]: t}
    out.pop("", None)  # "" is the modifier's neutral value: no target
    return out


def target_weights(shape: BodyShape, macro: dict) -> dict[str, float]:
    """Target file (relative to the target folder) → weight, for the targets with a weight ≠ 0.

    A phenotype target ``universal-G-A-M-W`` weighs the product of its
    categories' weights; a proportions target ``proportions/G-A-M-W-P`` that
    product times the proportions category's weight (MakeHuman's
    ``genderagemuscleweight`` and ``…proportions`` combinations).
    """
    cats = [_category_weights(macro[k]["parts"], getattr(shape, k)) for k in MACRO_KEYS]
    out = {}
    for combo in product(*(c.items() for c in cats[:4])):
        w = math.prod(v for _, v in combo)
        stem = "-".join(name for name, _ in combo)
        out[f"universal-{stem}.target.gz"] = w
        for prop, v in cats[4].items():
            out[f"proportions/{stem}-{prop}.target.gz"] = w * v
    return {name: w for name, w in out.items() if w != 0.0}


def read_target(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertex indices (n,), offsets (n, 3) in base.obj's decimetres) of one .target.gz file."""
    try:
        with gzip.open(path, "rt") as fh:
            rows = [line for line in fh if line.strip() and not line.startswith("#")]
        table = np.array(" ".join(rows).split(), dtype=np.float64).reshape(-1, 4)
    except (OSError, EOFError, ValueError) as exc:
        raise DataError(f"cannot read body target {path}: {exc}") from exc
    idx = table[:, 0].astype(np.int64)
    if len(idx) and (idx.min() < 0 or idx.max() >= _BASE_VERTICES or (idx != table[:, 0]).any()):
        raise DataError(f"body target {path} has vertex indices outside base.obj's "
                        f"{_BASE_VERTICES}")
    return idx, table[:, 1:]


def shape_targets(body_dir: Path, shape: BodyShape) -> dict[str, float]:
    """The shape's target files (relative to the body folder) and their weights."""
    weights = target_weights(shape, _read_macro(Path(body_dir) / TARGET_DIR))
    return {f"{TARGET_DIR}/{name}": w for name, w in weights.items()}


def shape_offsets(body_dir: Path, shape: BodyShape) -> np.ndarray:
    """Per base.obj vertex the shape's offset (19158, 3), decimetres: the weighted target sum."""
    offsets = np.zeros((_BASE_VERTICES, 3))
    for name, w in shape_targets(body_dir, shape).items():
        idx, delta = read_target(Path(body_dir) / name)
        np.add.at(offsets, idx, w * delta)
    return offsets
