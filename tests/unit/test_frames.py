"""Poses and frames (jaxfusion.frames): round trips, composition against matrix products, batch shapes."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxfusion import frames as F


def _se2(p):
    """``(3, 3)`` homogeneous matrix of an SE(2) pose ``(x, y, yaw)`` (float64 reference)."""
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------ SE(2)


def test_compose_mount_equals_the_matrix_product():
    rng = np.random.default_rng(0)
    for _ in range(50):
        robot = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-7, 7)])
        mount = np.array([*rng.uniform(-0.5, 0.5, 2), rng.uniform(-4, 4)])
        got = F.compose_mount(robot, mount)
        want = _se2(robot) @ _se2(mount)
        np.testing.assert_allclose(got[:2], want[:2, 2], rtol=0, atol=1e-12)
        np.testing.assert_allclose(math.cos(got[2]), want[0, 0], atol=1e-12)
        np.testing.assert_allclose(math.sin(got[2]), want[1, 0], atol=1e-12)
        assert got[2] == robot[2] + mount[2]  # yaw is not wrapped


def test_compose_mount_with_an_identity_mount_or_robot_is_the_other_pose():
    p = np.array([1.5, -2.0, 0.7])
    np.testing.assert_array_equal(F.compose_mount(p, np.zeros(3)), p)
    np.testing.assert_allclose(F.compose_mount(np.zeros(3), p), p, atol=1e-15)


def test_compose_mount_agrees_with_se3_pose_matrices():
    robot = np.array([0.4, -1.2, 2.1])
    mount = np.array([0.2, 0.1, 0.6, 0.9, 0.0])  # x, y, z, yaw, pitch
    got = F.compose_mount(robot, mount[[0, 1, 3]])
    T = np.asarray(F.pose_matrix(robot[0], robot[1], 0.0, robot[2], 0.0)) @ np.asarray(F.pose_matrix(*mount))
    np.testing.assert_allclose(T[:2, 3], got[:2], atol=1e-6)
    np.testing.assert_allclose(T[2, 3], mount[2], atol=1e-6)
    np.testing.assert_allclose(T[:3, :3], F.rotation_matrix(float(got[2]), 0.0), atol=1e-6)


_shapes = st.lists(st.integers(1, 4), min_size=0, max_size=3).map(tuple)


@settings(max_examples=30, deadline=None)
@given(_shapes, st.integers(0, 2**31 - 1))
def test_compose_mount_over_batch_shapes_numpy_and_jax_agree_elementwise(shape, seed):
    rng = np.random.default_rng(seed)
    robot = rng.uniform(-5, 5, shape + (3,))
    mount = rng.uniform(-1, 1, shape + (3,))
    got = F.compose_mount(robot, mount)
    assert isinstance(got, np.ndarray) and got.shape == shape + (3,) and got.dtype == np.float64
    flat_r, flat_m, flat_g = robot.reshape(-1, 3), mount.reshape(-1, 3), got.reshape(-1, 3)
    for r, m, g in zip(flat_r, flat_m, flat_g):
        np.testing.assert_array_equal(g, F.compose_mount(r, m))
    # a single mount broadcast over a batch of robot poses
    one = F.compose_mount(robot, mount.reshape(-1, 3)[0])
    assert one.shape == shape + (3,)
    # JAX, float32, under jit
    jgot = jax.jit(F.compose_mount)(jnp.asarray(robot, jnp.float32), jnp.asarray(mount, jnp.float32))
    assert isinstance(jgot, jax.Array) and jgot.shape == shape + (3,) and jgot.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(jgot), got, rtol=0, atol=5e-5)


# ------------------------------------------------------------------------------ SE(3)


def test_pose_vector_equals_matrix_with_yaw_then_pitch():
    m = np.asarray(F.as_pose_matrix([1.0, 2.0, 0.5, np.pi / 2, 0.0]))
    np.testing.assert_allclose(m[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-6)
    m = np.asarray(F.as_pose_matrix([0.0, 0.0, 0.0, 0.0, 0.3]))  # positive pitch looks down
    fwd = m[:3, :3] @ [1.0, 0.0, 0.0]
    assert fwd[2] < 0 and abs(fwd[1]) < 1e-6
    np.testing.assert_allclose(np.asarray(F.as_pose_matrix(m)), m)


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def test_rotations_are_rz_ry_rx_products_and_pose_matrix_agrees_in_float32():
    rng = np.random.default_rng(2)
    for _ in range(30):
        y, p, r = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        want = _rz(y) @ _ry(p) @ F.rotation_x(r)
        np.testing.assert_allclose(F.rotation_matrix(y, p, r), want, atol=1e-12)
        np.testing.assert_allclose(F.rotation_matrix(y, p), _rz(y) @ _ry(p), atol=1e-12)
        np.testing.assert_array_equal(F.rotation_matrix(y, p), F.rotation_matrix(y, p, 0.0))  # -0.0 == 0.0
        T = np.asarray(F.pose_matrix(1.0, -2.0, 0.5, y, p, r))
        assert T.dtype == np.float32
        np.testing.assert_allclose(T[:3, :3], want, atol=2e-6)
        np.testing.assert_array_equal(T[:, 3], np.float32([1.0, -2.0, 0.5, 1.0]))
        np.testing.assert_array_equal(T[3, :3], 0.0)


def test_yaw_pitch_roll_round_trips_and_handles_gimbal_lock():
    rng = np.random.default_rng(3)
    for _ in range(50):
        ypr = (rng.uniform(-3.1, 3.1), rng.uniform(-1.5, 1.5), rng.uniform(-3.1, 3.1))
        np.testing.assert_allclose(F.yaw_pitch_roll(F.rotation_matrix(*ypr)), ypr, atol=1e-9)
    y, p, r = F.yaw_pitch_roll(F.rotation_matrix(0.4, math.pi / 2, 0.3))
    assert r == 0.0 and abs(p - math.pi / 2) < 1e-9
    np.testing.assert_allclose(F.rotation_matrix(y, p, r), F.rotation_matrix(0.4, math.pi / 2, 0.3), atol=1e-7)


def test_quaternions_give_rotations_and_round_trip_through_angles():
    rng = np.random.default_rng(4)
    for _ in range(50):
        q = rng.normal(size=4)
        R = F.quat_to_matrix(*q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(R) - 1.0) < 1e-12
        np.testing.assert_allclose(F.quat_to_matrix(*(-3.0 * q)), R, atol=1e-12)  # sign and scale free
        np.testing.assert_allclose(F.rotation_matrix(*F.yaw_pitch_roll(R)), R, atol=1e-9)
    a = 0.7  # a rotation about z by a: q = (0, 0, sin(a/2), cos(a/2))
    np.testing.assert_allclose(F.quat_to_matrix(0, 0, math.sin(a / 2), math.cos(a / 2)), _rz(a), atol=1e-12)
    with pytest.raises(ValueError, match="invalid quaternion"):
        F.quat_to_matrix(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="invalid quaternion"):
        F.quat_to_matrix(np.nan, 0.0, 0.0, 1.0)


def test_transform_points_and_inverse_round_trip():
    rng = np.random.default_rng(5)
    T = np.asarray(F.pose_matrix(0.3, -0.2, 0.6, 1.1, -0.4, 0.25))
    pts = rng.normal(size=(64, 3)).astype(np.float32)
    got = np.asarray(jax.jit(F.transform_points)(jnp.asarray(T), jnp.asarray(pts)))
    np.testing.assert_allclose(got, pts @ T[:3, :3].T + T[:3, 3], atol=1e-5)
    Ti = F.invert_transform(T.astype(np.float64))
    np.testing.assert_allclose(Ti @ T, np.eye(4), atol=1e-6)
    back = np.asarray(F.transform_points(jnp.asarray(Ti, jnp.float32), jnp.asarray(got)))
    np.testing.assert_allclose(back, pts, atol=1e-5)


def test_optical_from_body_maps_forward_left_up_to_z_minus_x_minus_y():
    M = F.OPTICAL_FROM_BODY
    np.testing.assert_array_equal(M @ [1, 0, 0], [0, 0, 1])  # forward -> optical z
    np.testing.assert_array_equal(M @ [0, 1, 0], [-1, 0, 0])  # left -> optical -x
    np.testing.assert_array_equal(M @ [0, 0, 1], [0, -1, 0])  # up -> optical -y
    np.testing.assert_array_equal(M @ M.T, np.eye(3))


@pytest.mark.parametrize("pose, match", [
    (np.zeros(4), r"pose must have shape \(4, 4\), \(5,\) or \(6,\)"),
    (np.zeros((3, 3)), r"pose must have shape \(4, 4\), \(5,\) or \(6,\)"),
    (np.array([0.0, 0.0, np.nan, 0.0, 0.0]), "pose must be finite"),
    (np.full((4, 4), np.inf), "pose must be finite"),
    (np.array(["a"] * 5), "pose must be a floating-point array"),
])
def test_as_pose_matrix_rejects_bad_poses_naming_them(pose, match):
    with pytest.raises(ValueError, match=match):
        F.as_pose_matrix(pose)


def test_as_pose_matrix_of_a_five_vector_is_the_eager_pose_matrix_bit_for_bit():
    # the (5,) path is one compiled call; the simulator, the timeline and the log reader build
    # every camera frame's pose with it, so it must give the eager pose_matrix's float32 values
    rng = np.random.default_rng(7)
    poses = np.concatenate([rng.uniform(-60.0, 60.0, (40, 3)), rng.uniform(-7.0, 7.0, (40, 2))], axis=1)
    poses[:4, 3:] = [[0.0, 0.0], [np.pi / 2, 0.0], [-np.pi, 0.3], [1e-3, -np.pi / 2]]
    for p in poses.astype(np.float32):
        got = np.asarray(F.as_pose_matrix(p))
        want = np.asarray(F.pose_matrix(*[jnp.float32(v) for v in p]))
        np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))
