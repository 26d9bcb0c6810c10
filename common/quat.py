"""Quaternion math on numpy arrays (DESIGN §3: w, x, y, z; Hamilton product).

Every function broadcasts over leading axes; the last axis holds the 4
components (or 3 for vectors).  ``mul(q2, q1)`` is "q1 first, then q2", the
``q2 ∘ q1`` of the paper.
"""
from __future__ import annotations

import numpy as np

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def mul(q2: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Hamilton product q2 ∘ q1 (apply q1 first)."""
    q2 = np.asarray(q2, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    w2, x2, y2, z2 = q2[..., 0], q2[..., 1], q2[..., 2], q2[..., 3]
    w1, x1, y1, z1 = q1[..., 0], q1[..., 1], q1[..., 2], q1[..., 3]
    return np.stack([
        w2 * w1 - x2 * x1 - y2 * y1 - z2 * z1,
        w2 * x1 + x2 * w1 + y2 * z1 - z2 * y1,
        w2 * y1 - x2 * z1 + y2 * w1 + z2 * x1,
        w2 * z1 + x2 * y1 - y2 * x1 + z2 * w1,
    ], axis=-1)


def conj(q: np.ndarray) -> np.ndarray:
    """Conjugate, the inverse of a unit quaternion."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """q[v]: rotate vectors v (…, 3) by unit quaternions q (…, 4)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis: np.cross's arithmetic (the same bits) without its
    axis shuffling, which costs more than the products on the few vectors of a frame."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest rotation taking unit vector a (3,) onto unit vector b (3,)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c = _cross(a, b)
    w = 1.0 + float(np.dot(a, b))
    if w < 1e-9:  # opposite: a half turn about any perpendicular axis
        axis = _cross(a, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(axis) < 1e-6:
            axis = _cross(a, np.array([0.0, 1.0, 0.0]))
        return from_axis_angle(axis, np.pi)
    return normalize(np.concatenate([[w], c]))


def from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def from_rotvec(rv: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) to quaternion; exact near zero."""
    rv = np.asarray(rv, dtype=np.float64)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a -> 1/2 as a -> 0; the series keeps full precision there.
    small = angle < 1e-6
    safe = np.where(small, 1.0, angle)
    k = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), k * rv], axis=-1)


def to_rotvec(q: np.ndarray) -> np.ndarray:
    q = canonical(q)
    w = np.clip(q[..., :1], -1.0, 1.0)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-9
    k = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return k * q[..., 1:]


def canonical(q: np.ndarray) -> np.ndarray:
    """The representative with w >= 0 (q and -q are the same rotation)."""
    q = np.asarray(q, dtype=np.float64)
    return np.where(q[..., :1] < 0.0, -q, q)


def to_matrix(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Rotation matrix (…, 3, 3) to unit quaternion, w >= 0 (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Pick the largest of 4w², 4x², 4y², 4z² for numerical stability.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    best = np.argmax(cand, axis=-1)
    q = np.empty((m.shape[0], 4))
    for i in range(4):
        sel = best == i
        if not np.any(sel):
            continue
        r = m[sel]
        if i == 0:
            s = 2.0 * np.sqrt(1.0 + tr[sel])
            q[sel] = np.stack([0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s,
                               (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s], -1)
        elif i == 1:
            s = 2.0 * np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2])
            q[sel] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s,
                               (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s], -1)
        elif i == 2:
            s = 2.0 * np.sqrt(1.0 - r[:, 0, 0] + r[:, 1, 1] - r[:, 2, 2])
            q[sel] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                               0.25 * s, (r[:, 1, 2] + r[:, 2, 1]) / s], -1)
        else:
            s = 2.0 * np.sqrt(1.0 - r[:, 0, 0] - r[:, 1, 1] + r[:, 2, 2])
            q[sel] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                               (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s], -1)
    return canonical(normalize(q)).reshape(shape + (4,))


def angle_between(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """δ of the paper's Eq. 7: arccos |<q1, q2>|, treating quaternions as 4-vectors.

    Note this is half the rotation angle between the two orientations.
    """
    d = np.abs(np.sum(np.asarray(q1, np.float64) * np.asarray(q2, np.float64), axis=-1))
    return np.arccos(np.clip(d, 0.0, 1.0))


def slerp(q1: np.ndarray, q2: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation from q1 (t=0) to q2 (t=1) along the shorter arc."""
    q1 = np.asarray(q1, dtype=np.float64)
    q2 = np.asarray(q2, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    d = np.sum(q1 * q2, axis=-1, keepdims=True)
    q2 = np.where(d < 0.0, -q2, q2)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-8
    safe = np.where(near, 1.0, sin_t)
    a = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    b = np.where(near, t, np.sin(t * theta) / safe)
    return normalize(a * q1 + b * q2)


def from_euler(angles: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic rotations in the given axis order, as BVH channels read.

    ``order`` like "ZYX" means R = Rz(a0) · Ry(a1) · Rx(a2) applied to column
    vectors (BVH: the first listed channel is the outermost rotation).
    """
    angles = np.asarray(angles, dtype=np.float64)
    axes = {"X": np.array([1.0, 0, 0]), "Y": np.array([0, 1.0, 0]), "Z": np.array([0, 0, 1.0])}
    q = np.broadcast_to(IDENTITY, angles.shape[:-1] + (4,))
    for i, name in enumerate(order.upper()):
        q = mul(q, from_axis_angle(axes[name], angles[..., i]))
    return q


def swing_twist(q: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split q = swing ∘ twist, twist about ``axis`` (unit, in q's local frame)."""
    q = np.asarray(q, dtype=np.float64)
    axis = np.asarray(axis, dtype=np.float64)
    p = np.sum(q[..., 1:] * axis, axis=-1, keepdims=True) * axis
    twist = np.concatenate([q[..., :1], p], axis=-1)
    n = np.linalg.norm(twist, axis=-1, keepdims=True)
    twist = np.where(n < 1e-12, IDENTITY, twist / np.where(n < 1e-12, 1.0, n))
    swing = mul(q, conj(twist))
    return swing, twist


def to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`from_euler` for three distinct axes, e.g. "ZYX".

    Returns angles (…, 3) with the middle one in [-π/2, π/2]; at ±π/2 (gimbal
    lock) the split between the outer two is arbitrary but the product is right.
    """
    i, j, k = ("XYZ".index(a) for a in order.upper())
    if len({i, j, k}) != 3:
        raise ValueError(f"to_euler needs three distinct axes, got {order!r}")
    m = to_matrix(normalize(q))
    e = 1.0 if (j - i) % 3 == 1 else -1.0   # +1 for the cyclic orders XYZ, YZX, ZXY
    mid = np.arcsin(np.clip(e * m[..., i, k], -1.0, 1.0))
    first = np.arctan2(-e * m[..., j, k], m[..., k, k])
    last = np.arctan2(-e * m[..., i, j], m[..., i, i])
    return np.stack([first, mid, last], axis=-1)
