"""common.quat against scipy.spatial.transform.Rotation (scalar-last x, y, z, w)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from common import quat

ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def to_scipy(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]])


def from_scipy(r: Rotation) -> np.ndarray:
    return r.as_quat()[..., [3, 0, 1, 2]]


def same_rotation(q1: np.ndarray, q2: np.ndarray, tol: float = 1e-12) -> bool:
    """Equal up to the sign of the quaternion."""
    d = np.abs(np.sum(quat.normalize(q1) * quat.normalize(q2), axis=-1))
    return bool(np.all(1.0 - d < tol))


@pytest.fixture
def rng():
    return np.random.default_rng(7)


@pytest.fixture
def qs(rng):
    return quat.normalize(rng.normal(size=(200, 4)))


def test_normalize_gives_unit_quaternions_of_the_same_rotation(rng):
    raw = rng.normal(size=(50, 4)) * rng.uniform(0.1, 10.0, size=(50, 1))
    q = quat.normalize(raw)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0)
    assert same_rotation(q, from_scipy(Rotation.from_quat(raw[:, [1, 2, 3, 0]])))


def test_mul_applies_right_operand_first(qs):
    q1, q2 = qs[:100], qs[100:]
    assert same_rotation(quat.mul(q2, q1), from_scipy(to_scipy(q2) * to_scipy(q1)))


def test_conj_is_inverse(qs):
    assert same_rotation(quat.conj(qs), from_scipy(to_scipy(qs).inv()))


def test_rotate_matches_apply(qs, rng):
    v = rng.normal(size=(len(qs), 3))
    assert np.allclose(quat.rotate(qs, v), to_scipy(qs).apply(v), atol=1e-12)


def test_rotate_broadcasts_and_keeps_np_cross_bits(qs, rng):
    """One quaternion over many vectors and many over one, bit for bit the np.cross
    formula it replaced."""
    def with_np_cross(q, v):
        t = 2.0 * np.cross(q[..., 1:], v)
        return v + q[..., :1] * t + np.cross(q[..., 1:], t)

    v = rng.normal(size=(len(qs), 3))
    for q, w in ((qs[0], v), (qs, v[0]), (qs, v)):
        np.testing.assert_array_equal(quat.rotate(q, w), with_np_cross(np.asarray(q), w))


def test_from_axis_angle(rng):
    axis = rng.normal(size=(100, 3))
    angle = rng.uniform(-2 * np.pi, 2 * np.pi, size=100)
    unit = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    expected = from_scipy(Rotation.from_rotvec(unit * angle[:, None]))
    assert same_rotation(quat.from_axis_angle(axis, angle), expected)


@pytest.mark.parametrize("scale", [1e-9, 1e-4, 1.0, 3.0])
def test_rotvec_both_ways(rng, scale):
    rv = rng.normal(size=(100, 3))
    rv *= scale / np.linalg.norm(rv, axis=-1, keepdims=True) * rng.uniform(0.5, 1.0, (100, 1))
    q = quat.from_rotvec(rv)
    assert same_rotation(q, from_scipy(Rotation.from_rotvec(rv)))
    back = quat.to_rotvec(from_scipy(Rotation.from_rotvec(rv)))
    assert np.allclose(back, Rotation.from_rotvec(rv).as_rotvec(), atol=1e-12, rtol=1e-9)


def test_matrix_both_ways(qs):
    assert np.allclose(quat.to_matrix(qs), to_scipy(qs).as_matrix(), atol=1e-12)
    m = to_scipy(qs).as_matrix()
    q = quat.from_matrix(m)
    assert np.all(q[:, 0] >= 0.0)
    assert same_rotation(q, qs)


def test_from_matrix_near_half_turns():
    # The trace is near -1 here: the branches that pick x, y or z must be right.
    r = Rotation.from_rotvec(np.array([[np.pi, 0, 0], [0, np.pi - 1e-7, 0],
                                       [0, 0, -np.pi], [2.0, 2.0, 1.0]]))
    assert same_rotation(quat.from_matrix(r.as_matrix()), from_scipy(r))


def test_canonical_keeps_the_rotation(qs):
    c = quat.canonical(qs)
    assert np.all(c[:, 0] >= 0.0)
    assert same_rotation(c, qs)


def test_slerp_matches_scipy(qs, rng):
    q1, q2 = qs[:100], qs[100:]
    t = rng.uniform(0, 1, size=100)
    ours = quat.slerp(q1, q2, t)
    for k in range(0, 100, 7):
        key = Rotation.concatenate([to_scipy(q1[k]), to_scipy(q2[k])])
        theirs = Slerp([0.0, 1.0], key)([t[k]])
        assert same_rotation(ours[k], from_scipy(theirs)[0], tol=1e-10)


def test_slerp_ends_and_near_identical_inputs(qs):
    q1, q2 = qs[:100], qs[100:]
    assert same_rotation(quat.slerp(q1, q2, np.zeros(100)), q1)
    assert same_rotation(quat.slerp(q1, q2, np.ones(100)), q2)
    # Opposite signs are the same rotation: slerp stays put.
    assert same_rotation(quat.slerp(q1, -q1, np.full(100, 0.3)), q1)


def test_angle_between_is_half_the_relative_angle(qs):
    q1, q2 = qs[:100], qs[100:]
    rel = (to_scipy(q1).inv() * to_scipy(q2)).magnitude()
    assert np.allclose(quat.angle_between(q1, q2), rel / 2.0, atol=1e-7)
    assert np.allclose(quat.angle_between(q1, -q1), 0.0, atol=1e-7)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_both_ways(rng, order):
    angles = rng.uniform(-np.pi, np.pi, size=(100, 3))
    angles[:, 1] *= 0.49   # keep the middle angle in scipy's range
    expected = Rotation.from_euler(order, angles)   # upper case = intrinsic, like BVH
    assert same_rotation(quat.from_euler(angles, order), from_scipy(expected))
    back = quat.to_euler(from_scipy(expected), order)
    assert np.allclose(back, expected.as_euler(order), atol=1e-10)


def test_to_euler_rejects_repeated_axes(qs):
    with pytest.raises(ValueError):
        quat.to_euler(qs, "XYX")


def test_swing_twist(qs, rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    swing, twist = quat.swing_twist(qs, axis)
    assert same_rotation(quat.mul(swing, twist), qs, tol=1e-10)
    # Twist turns about the axis only; swing turns about an axis perpendicular to it.
    tw_axis = to_scipy(twist).as_rotvec()
    assert np.allclose(np.cross(tw_axis, axis), 0.0, atol=1e-9)
    assert np.allclose(to_scipy(swing).as_rotvec() @ axis, 0.0, atol=1e-9)


def test_arc_is_the_shortest_rotation_onto_the_target(rng):
    """Against scipy's align_vectors (the rotation of least angle for one pair), and the
    half turn for opposite vectors."""
    for _ in range(50):
        a, b = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
        q = quat.arc(a, b)
        assert np.allclose(quat.rotate(q, a), b, atol=1e-12)
        expected, _ = Rotation.align_vectors([b], [a])
        assert same_rotation(q, from_scipy(expected), tol=1e-9)
    for a in (np.array([1.0, 0, 0]), np.array([0, 0.6, 0.8])):
        q = quat.arc(a, -a)
        assert np.allclose(quat.rotate(q, a), -a, atol=1e-12)
        assert np.isclose(np.degrees(2 * quat.angle_between(q, quat.IDENTITY)), 180.0)
