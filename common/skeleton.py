"""The tracker's kinematic skeleton: CMU MotionBuilder joint names (DESIGN §3).

Rest pose convention: with every local rotation the identity the skeleton
stands in a T-pose facing +Z with +Y up (the BVH world axes), arms along ±X.
``offsets[j]`` is joint j's position relative to its parent in that T-pose,
in metres.  Global rotation of joint j = global(parent) ∘ local(j); joint
position = position(parent) + global(parent)[offsets[j]].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import quat

JOINTS: tuple[str, ...] = (
    "Hips", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
)
_PARENT_NAMES = {
    "Hips": None, "LowerBack": "Hips", "Spine": "LowerBack", "Spine1": "Spine",
    "Neck": "Spine1", "Neck1": "Neck", "Head": "Neck1",
    "LeftShoulder": "Spine1", "LeftArm": "LeftShoulder", "LeftForeArm": "LeftArm",
    "LeftHand": "LeftForeArm",
    "RightShoulder": "Spine1", "RightArm": "RightShoulder", "RightForeArm": "RightArm",
    "RightHand": "RightForeArm",
    "LeftUpLeg": "Hips", "LeftLeg": "LeftUpLeg", "LeftFoot": "LeftLeg", "LeftToeBase": "LeftFoot",
    "RightUpLeg": "Hips", "RightLeg": "RightUpLeg", "RightFoot": "RightLeg",
    "RightToeBase": "RightFoot",
}
PARENTS: np.ndarray = np.array(
    [-1 if _PARENT_NAMES[n] is None else JOINTS.index(_PARENT_NAMES[n]) for n in JOINTS],
    dtype=np.int32,
)
INDEX = {name: i for i, name in enumerate(JOINTS)}

# Body parts (the visibility keys of DESIGN §5): each limb is its first joint and
# every joint below it; the other joints are "body".
LIMB_ROOTS: dict[str, str] = {"LeftArm": "larm", "RightArm": "rarm",
                              "LeftUpLeg": "lleg", "RightUpLeg": "rleg"}


def joint_parts(joints, parents) -> tuple[str, ...]:
    """The body part of every joint of a tree whose parents precede their children."""
    parts: list[str] = []
    for name, parent in zip(joints, parents):
        parts.append(LIMB_ROOTS.get(name) or (parts[parent] if parent >= 0 else "body"))
    return tuple(parts)


JOINT_PARTS: tuple[str, ...] = joint_parts(JOINTS, PARENTS)

EVAL_JOINTS: tuple[str, ...] = (
    "Hips", "Spine", "Spine1", "Head", "LeftArm", "RightArm", "LeftForeArm",
    "RightForeArm", "LeftHand", "RightHand", "LeftUpLeg", "RightUpLeg",
    "LeftLeg", "RightLeg", "LeftFoot", "RightFoot",
)
EVAL_INDEX = np.array([INDEX[n] for n in EVAL_JOINTS], dtype=np.int32)


@dataclass(frozen=True)
class Skeleton:
    """An actor's skeleton: the fixed topology above with its own bone offsets."""

    offsets: np.ndarray  # (J, 3) metres, T-pose, relative to parent

    @property
    def names(self) -> tuple[str, ...]:
        return JOINTS

    @property
    def parents(self) -> np.ndarray:
        return PARENTS

    def to_meta(self) -> dict:
        return {"joints": list(self.names), "parents": [int(p) for p in self.parents],
                "offsets": np.asarray(self.offsets, float).round(6).tolist()}

    @classmethod
    def from_meta(cls, meta: dict) -> "Skeleton":
        names = tuple(meta["joints"])
        if names != JOINTS:
            raise ValueError(f"actor skeleton has joints {names}, expected {JOINTS}")
        offsets = np.asarray(meta["offsets"], dtype=np.float64).reshape(len(JOINTS), 3)
        return cls(offsets=offsets)


def fk_reference(parents: np.ndarray, offsets: np.ndarray, root_pos: np.ndarray,
                 local_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plain numpy forward kinematics, the slow reference for the numba kernel.

    root_pos (N, 3), local_rot (N, J, 4) -> positions (N, J, 3), global rotations (N, J, 4).
    Parents must precede children.
    """
    n, j = local_rot.shape[:2]
    pos = np.zeros((n, j, 3))
    rot = np.zeros((n, j, 4))
    for k in range(j):
        p = parents[k]
        if p < 0:
            rot[:, k] = local_rot[:, k]
            pos[:, k] = root_pos + offsets[k]
        else:
            rot[:, k] = quat.mul(rot[:, p], local_rot[:, k])
            pos[:, k] = pos[:, p] + quat.rotate(rot[:, p], offsets[k])
    return pos, rot


def fk(skeleton: Skeleton, root_pos: np.ndarray, local_rot: np.ndarray
       ) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics with the numba kernel.

    root_pos (N, 3) or (3,), local_rot (N, J, 4) or (J, 4) -> positions (…, J, 3),
    global rotations (…, J, 4); a single pose in gives a single pose out.
    """
    from common.kernels.fk import fk_batch  # numba import deferred: the tables above stay light

    root_pos = np.asarray(root_pos, dtype=np.float64)
    local_rot = np.asarray(local_rot, dtype=np.float64)
    single = local_rot.ndim == 2
    nj = len(JOINTS)
    if single:
        root_pos, local_rot = root_pos[None], local_rot[None]
    if local_rot.ndim != 3 or local_rot.shape[1:] != (nj, 4):
        raise ValueError(f"local_rot must be (N, {nj}, 4) or ({nj}, 4), got {local_rot.shape}")
    if root_pos.shape != (local_rot.shape[0], 3):
        raise ValueError(f"root_pos must be ({local_rot.shape[0]}, 3), got {root_pos.shape}")
    offsets = np.ascontiguousarray(skeleton.offsets, dtype=np.float64)
    if offsets.shape != (nj, 3):
        raise ValueError(f"skeleton offsets must be ({nj}, 3), got {offsets.shape}")
    n = local_rot.shape[0]
    pos = np.empty((n, nj, 3))
    rot = np.empty((n, nj, 4))
    fk_batch(PARENTS, offsets, np.ascontiguousarray(root_pos),
             np.ascontiguousarray(local_rot), pos, rot)
    return (pos[0], rot[0]) if single else (pos, rot)


# ---------------------------------------------------------------- degrees of freedom
#
# 42 parameters (docs/architecture.md): root translation 3 + rotation 3 and the
# joint rotations below.  Each parameter is one elementary rotation about a fixed
# axis of the joint's rest frame (world-aligned in the T-pose); a joint's local
# rotation is the product of its rotations, outermost first.  Joints not listed
# keep the identity.
#
# Letters: cardinal axes.  Three letters: the Euler order whose middle angle stays
# farthest from ±90° on the mocap data (smallest 99.9th percentile of |middle|,
# bench/derive_limits.py).  Two letters: the dropped third axis (X for the collar
# bones, Z for the feet) is roughly the bone's own axis, so projecting keeps the
# bone direction.  A vector: a hinge axis, the dominant rotation axis of that
# joint on the mocap data (exact CMU hinges; docs/skeleton.md).
ROTATION_DOFS: dict[str, str | tuple[float, float, float]] = {
    "Hips": "YZX", "LowerBack": "XZY", "Spine1": "ZYX", "Neck": "ZYX", "Head": "ZYX",
    "LeftShoulder": "ZY", "RightShoulder": "ZY",
    "LeftArm": "YXZ", "RightArm": "YXZ",
    "LeftForeArm": (-0.12053, -0.85760, 0.50000), "RightForeArm": (-0.12053, 0.85760, -0.50000),
    "LeftUpLeg": "XYZ", "RightUpLeg": "XYZ",
    "LeftLeg": (0.99985, -0.01745, 0.0), "RightLeg": (0.99985, 0.01745, 0.0),
    "LeftFoot": "YX", "RightFoot": "YX",
}
_AXIS = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


@dataclass(frozen=True)
class Dof:
    """One parameter: a translation along or a rotation about ``axis`` of ``joint``."""

    joint: int
    axis: tuple[float, float, float]
    name: str
    translation: bool = False


def _build_dofs() -> tuple[Dof, ...]:
    dofs = [Dof(0, _AXIS[a], f"Hips.t{a.lower()}", True) for a in "XYZ"]
    for name in JOINTS:
        spec = ROTATION_DOFS.get(name)
        if isinstance(spec, str):
            dofs += [Dof(INDEX[name], _AXIS[a], f"{name}.r{a.lower()}") for a in spec]
        elif spec is not None:
            axis = tuple(float(c) for c in np.asarray(spec) / np.linalg.norm(spec))
            dofs.append(Dof(INDEX[name], axis, f"{name}.hinge"))
    return tuple(dofs)


DOFS: tuple[Dof, ...] = _build_dofs()
N_PARAMS = len(DOFS)
DOF_NAMES: tuple[str, ...] = tuple(d.name for d in DOFS)
DOF_JOINT = np.array([d.joint for d in DOFS], dtype=np.int32)
DOF_AXIS = np.array([d.axis for d in DOFS], dtype=np.float64)
DOF_TRANSLATION = np.array([d.translation for d in DOFS], dtype=bool)
# Per joint with rotational DOFs: (joint, parameter columns outermost first).
JOINT_PARAMS: tuple[tuple[int, np.ndarray], ...] = tuple(
    (j, np.flatnonzero((DOF_JOINT == j) & ~DOF_TRANSLATION))
    for j in range(len(JOINTS)) if np.any((DOF_JOINT == j) & ~DOF_TRANSLATION))
_COLUMNS = dict(JOINT_PARAMS)

# Parameter limits: 0.1/99.9 percentiles of the mocap data projected onto the DOFs,
# widened by 10 % of the range plus 5 degrees (bench/derive_limits.py writes this
# table).  Root translation is free; the root heading (Hips.ry) covers the circle.
_LIMITS_DEG = {
    "Hips.ry": (-180.0, 180.0),
    "Hips.rz": (-50.6, 53.1),
    "Hips.rx": (-104.3, 73.5),
    "LowerBack.rx": (-52.2, 85.0),
    "LowerBack.rz": (-37.3, 35.3),
    "LowerBack.ry": (-43.4, 36.7),
    "Spine1.rz": (-41.3, 39.1),
    "Spine1.ry": (-37.7, 38.4),
    "Spine1.rx": (-44.2, 30.5),
    "Neck.rz": (-57.6, 44.9),
    "Neck.ry": (-35.6, 34.0),
    "Neck.rx": (-47.3, 58.7),
    "Head.rz": (-55.4, 96.7),
    "Head.ry": (-59.2, 59.4),
    "Head.rx": (-86.0, 45.3),
    "LeftShoulder.rz": (-5.0, 5.0),
    "LeftShoulder.ry": (-5.0, 5.0),
    "LeftArm.ry": (-180.0, 180.0),
    "LeftArm.rx": (-90.0, 80.4),
    "LeftArm.rz": (-174.4, 121.7),
    "LeftForeArm.hinge": (-26.5, 166.4),
    "RightShoulder.rz": (-5.0, 5.0),
    "RightShoulder.ry": (-5.0, 5.0),
    "RightArm.ry": (-180.0, 180.0),
    "RightArm.rx": (-90.0, 79.4),
    "RightArm.rz": (-180.0, 180.0),
    "RightForeArm.hinge": (-18.7, 163.2),
    "LeftUpLeg.rx": (-127.7, 51.0),
    "LeftUpLeg.ry": (-55.3, 45.7),
    "LeftUpLeg.rz": (-35.5, 82.2),
    "LeftLeg.hinge": (-19.4, 163.5),
    "LeftFoot.ry": (-61.3, 70.1),
    "LeftFoot.rx": (-90.0, 70.1),
    "RightUpLeg.rx": (-177.5, 54.6),
    "RightUpLeg.ry": (-56.4, 66.4),
    "RightUpLeg.rz": (-120.8, 39.7),
    "RightLeg.hinge": (-19.5, 164.4),
    "RightFoot.ry": (-66.6, 49.1),
    "RightFoot.rx": (-90.0, 87.1),
}
LIMITS = np.array([(-np.inf, np.inf) if d.translation else np.radians(_LIMITS_DEG[d.name])
                   for d in DOFS])


def _only_child(j: int) -> int | None:
    kids = np.flatnonzero(PARENTS == j)
    return int(kids[0]) if kids.size == 1 else None


def _chains() -> tuple[dict, dict, dict]:
    """Joint chains the actor-aware projection solves for joint positions.

    bridged: j -> (c, k), j has DOFs, its only child c none, c's only child k has
    (LowerBack -> Spine -> Spine1, Neck -> Neck1 -> Head).
    limbs: a -> (j, h), a has 3 DOFs, its only child j is a hinge with only child h
    (upper arm -> elbow -> hand, thigh -> knee -> foot).
    hinge_child: hinge -> its only child.
    """
    bridged, limbs, hinge_child = {}, {}, {}
    for j, cols in JOINT_PARAMS:
        c = _only_child(j)
        if c is None:
            continue
        k = _only_child(c)
        if c not in _COLUMNS and k is not None and k in _COLUMNS:
            bridged[j] = (c, k)
        if cols.size == 1:
            hinge_child[j] = c
        elif cols.size == 3 and c in _COLUMNS and _COLUMNS[c].size == 1 and k is not None:
            limbs[j] = (c, k)
    return bridged, limbs, hinge_child


_BRIDGED, _LIMBS, _HINGE_CHILD = _chains()
# Elbows and knees bend backwards by a few degrees at most (clean CMU data: -3°).
_HYPEREXTENSION = np.radians(10.0)


def params_to_local(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parameters (N, P) -> root position (N, 3), local rotations (N, J, 4)."""
    params = np.asarray(params, dtype=np.float64)
    if params.ndim != 2 or params.shape[1] != N_PARAMS:
        raise ValueError(f"params must be (N, {N_PARAMS}), got {params.shape}")
    local = np.tile(quat.IDENTITY, (params.shape[0], len(JOINTS), 1))
    for j, cols in JOINT_PARAMS:
        local[:, j] = _joint_rotation(cols, params[:, cols])
    return params[:, DOF_TRANSLATION].copy(), local


def local_to_params(root_pos: np.ndarray, local_rot: np.ndarray,
                    skeleton: Skeleton | None = None) -> np.ndarray:
    """Project a pose (N, 3), (N, J, 4) onto the DOFs -> parameters (N, P).

    Joints are projected parents first, each relative to its already projected
    parent, so a joint with DOFs keeps its own global orientation as far as its
    DOFs allow and absorbs what a 0-DOF joint above it lost (Spine1 takes over
    the rotation of Spine).  Per joint: Euler angles for 3-axis joints; for
    2-axis joints the Euler angles of the order completed by the dropped axis,
    without the last; the twist about the axis for hinges.  0-DOF joints get
    the identity.

    With the actor's ``skeleton`` the projection keeps joint positions instead
    where the DOFs allow: a joint before a 0-DOF joint (LowerBack, Neck) is
    turned by the shortest arc that points the bridged bones at the next joint
    (Spine1, Head); an upper arm or thigh with its hinge is solved as a two-bone
    chain that puts elbow and hand (knee and foot) in place, bending forwards.
    """
    root_pos = np.asarray(root_pos, dtype=np.float64)
    local_rot = np.asarray(local_rot, dtype=np.float64)
    if local_rot.ndim != 3 or local_rot.shape[1:] != (len(JOINTS), 4) \
            or root_pos.shape != (local_rot.shape[0], 3):
        raise ValueError(f"need root_pos (N, 3) and local_rot (N, {len(JOINTS)}, 4), "
                         f"got {root_pos.shape} and {local_rot.shape}")
    offsets = None if skeleton is None else np.asarray(skeleton.offsets, dtype=np.float64)
    n = local_rot.shape[0]
    params = np.zeros((n, N_PARAMS))
    params[:, DOF_TRANSLATION] = root_pos
    target = np.empty((n, len(JOINTS), 4))      # global rotations of the given pose
    fitted = np.empty((n, len(JOINTS), 4))      # global rotations of the projected pose
    for j, p in enumerate(PARENTS):
        q = quat.normalize(local_rot[:, j])
        target[:, j] = q if p < 0 else quat.mul(target[:, p], q)
        parent = quat.IDENTITY if p < 0 else fitted[:, p]
        if j not in _COLUMNS:
            fitted[:, j] = parent
            continue
        goal = target[:, j]
        if offsets is not None and j in _BRIDGED:
            goal = _aim_bridge(offsets, local_rot, goal, *_BRIDGED[j])
        if offsets is not None and j in _LIMBS:
            goal = _two_bone_goal(offsets, local_rot, goal, j, *_LIMBS[j])
        rel = quat.canonical(quat.normalize(quat.mul(quat.conj(parent), goal)))
        cols = _COLUMNS[j]
        if offsets is not None and j in _HINGE_CHILD:
            params[:, cols[0]] = _aim_hinge(offsets[_HINGE_CHILD[j]], DOF_AXIS[cols[0]], rel)
        else:
            params[:, cols] = _project_joint(j, rel)
        fitted[:, j] = quat.mul(parent, _joint_rotation(cols, params[:, cols]))
    return params


def joint_angles(j: int, q: np.ndarray) -> np.ndarray:
    """Angles (k,) of joint j's k DOFs for one local rotation q (4,)."""
    return _project_joint(j, quat.canonical(np.asarray(q, dtype=np.float64)[None]))[0]


def _project_joint(j: int, q: np.ndarray) -> np.ndarray:
    """Angles (N, k) of joint j's k DOFs for its local rotations q (N, 4), w >= 0."""
    spec = ROTATION_DOFS[JOINTS[j]]
    if isinstance(spec, str):
        order = spec + "".join(a for a in "XYZ" if a not in spec)
        return quat.to_euler(q, order)[:, :len(spec)]
    return _twist_angle(q, DOF_AXIS[_COLUMNS[j][0]])[:, None]


def _twist_angle(q: np.ndarray, axis: np.ndarray) -> np.ndarray:
    # w >= 0, so the angle lands in [-π, π].
    return 2.0 * np.arctan2(q[:, 1:] @ axis, q[:, 0])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _aim_bridge(offsets: np.ndarray, local_rot: np.ndarray, goal: np.ndarray,
                c: int, k: int) -> np.ndarray:
    """Global rotation ``goal`` of j turned so its bones to k (c at rest) point at k."""
    a = _unit(quat.rotate(goal, offsets[c] + offsets[k]))
    b = _unit(quat.rotate(goal, offsets[c] + quat.rotate(local_rot[:, c], offsets[k])))
    # Shortest arc a -> b; a 0-DOF joint never folds its bone back by 180°.
    arc = quat.normalize(np.concatenate([1.0 + np.sum(a * b, -1, keepdims=True),
                                         np.cross(a, b)], axis=-1))
    return quat.mul(arc, goal)


def _aim_hinge(rest: np.ndarray, axis: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hinge angle (N,) that puts the child bone ``rest`` nearest to where q puts it.

    Unlike the twist it ignores the roll about the bone itself (Daz forearms carry
    the forearm's roll), so the child joint stays in place.
    """
    moved = quat.rotate(q, rest)
    a = rest - (rest @ axis) * axis
    b = moved - (moved @ axis)[:, None] * axis
    aim = np.arctan2(np.cross(a, b) @ axis, b @ a)
    # A bone (nearly) along the hinge axis has no aim; the twist decides there.
    degenerate = np.linalg.norm(b, axis=-1) < 1e-6 * (np.linalg.norm(rest) + 1e-12)
    return np.where(degenerate | (np.linalg.norm(a) < 1e-9), _twist_angle(q, axis), aim)


def _two_bone_goal(offsets: np.ndarray, local_rot: np.ndarray, goal: np.ndarray,
                   a: int, j: int, h: int) -> np.ndarray:
    """Global rotation of a (upper arm, thigh) that, with the hinge j bent by the
    right angle, puts j and h where the pose ``goal``/``local_rot`` has them."""
    upper, lower = offsets[j], offsets[h]
    axis = DOF_AXIS[_COLUMNS[j][0]]
    d1 = quat.rotate(goal, upper)                                # a -> j, world
    d2 = quat.rotate(goal, quat.rotate(local_rot[:, j], lower))  # j -> h, world
    # upper · R_axis(θ) lower = c0 + r cos(θ - θ0) must equal d1 · d2.
    along = (lower @ axis) * axis
    perp = lower - along
    c0, cx, cy = upper @ along, upper @ perp, upper @ np.cross(axis, perp)
    r = np.hypot(cx, cy)
    if r < 1e-9:        # lower bone along the hinge axis: the bend moves nothing
        return goal
    half = np.arccos(np.clip((np.sum(d1 * d2, -1) - c0) / r, -1.0, 1.0))
    theta0 = np.arctan2(cy, cx)
    guess = _aim_hinge(lower, axis, quat.canonical(quat.normalize(local_rot[:, j])))
    theta = _pick_bend(theta0 + half, theta0 - half, guess)
    bent = quat.rotate(quat.from_axis_angle(axis, theta), lower)   # j -> h in a's frame
    solved = _align_pair(upper, bent, d1, d2)
    # A (nearly) straight limb leaves the roll open: keep the pose's own then.
    straight = np.linalg.norm(np.cross(_unit(d1), _unit(d2)), axis=-1) < 1e-6
    return np.where(straight[:, None], goal, solved)


def _pick_bend(first: np.ndarray, second: np.ndarray, guess: np.ndarray) -> np.ndarray:
    """Of two hinge angles reaching the same distance, the one nearest ``guess``,
    unless that bends backwards beyond ``_HYPEREXTENSION`` and the other does not."""
    first, second = np.angle(np.exp(1j * first)), np.angle(np.exp(1j * second))
    near_first = np.abs(np.angle(np.exp(1j * (first - guess)))) \
        <= np.abs(np.angle(np.exp(1j * (second - guess))))
    pick, other = np.where(near_first, first, second), np.where(near_first, second, first)
    backwards = (pick < -_HYPEREXTENSION) & (other >= -_HYPEREXTENSION)
    return np.where(backwards, other, pick)


def _align_pair(u1: np.ndarray, u2: np.ndarray, w1: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """Rotation (N, 4) taking u1 to the direction of w1 and u2 into the plane of (w1, w2)."""
    def frame(v1, v2):
        e1 = _unit(np.broadcast_to(v1, np.shape(v2)))
        e2 = _unit(v2 - np.sum(v2 * e1, -1, keepdims=True) * e1)
        return np.stack([e1, e2, np.cross(e1, e2)], axis=-1)    # columns
    return quat.from_matrix(frame(w1, w2) @ np.swapaxes(frame(u1, u2), -1, -2))


def _joint_rotation(cols: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Local rotation (N, 4) of one joint from its DOF angles (N, len(cols))."""
    q = quat.from_axis_angle(DOF_AXIS[cols[0]], angles[:, 0])
    for k, c in enumerate(cols[1:], start=1):
        q = quat.mul(q, quat.from_axis_angle(DOF_AXIS[c], angles[:, k]))
    return q
