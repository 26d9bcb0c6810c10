"""``fusepose export REC --bvh OUT.bvh --csv OUT.csv``: pose messages → BVH / CSV.

Reads the pose (or truth) messages of one source from a recording and writes

* a BVH file: the message's joints (CMU MotionBuilder names) under one ROOT,
  rest skeleton = T-pose with joint frames aligned to the axes (the tracker's
  rest pose, docs/skeleton.md), so the channels are the local rotations
  ``G_parent⁻¹ ∘ G_joint`` and forward kinematics with the rest offsets gives
  back the recorded joint positions;
* a CSV file: one row per pose, positions in metres (and quaternions).

Units and axes: camera space as is (+y up, right-handed, +z away from the
camera), or the BVH world of a synthetic recording (``--frame world``); BVH
lengths in centimetres by default (``--units``).  docs/clients.md has the
full description: rest skeleton, channel order, frame time, gaps, states.
"""
from __future__ import annotations

import argparse
import csv
import sys
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from common import quat
from common.skeleton import JOINTS, Skeleton, fk_reference
from common.wire import schema
from common.wire.recording import RecordingError, RecordingReader

UNITS = {"cm": 100.0, "m": 1.0}   # BVH file units per metre
FRAMES = ("camera", "world")
SKELETONS = ("auto", "actor", "estimate")
# As in the CMU MotionBuilder files: first listed = outermost rotation.
EULER_ORDER = "ZYX"
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
JOINT_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")
END_SITE_SHARE = 0.5            # a leaf's End Site: half its own bone, along it (cosmetic)
SINGLE_POSE_FRAME_TIME = 1 / 30  # one pose has no interval: the tracker's usual rate
NUMBER = "%.6f"                  # 1e-6 file units: a micrometre in metres


class ExportError(ValueError):
    """Nothing (or nothing consistent) to export; the message says why."""


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """The poses of one source in order of ``t`` (camera space unless converted)."""
    kind: str                    # "pose" or "truth"
    source: str
    joints: tuple[str, ...]
    parents: np.ndarray          # (J,) int32, parents first, one root
    t: np.ndarray                # (N,) capture times, increasing
    seq: np.ndarray              # (N,)
    states: tuple[str, ...]
    lookups: tuple[str, ...]
    positions: np.ndarray        # (N, J, 3) metres
    rotations: np.ndarray        # (N, J, 4) global, w x y z
    frame: str = "camera"

    def __len__(self) -> int:
        return self.t.shape[0]


@dataclass(frozen=True, eq=False)
class BvhMotion:
    """What a BVH file holds, in metres and quaternions (``write_bvh`` converts)."""
    joints: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray          # (J, 3) metres, rest T-pose; the root's is zero (channels place it)
    frame_time: float            # seconds
    root_pos: np.ndarray         # (F, 3) metres
    local_rot: np.ndarray        # (F, J, 4)
    pose_index: np.ndarray       # (F,) the pose of the track each frame shows

    @property
    def n_frames(self) -> int:
        return self.root_pos.shape[0]


# ---------------------------------------------------------------- reading

def _is_pose_key(key: str) -> bool:
    # {prefix}/pose/{tracker}, {prefix}/truth/{sensor} (DESIGN §4): skips depth without unpacking it
    parts = key.rsplit("/", 2)
    return len(parts) == 3 and parts[1] in schema.POSE_TYPES


@dataclass
class _Stream:
    """The messages of one (type, source), kept lean: a PoseMessage with its
    joint names costs about three times a row."""
    joints: tuple[str, ...]
    parents: np.ndarray
    rows: list = field(default_factory=list)    # (t, seq, state, lookup, position, rotation)
    changed_at: int | None = None                # seq of the first message with another skeleton

    def add(self, msg: schema.PoseMessage) -> None:
        if msg.joints != self.joints or not np.array_equal(msg.parents, self.parents):
            self.changed_at = msg.seq if self.changed_at is None else self.changed_at
            return
        self.rows.append((msg.t, msg.seq, msg.state, msg.lookup, msg.position, msg.rotation))


def _scan(reader: RecordingReader) -> tuple[dict[tuple[str, str], _Stream], int]:
    """{(type, source): stream} and the count of malformed pose messages."""
    found: dict[tuple[str, str], _Stream] = {}
    malformed = 0
    for key, _t_recv, payload in reader:
        if not _is_pose_key(key):
            continue
        try:
            msg = schema.decode_pose(payload)
        except schema.SchemaError:
            malformed += 1
            continue
        stream = found.get((msg.type, msg.source))
        if stream is None:
            stream = found[(msg.type, msg.source)] = _Stream(msg.joints, msg.parents)
        stream.add(msg)
    return found, malformed


def _pick_source(found: dict, path: Path, kind: str, tracker: str | None) -> tuple[str, _Stream]:
    sources = sorted(src for typ, src in found if typ == kind)
    if not sources:
        if not found:
            raise ExportError(f"{path}: no {kind} messages (nor any pose or truth message)")
        others = ", ".join(f"{typ} from {src}" for typ, src in sorted(found))
        raise ExportError(f"{path}: no {kind} messages (it holds {others}); "
                          f"try --source {'truth' if kind == 'pose' else 'pose'}")
    if tracker is None:
        if len(sources) > 1:
            raise ExportError(f"{path}: {kind} messages from {len(sources)} sources "
                              f"({', '.join(sources)}); choose one with --tracker NAME")
        tracker = sources[0]
    if tracker not in sources:
        raise ExportError(f"{path}: no {kind} messages from {tracker!r} "
                          f"(there are: {', '.join(sources)})")
    stream = found[(kind, tracker)]
    if stream.changed_at is not None:
        raise ExportError(f"{path}: the {kind} messages of {tracker} change their joints or "
                          f"parents (seq {stream.changed_at}); one BVH needs one skeleton")
    roots = int(np.count_nonzero(stream.parents < 0))
    if roots != 1:
        raise ExportError(f"{path}: the skeleton of {tracker} has {roots} roots; "
                          "BVH needs exactly one")
    return tracker, stream


def read_poses(path: str | Path, kind: str = "pose", tracker: str | None = None,
               states: tuple[str, ...] | None = None) -> tuple[PoseTrack, dict, list[str]]:
    """The ``kind`` messages of one source (all states, or those in ``states``)
    sorted by ``t`` (a repeated ``t`` keeps its first message), the
    recording's meta, and notes on what was skipped.

    Raises RecordingError for a file that is not a readable recording and
    ExportError when there is nothing (unambiguous) to export."""
    path = Path(path)
    reader = RecordingReader(path)
    found, malformed = _scan(reader)
    source, stream = _pick_source(found, path, kind, tracker)
    notes = [f"{malformed} malformed pose messages skipped"] if malformed else []
    if reader.truncated:
        notes.append("the file ends inside a record (skipped)")
    rows = stream.rows
    if states is not None:
        rows = [r for r in rows if r[2] in states]
        if not rows:
            have = Counter(r[2] for r in stream.rows)
            raise ExportError(f"{path}: no {kind} messages of {source} in state "
                              f"{', '.join(states)} (there are: "
                              f"{', '.join(f'{s} {n}' for s, n in sorted(have.items()))})")
    rows = sorted(rows, key=lambda r: r[0])
    first = [r for k, r in enumerate(rows) if k == 0 or r[0] > rows[k - 1][0]]
    if len(first) < len(rows):
        notes.append(f"{len(rows) - len(first)} messages with a repeated t skipped")
    t, seq, state, lookup, position, rotation = zip(*first)
    track = PoseTrack(kind=kind, source=source, joints=stream.joints, parents=stream.parents,
                      t=np.array(t), seq=np.array(seq, dtype=np.int64), states=state,
                      lookups=lookup, positions=np.stack(position), rotations=np.stack(rotation))
    return track, reader.meta, notes


# ---------------------------------------------------------------- frames and skeleton

def _root(parents: np.ndarray) -> int:
    return int(np.flatnonzero(parents < 0)[0])


def to_world(track: PoseTrack, meta: dict) -> PoseTrack:
    """The track in the BVH world of a synthetic recording (metres, its ``camera_from_world``)."""
    if "camera_from_world" not in meta:
        raise ExportError("the recording has no camera_from_world in its meta (only "
                          "synthetic recordings have a world frame); use --frame camera")
    m = np.asarray(meta["camera_from_world"], dtype=np.float64)
    if m.shape != (4, 4):
        raise ExportError(f"camera_from_world in the meta is {m.shape}, not 4×4")
    r_inv = m[:3, :3].T      # a rigid placement: the inverse rotation is the transpose
    q_inv = quat.from_matrix(r_inv)
    return replace(track, frame="world",
                   positions=(track.positions - m[:3, 3]) @ r_inv.T,
                   rotations=quat.normalize(quat.mul(q_inv, track.rotations)))


def local_rotations(parents: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """Global rotations (N, J, 4) → local ``G_parent⁻¹ ∘ G_joint`` (the root keeps its global)."""
    local = np.array(rotations, dtype=np.float64)
    has_parent = parents >= 0
    local[:, has_parent] = quat.mul(quat.conj(rotations[:, parents[has_parent]]),
                                    rotations[:, has_parent])
    return local


def estimate_offsets(parents: np.ndarray, positions: np.ndarray,
                     rotations: np.ndarray) -> np.ndarray:
    """Rest bone vectors from poses: per joint the median over frames of
    ``G_parent⁻¹ · (p_joint − p_parent)``; the root's offset is zero."""
    offsets = np.zeros((len(parents), 3))
    for j, p in enumerate(parents):
        if p >= 0:
            bone = quat.rotate(quat.conj(rotations[:, p]), positions[:, j] - positions[:, p])
            offsets[j] = np.median(bone, axis=0)
    return offsets


def rest_offsets(track: PoseTrack, meta: dict, choice: str = "auto") -> tuple[np.ndarray, str]:
    """Rest offsets (J, 3) and which were used: the skeleton the poses were made on
    (:func:`actor_of`) or offsets estimated from the poses.
    ``choice``: "auto" (actor when it fits the track, else estimate), "actor", "estimate"."""
    if choice not in SKELETONS:
        raise ExportError(f"skeleton must be one of {', '.join(SKELETONS)}, got {choice!r}")
    if choice != "estimate":
        actor, whose = actor_of(track, meta)
        offsets, why_not = _actor_offsets(track, actor)
        if offsets is not None:
            return offsets, whose
        if choice == "actor":
            raise ExportError(f"cannot use the actor skeleton: {why_not}")
    return (estimate_offsets(track.parents, track.positions, track.rotations),
            f"estimated from {len(track)} poses")


def actor_of(track: PoseTrack, meta: dict) -> tuple[object, str]:
    """The skeleton (as in a meta) the track's poses were made on, and whose it is:
    a tracker's poses on the skeleton it announced (``meta["trackers"]``, written by
    the recorder and ``fusepose eval --poses-out``), which can differ from the
    gateways' actor; truth, and poses of a tracker the meta does not name, on the
    recording's actor (DESIGN §6)."""
    trackers = meta.get("trackers")
    if track.kind == "pose" and isinstance(trackers, dict):
        entry = trackers.get(track.source)
        if isinstance(entry, dict) and "actor" in entry:
            return entry["actor"], f"the skeleton tracker {track.source} tracked with"
    return meta.get("actor"), "the recording's actor"


def _actor_offsets(track: PoseTrack, actor_meta) -> tuple[np.ndarray | None, str]:
    if actor_meta is None:
        return None, "the recording's meta has no actor"
    if track.joints != JOINTS:
        return None, "the poses do not have the tracker's 23 joints"
    try:
        actor = Skeleton.from_meta(actor_meta)
    except (KeyError, TypeError, ValueError) as exc:
        return None, f"the meta's actor is unusable ({exc})"
    if not np.array_equal(actor.parents, track.parents):
        return None, "the actor's parents differ from the poses'"
    offsets = np.array(actor.offsets, dtype=np.float64)
    offsets[track.parents < 0] = 0.0     # the root's place is its position channels
    return offsets, ""


def fk_error(track: PoseTrack, offsets: np.ndarray) -> np.ndarray:
    """(N, J) distance in metres between FK of the rest skeleton with the poses'
    local rotations and the recorded joint positions."""
    pos, _ = fk_reference(track.parents, offsets, track.positions[:, _root(track.parents)],
                          local_rotations(track.parents, track.rotations))
    return np.linalg.norm(pos - track.positions, axis=-1)


# ---------------------------------------------------------------- BVH

def frame_time_of(t: np.ndarray) -> float:
    """The median interval between consecutive poses."""
    steps = np.diff(t)
    return float(np.median(steps)) if steps.size else SINGLE_POSE_FRAME_TIME


def frame_numbers(t: np.ndarray, frame_time: float) -> np.ndarray:
    """BVH frame of each pose: round((t − t₀) / frame_time), and at least one
    after the previous pose's (so none is lost and the clip keeps real time)."""
    wanted = np.rint((t - t[0]) / frame_time).astype(np.int64)
    k = np.arange(len(t))
    return np.maximum.accumulate(wanted - k) + k     # f_k = max(f_{k-1} + 1, wanted_k)


def poses_to_bvh(track: PoseTrack, offsets: np.ndarray, fill_gaps: bool = True) -> BvhMotion:
    """The BVH motion of a track on the rest ``offsets``: frame time = the median
    pose interval; with ``fill_gaps`` each pose sits at its time's frame and
    the frames up to the next pose repeat it, else one frame per pose."""
    offsets = np.array(offsets, dtype=np.float64)
    if offsets.shape != (len(track.joints), 3):
        raise ExportError(f"offsets must be ({len(track.joints)}, 3), got {offsets.shape}")
    root = _root(track.parents)
    offsets[root] = 0.0          # the root's place is its position channels
    dt = frame_time_of(track.t)
    frames = frame_numbers(track.t, dt) if fill_gaps else np.arange(len(track))
    index = np.searchsorted(frames, np.arange(frames[-1] + 1), side="right") - 1
    local = local_rotations(track.parents, track.rotations)
    return BvhMotion(joints=track.joints, parents=track.parents, offsets=offsets,
                     frame_time=dt, root_pos=track.positions[index, root],
                     local_rot=local[index], pose_index=index)


def _depth_first(parents: np.ndarray) -> list[int]:
    """Joints in the order a BVH hierarchy lists them (children in index order)."""
    children = {j: [c for c in range(len(parents)) if parents[c] == j] for j in range(len(parents))}
    order, stack = [], [_root(parents)]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return order


def _vector(v: np.ndarray) -> str:
    return " ".join(NUMBER % x for x in v)


def _hierarchy(motion: BvhMotion, order: list[int], scale: float) -> list[str]:
    """HIERARCHY lines: joints depth first, the root with position channels, End Sites on leaves."""
    parents = motion.parents
    has_child = np.zeros(len(parents), dtype=bool)
    has_child[parents[parents >= 0]] = True
    depth = np.zeros(len(parents), dtype=np.int64)
    lines = ["HIERARCHY"]
    open_joints: list[int] = []
    for j in order:
        while open_joints and open_joints[-1] != parents[j]:
            lines.append("\t" * depth[open_joints.pop()] + "}")
        root = parents[j] < 0
        depth[j] = 0 if root else depth[parents[j]] + 1
        pad = "\t" * depth[j]
        chans = ROOT_CHANNELS if root else JOINT_CHANNELS
        lines += [f"{pad}{'ROOT' if root else 'JOINT'} {motion.joints[j]}", f"{pad}{{",
                  f"{pad}\tOFFSET {_vector(motion.offsets[j] * scale)}",
                  f"{pad}\tCHANNELS {len(chans)} {' '.join(chans)}"]
        if not has_child[j]:
            end = motion.offsets[j] * END_SITE_SHARE * scale
            lines += [f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {_vector(end)}",
                      f"{pad}\t}}"]
        open_joints.append(j)
    while open_joints:
        lines.append("\t" * depth[open_joints.pop()] + "}")
    return lines


def bvh_text(motion: BvhMotion, units: str = "cm") -> str:
    """The BVH file of ``motion`` with lengths in ``units`` (see UNITS), angles in degrees."""
    if units not in UNITS:
        raise ExportError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    scale = UNITS[units]
    order = _depth_first(motion.parents)
    euler = np.degrees(quat.to_euler(motion.local_rot[:, order], EULER_ORDER))
    values = np.concatenate([motion.root_pos * scale, euler.reshape(motion.n_frames, -1)], axis=1)
    lines = _hierarchy(motion, order, scale)
    lines += ["MOTION", f"Frames: {motion.n_frames}", f"Frame Time: {motion.frame_time:.8f}"]
    lines += [" ".join(NUMBER % x for x in row) for row in values]
    return "\n".join(lines) + "\n"


def write_bvh(path: str | Path, motion: BvhMotion, units: str = "cm") -> None:
    """Write ``motion`` as a BVH file (see :func:`bvh_text`)."""
    text = bvh_text(motion, units)
    Path(path).write_text(text)


# ---------------------------------------------------------------- CSV

def csv_header(joints: tuple[str, ...], quaternions: bool = False) -> list[str]:
    cols = ["t", "seq", "state", "lookup"] + [f"{j}_{a}" for j in joints for a in "xyz"]
    if quaternions:
        cols += [f"{j}_q{a}" for j in joints for a in "wxyz"]
    return cols


def write_csv(path: str | Path, track: PoseTrack, quaternions: bool = False) -> None:
    """One row per pose: t, seq, state, lookup, then ``{joint}_x/_y/_z`` in
    metres (and ``{joint}_qw/_qx/_qy/_qz``, the global rotations)."""
    n = len(track)
    numbers = [track.positions.reshape(n, -1)]
    if quaternions:
        numbers.append(track.rotations.reshape(n, -1))
    numbers = np.concatenate(numbers, axis=1)
    with open(path, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(csv_header(track.joints, quaternions))
        for k in range(n):
            out.writerow([NUMBER % track.t[k], int(track.seq[k]), track.states[k],
                          track.lookups[k], *(NUMBER % x for x in numbers[k])])


# ---------------------------------------------------------------- command line

def _states(text: str) -> tuple[str, ...]:
    states = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in states if s not in schema.STATES]
    if bad or not states:
        raise argparse.ArgumentTypeError(
            f"states are a comma-separated list of {', '.join(schema.STATES)}, got {text!r}")
    return states


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="pose messages of a recording -> BVH (CMU MB joint names) / CSV",
                       description="Pose messages of a recording -> BVH and/or CSV "
                                   "(docs/clients.md, 'Export').")
    p.add_argument("recording", metavar="REC")
    p.add_argument("--bvh", metavar="OUT", help="BVH file to write")
    p.add_argument("--csv", metavar="OUT", help="CSV file to write (one row per pose, metres)")
    p.add_argument("--source", choices=schema.POSE_TYPES, default="pose",
                   help="tracked poses or the ground truth of a synthetic recording (default: pose)")
    p.add_argument("--tracker", metavar="NAME",
                   help="the tracker (for truth: the sensor) when the recording has several")
    p.add_argument("--states", type=_states, metavar="S,...",
                   help=f"only poses in these states ({', '.join(schema.STATES)}; default: all)")
    p.add_argument("--units", choices=tuple(UNITS), default="cm",
                   help="BVH lengths: centimetres (default) or metres")
    p.add_argument("--frame", choices=FRAMES, default="camera",
                   help="camera space (default) or the BVH world of a synthetic recording")
    p.add_argument("--skeleton", choices=SKELETONS, default="auto",
                   help="rest skeleton: the recording's actor, estimated from the poses, "
                        "or auto (actor when present; default)")
    p.add_argument("--no-fill", action="store_true",
                   help="one BVH frame per pose (default: gaps repeat the pose before them)")
    p.add_argument("--quaternions", action="store_true",
                   help="CSV: also the global rotations (w x y z) per joint")


def _write(path: str, what: str, write) -> None:
    try:
        write()
    except OSError as exc:
        raise ExportError(f"{path}: cannot write the {what} ({exc.strerror or exc})") from None


def run(args: argparse.Namespace) -> list[str]:
    """Do the export; the summary lines to print."""
    if not args.bvh and not args.csv:
        raise ExportError("nothing to write: give --bvh OUT and/or --csv OUT")
    track, meta, notes = read_poses(args.recording, args.source, args.tracker, args.states)
    if args.frame == "world":
        track = to_world(track, meta)
    states = ", ".join(f"{s} {n}" for s, n in sorted(Counter(track.states).items()))
    lines = [f"{args.recording}: {len(track)} {track.kind} messages of {track.source} "
             f"({states}) over {track.t[-1] - track.t[0]:.2f} s"]
    lines += [f"  note: {n}" for n in notes]
    if args.bvh:
        offsets, how = rest_offsets(track, meta, args.skeleton)
        motion = poses_to_bvh(track, offsets, fill_gaps=not args.no_fill)
        _write(args.bvh, "BVH", lambda: write_bvh(args.bvh, motion, args.units))
        err = fk_error(track, offsets)
        lines.append(f"{args.bvh}: {motion.n_frames} frames at {1 / motion.frame_time:.2f} Hz "
                     f"({motion.n_frames - len(track)} repeated to fill gaps), {args.units}, "
                     f"{args.frame} axes; rest skeleton: {how}; FK error of the positions "
                     f"max {err.max() * 1000:.1f} mm, mean {err.mean() * 1000:.1f} mm")
    if args.csv:
        _write(args.csv, "CSV", lambda: write_csv(args.csv, track, args.quaternions))
        lines.append(f"{args.csv}: {len(track)} rows, metres, {args.frame} axes")
    return lines


def main(args: argparse.Namespace) -> int:
    try:
        lines = run(args)
    except (ExportError, RecordingError) as exc:
        print(f"fusepose export: {exc}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0
