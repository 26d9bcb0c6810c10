"""Where data and caches live, and the argparse type the services share.  Passed explicitly;
nothing here is global state."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
# The embedded default: the clip `fusepose demo` and the synthetic gateways play, and the
# actor the tracker assumes when given none (CMU 05_02, a dance with expressive arms).
DEFAULT_CLIP = "cmu_mb/05/05_02.bvh.gz"


class DataError(RuntimeError):
    """The data folder or a file in it is missing or unusable."""


def data_dir(option: str | os.PathLike | None = None) -> Path:
    """The data folder: ``--data``, else ``FUSEPOSE_DATA``, else ``../shared/data``."""
    chosen = option or os.environ.get("FUSEPOSE_DATA")
    path = Path(chosen) if chosen else PROJECT_ROOT.parent / "shared" / "data"
    if not (path / "mocap").is_dir() or not (path / "body").is_dir():
        raise DataError(
            f"data folder {path} has no mocap/ and body/ (set --data or FUSEPOSE_DATA)")
    return path


def cache_dir(option: str | os.PathLike | None = None) -> Path:
    """A writable, git-ignored folder for derived files (pose database, meshes)."""
    chosen = option or os.environ.get("FUSEPOSE_CACHE")
    path = Path(chosen) if chosen else PROJECT_ROOT / ".cache"
    path.mkdir(parents=True, exist_ok=True)
    return path


def resolve_bvh(name: str, data: Path) -> Path:
    """An existing path, or one relative to the data folder's mocap/ (``.bvh.gz`` optional)."""
    for candidate in (Path(name), data / "mocap" / name, data / "mocap" / (name + ".bvh.gz")):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"no BVH file {name!r} (nor under {data / 'mocap'})")


def positive_int(text: str) -> int:
    """An argparse type: a whole number of at least 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number of at least 1, got {text!r}")
    return value
