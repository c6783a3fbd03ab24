"""The PID controller's quaternion and attitude set-point helpers (gcs_formation/control/pid.py),
pinned to their definitions through rotation matrices: R(q) of a unit quaternion (w, x, y, z) is
written out here, and the ZYX Euler rotation is built from elementary rotations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs_formation.control.pid import (
    attitude_setpoint,
    dcm_z,
    quat_between,
    quat_conj,
    quat_from_dcm,
    quat_from_euler,
    quat_mul,
)


def rot(q: np.ndarray) -> np.ndarray:
    """R(q) for a unit quaternion q = (w, x, y, z): body to world."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), \
        math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _unit_quaternions(n: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_the_product_composes_rotations_and_the_conjugate_inverts():
    qs = _unit_quaternions(40, 1)
    for a, b in zip(qs[:20], qs[20:], strict=True):
        np.testing.assert_allclose(rot(quat_mul(a, b)), rot(a) @ rot(b), atol=1e-12)
        np.testing.assert_allclose(rot(quat_conj(a)), rot(a).T, atol=1e-12)
    # Hamilton's i j = k, j k = i, k i = j (not the reverse).
    one, i, j, k = np.eye(4)
    np.testing.assert_array_equal(quat_mul(i, j), k)
    np.testing.assert_array_equal(quat_mul(j, k), i)
    np.testing.assert_array_equal(quat_mul(k, i), j)
    np.testing.assert_array_equal(quat_mul(one, i), i)
    np.testing.assert_array_equal(quat_conj(np.array([0.5, 0.1, -0.2, 0.3])), [0.5, -0.1, 0.2, -0.3])


def test_from_euler_is_the_zyx_rotation_and_dcm_z_its_third_column():
    rng = np.random.default_rng(2)
    for roll, pitch, yaw in rng.uniform(-3.0, 3.0, (30, 3)):
        q = quat_from_euler(roll, pitch, yaw)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(rot(q), zyx(roll, pitch, yaw), atol=1e-12)
        np.testing.assert_allclose(dcm_z(q), zyx(roll, pitch, yaw)[:, 2], atol=1e-12)


@pytest.mark.parametrize("axis_angle", [((1, 2, 3), 0.4), ((1, 0, 0), 3.0), ((0, 1, 0), 3.0), ((0, 0, 1), 3.0),
                                        ((1, 0.2, -0.1), 2.9), ((0.1, -1, 0.3), 2.8), ((0.2, 0.1, 1), 2.7),
                                        ((1, 1, 1), math.pi)])
def test_from_dcm_recovers_the_rotation_in_every_branch(axis_angle):
    """Shepperd's four cases: trace > 0, and each diagonal element the largest (half turns about x, y, z)."""
    axis, angle = axis_angle
    u = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    q_ref = np.array([math.cos(angle / 2), *(math.sin(angle / 2) * u)])
    q = quat_from_dcm(rot(q_ref))
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(q * np.sign(q @ q_ref), q_ref, atol=1e-12)  # q and -q: the same rotation


def _check_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    q = quat_between(u, v)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(rot(q) @ (u / np.linalg.norm(u)), v / np.linalg.norm(v), atol=1e-12)
    return q


def test_between_is_the_shortest_rotation_from_u_to_v():
    rng = np.random.default_rng(3)
    for _ in range(30):
        u, v = rng.normal(size=3) * rng.uniform(0.5, 3.0), rng.normal(size=3) * rng.uniform(0.5, 3.0)
        q = _check_between(u, v)
        cos_angle = u @ v / (np.linalg.norm(u) * np.linalg.norm(v))
        # The angle between them:
        assert 2.0 * math.acos(min(abs(q[0]), 1.0)) == pytest.approx(math.acos(cos_angle), abs=1e-9)
        np.testing.assert_allclose(np.cross(q[1:], np.cross(u, v)), 0.0, atol=1e-12)  # about u x v
    np.testing.assert_allclose(_check_between(np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 1.0])), [1, 0, 0, 0])


@pytest.mark.parametrize(("u", "v"), [
    ((1, 0, 0), (-0.6, 0.8, 0)),  # u x v along z only, more than a right angle apart
    ((0, 0, 1), (-0.8, 0, -0.6)),  # u x v along -y only
    ((1, 0, 0), (math.cos(1e-6), math.sin(1e-6), 0)),  # nearly the same direction: nearly no rotation
])
def test_between_directions_whose_cross_product_lies_on_one_axis(u, v):
    """The opposite-directions test looks at the whole |u x v| and only at dt < 0: a rotation in a
    coordinate plane, or a tiny one, is the ordinary shortest rotation."""
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    q = _check_between(u, v)
    angle = math.acos(max(-1.0, min(1.0, u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))))
    assert 2.0 * math.atan2(np.linalg.norm(q[1:]), abs(q[0])) == pytest.approx(angle, abs=1e-9)


@pytest.mark.parametrize("u", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0.3, -2.0, 0.5), (-1, 0.2, -0.1), (0.1, 0.2, -3)])
def test_between_opposite_directions_is_a_half_turn(u):
    u = np.asarray(u, dtype=float)
    q = _check_between(u, -u * 0.5)
    assert q[0] == pytest.approx(0.0, abs=1e-12)  # a half turn
    assert q[1:] @ u == pytest.approx(0.0, abs=1e-12)  # about an axis normal to u


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.0, math.pi])
def test_attitude_setpoint_has_the_thrust_axis_and_the_heading(yaw):
    """PX4's bodyzToAttitude: a rotation whose third column is body_z and whose body x axis lies in
    the vertical plane of the heading yaw, pointing along it."""
    rng = np.random.default_rng(4)
    heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    for _ in range(20):
        bz = np.array([*rng.uniform(-1.5, 1.5, 2), 1.0])  # tilted up to 65 deg, thrust upwards
        bz /= np.linalg.norm(bz)
        R = attitude_setpoint(bz, yaw)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_array_equal(R[:, 2], bz)
        assert R[:, 0] @ np.array([-math.sin(yaw), math.cos(yaw), 0.0]) == pytest.approx(0.0, abs=1e-12)
        assert R[:, 0] @ heading > 0.0
    np.testing.assert_allclose(attitude_setpoint(np.array([0.0, 0.0, 1.0]), yaw), zyx(0.0, 0.0, yaw), atol=1e-12)


def test_attitude_setpoint_with_a_horizontal_thrust_axis_along_the_heading_normal():
    """body_z along y_c = (-sin yaw, cos yaw, 0): no heading to keep; body x is then world up."""
    yaw = 0.3
    bz = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    R = attitude_setpoint(bz, yaw)
    np.testing.assert_array_equal(R[:, 0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(R[:, 1], np.cross(bz, [0.0, 0.0, 1.0]), atol=1e-15)
    np.testing.assert_array_equal(R[:, 2], bz)


@pytest.mark.parametrize("v", [(1e-3, 1e-3, -1.0), (0.0, 1e-3, -1.0), (1e-3, 0.0, -1.0)])
def test_between_nearly_opposite_directions_is_still_the_rotation_onto_v(v):
    """|u x v| of 1e-3 (well above the 1e-5 of the opposite case), in any direction: not a half turn."""
    q = _check_between(np.array([0.0, 0.0, 1.0]), np.array(v))
    assert abs(q[0]) > 1e-4
