"""Tracker stage 4: the pose database (paper Sect. 6 and 8), built from the mocap folder.

A database pose is a 42-vector of ``common.skeleton`` parameters normalised
for global position and heading: root x = z = 0, heading (``params[3]``) = 0;
root height and tilt are kept, the height rescaled to the reference
skeleton's leg length.  Because identity local rotations mean the T-pose on
every skeleton (docs/architecture.md), the same parameters pose any actor:
:meth:`PoseDatabase.for_actor` recomputes joint positions and both features
with the actor's bone offsets and body mesh and builds the kd-trees.

Build (docs/database.md): every clip but HOLDOUT, valid frames only,
sampled at ``rate_hz``, projected onto the DOFs with the clip's own actor
skeleton, normalised, and thinned greedily in time order: a pose is dropped
when no coordinate of any joint (on the reference skeleton) differs by more
than ``dedup_m`` (``playground_dedup_m`` for the PLAYGROUND clips) from a
pose of the same clip already kept.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
import zipfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from common import config
from common.body import BodyModel
from common.bvh import BvhError
from common.motion import MotionError, load_motion
from common.progress import Progress
from common.sensors import virtual_sensors
from common.skeleton import JOINTS, N_PARAMS, PARENTS, Skeleton, fk, local_to_params, params_to_local
from common.tracker.features import (BodySurface, inertial_feature, normalised_sensors,
                                     optical_feature)

FORMAT = "fusepose-posedb"
FORMAT_VERSION = 1
DEFAULT_NAME = "posedb.npz"

# Clips kept out of the database for the benchmark (paper's D1-D6), with why.
HOLDOUT: dict[str, str] = {
    "13_26": "frontal everyday arm motion (direct traffic, wave), turns on the spot",
    "13_18": "punching: the only boxing clip",
    "10_02": "kicking: soccer kick with the least travel (1.5 m)",
    "14_31": "squat-like: sit down on a stepstool and stand up (hips down to 0.39 m)",
    "13_09": "arms touching the body: drink soda, hand at the mouth",
    "14_18": "arms touching the body: laugh, hands on belly and face",
    "05_02": "rotating on the spot: dance with pirouettes (370 degrees)",
    "06_10": "turning while walking: dribble with 90-degree left turns",
    "06_08": "sideways walking: sideways dribble",
    "03_03": "circular walking: looping walk (only circular walk in the data)",
}


# Subject 01's playground climbing (14 clips, a third of all frames): hanging and climbing
# poses whose limb directions match everyday ones; thinned harder (docs/database.md).
PLAYGROUND = "01_"


# The fields of PoseDatabase with one row per pose.
PER_POSE = ("params", "positions", "optical", "inertial", "centre_offset", "clip", "frame")

# Poses retargeted per batch in for_actor/build: bounds the transient memory.
FEATURE_CHUNK = 4096


class DatabaseError(RuntimeError):
    """A pose database that cannot be built, read or used."""


@dataclass(frozen=True)
class BuildSettings:
    rate_hz: float = 60.0             # sampling rate of the clips (must divide their 120 Hz)
    dedup_m: float = 0.012            # near-duplicate radius, largest joint coordinate difference
    playground_dedup_m: float = 0.05  # the same for the PLAYGROUND clips (down-weighted)

    def __post_init__(self):
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0 and (120.0 / self.rate_hz).is_integer()):
            raise DatabaseError(f"rate_hz must divide 120 Hz, got {self.rate_hz!r}")
        for name in ("dedup_m", "playground_dedup_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise DatabaseError(f"{name} must be >= 0 metres, got {value!r}")

    def radius(self, clip: str) -> float:
        return self.playground_dedup_m if clip.startswith(PLAYGROUND) else self.dedup_m


def hip_height(skeleton: Skeleton) -> float:
    """Height of the Hips above the lowest joint in the T-pose (the leg length)."""
    offsets = np.asarray(skeleton.offsets, dtype=np.float64)
    y = np.zeros(len(JOINTS))
    for j in range(1, len(JOINTS)):
        y[j] = y[PARENTS[j]] + offsets[j, 1]
    return float(-y.min())


def clip_files(data: Path) -> dict[str, Path]:
    """Every clip of the mocap folder by name (e.g. "13_18"), sorted."""
    files = sorted((data / "mocap").glob("*/*/*.bvh.gz"))
    if not files:
        raise DatabaseError(f"no mocap clips (*/*/*.bvh.gz) under {data / 'mocap'}")
    return dict(sorted((p.name[:-len(".bvh.gz")], p) for p in files))


def default_path() -> Path:
    return config.cache_dir() / DEFAULT_NAME


# ------------------------------------------------------------------ database

@dataclass(frozen=True, eq=False)
class PoseDatabase:
    """Normalised poses on the reference skeleton (the tracker mesh's own)."""

    params: np.ndarray         # (P, 42)
    positions: np.ndarray      # (P, 23, 3) reference skeleton, normalised frame
    optical: np.ndarray        # (P, 15) reference body
    inertial: np.ndarray       # (P, 15)
    centre_offset: np.ndarray  # (P, 3) visible centroid - Hips, normalised frame, reference body
    clip: np.ndarray           # (P,) int32 index into clip_names
    frame: np.ndarray          # (P,) int32 BVH frame (120 Hz) the pose was sampled at
    clip_names: tuple[str, ...]
    reference: Skeleton
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.params)

    # ---------------------------------------------------------- build
    @classmethod
    def build(cls, data_dir: str | os.PathLike | None = None, progress: bool = True,
              clips: list[str] | None = None, settings: BuildSettings = BuildSettings(),
              body: BodyModel | None = None) -> "PoseDatabase":
        """Build from the mocap folder: every clip but HOLDOUT, or exactly ``clips``.

        ``progress`` draws a bar on stderr when it is a terminal.
        """
        began = time.perf_counter()
        data = config.data_dir(data_dir)
        files = clip_files(data)
        names = [n for n in files if n not in HOLDOUT] if clips is None else list(clips)
        unknown = [n for n in names if n not in files]
        if unknown or not names:
            raise DatabaseError(f"unknown clips {unknown}" if unknown else "no clips to build from")
        body = body or BodyModel.load("tracker", data=data)
        reference = body.mesh_skeleton()
        parts, sampled = [], 0
        with Progress(len(names), "posedb", enabled=None if progress else False) as bar:
            for c, name in enumerate(names):
                params, frames = _sample_clip(files[name], settings.rate_hz, hip_height(reference))
                sampled += len(params)
                pos, _ = fk(reference, *params_to_local(params))
                keep = _thin(pos, settings.radius(name))
                parts.append((params[keep], frames[keep], np.full(keep.sum(), c, np.int32)))
                bar.update()
        params, frames, clip = (np.concatenate(a) for a in zip(*parts))
        features = _features(body, reference, params)
        meta = {"settings": asdict(settings), "holdout": sorted(HOLDOUT) if clips is None else None,
                "fingerprint": fingerprint(data, names, settings), "sampled": sampled,
                "build_s": round(time.perf_counter() - began, 3)}
        return cls(params=params, positions=features["positions"], optical=features["optical"],
                   inertial=features["inertial"], centre_offset=features["centre_offset"],
                   clip=clip, frame=frames, clip_names=tuple(names), reference=reference, meta=meta)

    # ---------------------------------------------------------- composing
    def subset(self, keep) -> "PoseDatabase":
        """The poses where ``keep`` (bool (P,)) is true; clip names and meta kept."""
        keep = np.asarray(keep)
        if keep.shape != (len(self),) or keep.dtype != bool:
            raise DatabaseError(f"keep must be a bool mask of {len(self)} poses, got "
                                f"{keep.dtype} {keep.shape}")
        return replace(self, **{k: getattr(self, k)[keep] for k in PER_POSE},
                       meta=dict(self.meta))

    @classmethod
    def concat(cls, parts: list["PoseDatabase"], meta: dict | None = None) -> "PoseDatabase":
        """One database of every pose of ``parts`` (same reference skeleton), in order."""
        if not parts:
            raise DatabaseError("nothing to concatenate")
        ref = parts[0].reference.offsets
        if any(not np.allclose(p.reference.offsets, ref) for p in parts[1:]):
            raise DatabaseError("databases of different reference skeletons cannot be joined")
        index: dict[str, int] = {}  # clip name -> its row in the joined clip_names
        clip = [np.array([index.setdefault(n, len(index)) for n in p.clip_names], np.int32)[p.clip]
                for p in parts]
        joined = {k: np.concatenate([getattr(p, k) for p in parts]) for k in PER_POSE}
        return cls(**{**joined, "clip": np.concatenate(clip)}, clip_names=tuple(index),
                   reference=parts[0].reference,
                   meta=dict(meta if meta is not None else parts[0].meta))

    # ---------------------------------------------------------- files
    def save(self, path: str | os.PathLike) -> Path:
        """Write the ``.npz`` (atomically: a temporary file, then renamed)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.npz")
        np.savez(tmp, format=np.array(FORMAT), version=np.array(FORMAT_VERSION),
                 params=self.params, positions=self.positions, optical=self.optical,
                 inertial=self.inertial, centre_offset=self.centre_offset, clip=self.clip,
                 frame=self.frame, clip_names=np.array(self.clip_names),
                 reference_offsets=np.asarray(self.reference.offsets), meta=np.array(json.dumps(self.meta)))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "PoseDatabase":
        path = Path(path)
        if not path.is_file():
            raise DatabaseError(f"no pose database at {path} (run `fusepose db build`)")
        try:
            with np.load(path, allow_pickle=False) as npz:
                a = {k: npz[k] for k in npz.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise DatabaseError(f"{path} is not a readable pose database ({exc}); "
                                f"rebuild it with `fusepose db build`") from None
        if str(a.get("format", "")) != FORMAT:
            raise DatabaseError(f"{path} is not a pose database (format {a.get('format')!r})")
        version = int(a["version"]) if "version" in a else None
        if version != FORMAT_VERSION:
            raise DatabaseError(f"{path} is pose database version {version}, this code reads "
                                f"version {FORMAT_VERSION}; rebuild it with `fusepose db build`")
        try:
            return cls._from_arrays(a)
        except (KeyError, ValueError, TypeError) as exc:
            raise DatabaseError(f"{path} is a damaged pose database ({exc!r}); rebuild it") from None

    @classmethod
    def _from_arrays(cls, a: dict) -> "PoseDatabase":
        n = len(a["params"])
        shapes = {"params": (n, N_PARAMS), "positions": (n, len(JOINTS), 3), "optical": (n, 15),
                  "inertial": (n, 15), "centre_offset": (n, 3), "clip": (n,), "frame": (n,)}
        for key, shape in shapes.items():
            if a[key].shape != shape:
                raise ValueError(f"{key} has shape {a[key].shape}, expected {shape}")
        names = tuple(str(s) for s in a["clip_names"])
        if n and not (0 <= a["clip"].min() and a["clip"].max() < len(names)):
            raise ValueError("clip indices out of range")
        return cls(params=a["params"], positions=a["positions"], optical=a["optical"],
                   inertial=a["inertial"], centre_offset=a["centre_offset"],
                   clip=a["clip"].astype(np.int32), frame=a["frame"].astype(np.int32),
                   clip_names=names, reference=Skeleton(offsets=a["reference_offsets"].reshape(-1, 3)),
                   meta=json.loads(str(a["meta"])))

    @classmethod
    def load_or_build(cls, path: str | os.PathLike | None = None,
                      data: str | os.PathLike | None = None, progress: bool = True,
                      settings: BuildSettings = BuildSettings()) -> "PoseDatabase":
        """The cached database, rebuilt (and cached) when missing, unreadable, of another
        version or built from other data or settings."""
        path = Path(path) if path is not None else default_path()
        data_path = config.data_dir(data)
        want = fingerprint(data_path, [n for n in clip_files(data_path) if n not in HOLDOUT], settings)
        if path.is_file():
            try:
                db = cls.load(path)
                if db.meta.get("fingerprint") == want:
                    return db
            except DatabaseError:
                pass  # stale cache: rebuild below
        db = cls.build(data_path, progress=progress, settings=settings)
        db.save(path)
        return db

    # ---------------------------------------------------------- actor
    def for_actor(self, skeleton: Skeleton, body: BodyModel) -> "ActorDatabase":
        """The database on one actor: positions, features and kd-trees recomputed with
        ``body`` (the tracker mesh of the caller's data folder)."""
        offsets = np.asarray(getattr(skeleton, "offsets", None), dtype=np.float64)
        if offsets.shape != (len(JOINTS), 3) or not np.isfinite(offsets).all():
            raise DatabaseError(f"actor skeleton needs finite offsets ({len(JOINTS)}, 3), "
                                f"got {offsets.shape}")
        params = self.params.copy()
        params[:, 1] *= hip_height(skeleton) / hip_height(self.reference)
        f = _features(body, skeleton, params)
        return ActorDatabase(skeleton=skeleton, params=params, positions=f["positions"],
                             optical=f["optical"], inertial=f["inertial"], sensors=f["sensors"],
                             centre_offset=f["centre_offset"], optical_tree=cKDTree(f["optical"]),
                             inertial_tree=cKDTree(f["inertial"]), clip=self.clip, frame=self.frame,
                             clip_names=self.clip_names)


@dataclass(frozen=True, eq=False)
class ActorDatabase:
    """A pose database retargeted to one actor, with a kd-tree per feature."""

    skeleton: Skeleton
    params: np.ndarray         # (P, 42) normalised, root height scaled to this actor
    positions: np.ndarray      # (P, 23, 3) this actor, normalised frame
    optical: np.ndarray        # (P, 15)
    inertial: np.ndarray       # (P, 15)
    sensors: np.ndarray        # (P, 5, 4) normalised virtual sensors q̂_b (Eq. 7)
    centre_offset: np.ndarray  # (P, 3) visible centroid - Hips, normalised frame
    optical_tree: cKDTree
    inertial_tree: cKDTree
    clip: np.ndarray
    frame: np.ndarray
    clip_names: tuple[str, ...]
    # kd-trees over some of the inertial feature's columns (a sensor missing), made on
    # first use: columns -> tree
    _partial_trees: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.params)

    def inertial_tree_of(self, columns: tuple[int, ...]) -> cKDTree:
        """The inertial kd-tree over ``columns`` of the feature only (about 30 ms to
        make for 48k poses, once per set of sensors)."""
        tree = self._partial_trees.get(columns)
        if tree is None:
            tree = self._partial_trees[columns] = cKDTree(self.inertial[:, list(columns)])
        return tree

    def source(self, index: int) -> tuple[str, int]:
        """(clip name, BVH frame) a pose came from."""
        return self.clip_names[self.clip[index]], int(self.frame[index])


# ------------------------------------------------------------------ helpers

def fingerprint(data: Path, names: list[str], settings: BuildSettings) -> str:
    """Hash of what a build depends on: format, settings, the clips' names, sizes and mtimes."""
    files = clip_files(data)
    key = [FORMAT, str(FORMAT_VERSION), json.dumps(asdict(settings), sort_keys=True)]
    for name in names:
        st = files[name].stat()
        key.append(f"{name}:{st.st_size}:{st.st_mtime_ns}")
    return hashlib.sha1("|".join(key).encode()).hexdigest()


def _sample_clip(path: Path, rate_hz: float, ref_hip_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalised parameters (F, 42) of a clip sampled at ``rate_hz``, and their BVH frames."""
    try:
        motion = load_motion(path)
    except (BvhError, MotionError) as exc:
        raise DatabaseError(f"cannot read {path}: {exc}") from None
    times = np.arange(motion.times[0], motion.times[-1] + 1e-9, 1.0 / rate_hz)
    root, local = motion.sample(times)
    params = local_to_params(root, local, motion.skeleton)
    params[:, [0, 2, 3]] = 0.0  # root x, z and heading
    params[:, 1] *= ref_hip_height / hip_height(motion.skeleton)
    return params, np.rint(times / motion.frame_time).astype(np.int32)


def _thin(pos: np.ndarray, radius: float) -> np.ndarray:
    """Greedy near-duplicate removal in time order: keep-mask (F,)."""
    n = len(pos)
    keep = np.ones(n, bool)
    if radius <= 0 or n < 2:
        return keep
    pairs = cKDTree(pos.reshape(n, -1)).query_pairs(radius, p=np.inf, output_type="ndarray")
    if len(pairs) == 0:
        return keep
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]  # i < j, grouped by i
    starts = np.searchsorted(pairs[:, 0], np.arange(n + 1))
    for i in range(n):
        if keep[i]:
            keep[pairs[starts[i]:starts[i + 1], 1]] = False
    return keep


def _features(body: BodyModel, skeleton: Skeleton, params: np.ndarray) -> dict[str, np.ndarray]:
    """Positions, virtual sensors and both features of normalised poses on one actor,
    FEATURE_CHUNK poses at a time (the whole database at once would hold ~250 MB of
    transient FK and skinning arrays in a tracker that needs 300 MB in all)."""
    surface = BodySurface.of(body.fit(skeleton))
    parts = [_chunk_features(surface, skeleton, params[i:i + FEATURE_CHUNK])
             for i in range(0, len(params), FEATURE_CHUNK)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _chunk_features(surface: BodySurface, skeleton: Skeleton,
                    params: np.ndarray) -> dict[str, np.ndarray]:
    pos, rot = fk(skeleton, *params_to_local(params))
    readings = virtual_sensors(rot)
    centre = surface.centre(pos, rot)
    return {"positions": pos, "sensors": normalised_sensors(readings),
            "inertial": inertial_feature(readings),
            "optical": optical_feature(surface.tips(pos, rot), centre),
            "centre_offset": centre - pos[:, 0]}
