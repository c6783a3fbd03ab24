"""Formation geometry (SPEC 4) and the exact V_F,d law (Eq. 24-26)."""

import math

import numpy as np
import pytest

from gcs_formation.control.formation import (
    desired_follower_position,
    follower_desired_velocity,
    formation_distance,
    leader_frame,
    lift_above_ground,
    rotation_zyx,
)


@pytest.mark.parametrize("yaw", [0.0, 0.7, math.pi / 2, -2.5, math.pi])
def test_follower_one_metre_behind_at_any_yaw(yaw):
    p_l = np.array([3.0, -2.0, 5.0])
    p_f = desired_follower_position(p_l, (0.0, 0.0, yaw), (1.0, 0.0, 0.0))
    np.testing.assert_allclose(p_f, p_l - [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-12)
    R, _ = leader_frame(np.array([0.0, 0.0, yaw]), np.zeros(3), False)
    np.testing.assert_allclose(formation_distance(p_l, R, p_f), [1.0, 0.0, 0.0], atol=1e-12)


def test_positive_offsets_put_the_follower_behind_right_and_below():
    # Leader facing north (ENU yaw = pi/2): behind = south, right = east, below = down.
    p_f = desired_follower_position(np.zeros(3), (0.0, 0.0, math.pi / 2), (1.0, 0.5, 0.2))
    np.testing.assert_allclose(p_f, [0.5, -1.0, -0.2], atol=1e-12)


def test_yaw_frame_ignores_the_leaders_tilt():
    eta = np.array([0.3, -0.2, 0.4])
    full = desired_follower_position(np.zeros(3), eta, (2.0, 0.0, 0.0))
    yaw = desired_follower_position(np.zeros(3), eta, (2.0, 0.0, 0.0), yaw_only=True)
    np.testing.assert_allclose(yaw, [-2 * math.cos(0.4), -2 * math.sin(0.4), 0.0], atol=1e-12)
    assert np.linalg.norm(full - yaw) > 0.3  # a 20-deg-ish tilt swings a 2 m target by decimetres


def test_exact_law_gives_the_commanded_error_dynamics():
    """Flying V_F,d exactly, de/dt = -K e - K0 I_e whatever the leader's motion and rotation."""
    K = 1.3
    eta = np.array([0.1, -0.15, 0.6])
    omega = np.array([0.3, -0.2, 0.5])  # body rates of the leader
    p_l, v_l = np.array([1.0, 2.0, 3.0]), np.array([0.5, -0.3, 0.2])
    p_f = np.array([0.0, 1.0, 2.5])
    L_d, dL_d = np.array([1.0, 0.5, 0.2]), np.array([0.1, 0.0, -0.05])
    R, w = leader_frame(eta, omega, False)
    L = formation_distance(p_l, R, p_f)
    e = L - L_d
    v_f = follower_desired_velocity(v_l, R, w, L, K * e, dL_d)
    # Numerically: advance everything by dt and difference e.
    dt = 1e-6
    from gcs_formation.control.formation import euler_rates

    eta2 = eta + dt * euler_rates(eta, omega)
    R2 = rotation_zyx(*eta2)
    e2 = formation_distance(p_l + dt * v_l, R2, p_f + dt * v_f) - (L_d + dt * dL_d)
    np.testing.assert_allclose((e2 - e) / dt, -K * e, atol=1e-4)


def test_lift_above_ground_keeps_the_law_exact():
    eta = np.array([0.0, 0.0, 0.3])
    R, w = leader_frame(eta, np.array([0.0, 0.0, 0.2]), True)
    p_l, v_l = np.array([0.0, 0.0, 0.1]), np.array([0.2, 0.0, 0.25])
    L_d, dL_d = np.array([1.0, 0.5, 0.2]), np.zeros(3)
    L2, dL2, lifted = lift_above_ground(p_l, v_l, R, w, L_d, dL_d)
    assert lifted
    np.testing.assert_allclose((p_l - R @ L2)[2], 0.0, atol=1e-12)  # the lifted point is on the ground
    np.testing.assert_allclose((p_l - R @ L2)[:2], (p_l - R @ L_d)[:2], atol=1e-12)
    # The lifted point's velocity has no vertical part: d/dt (P_L - R L2) = V_L - R (w x L2 + dL2).
    v_point = v_l - R @ (np.cross(w, L2) + dL2)
    assert abs(v_point[2]) < 1e-12
    L3, _, lifted_high = lift_above_ground(p_l + np.array([0.0, 0.0, 2.0]), v_l, R, w, L_d, dL_d)
    assert not lifted_high and np.allclose(L3, L_d)


def test_the_compiled_products_give_the_bits_of_the_blas_products_they_replaced():
    """mat_vec / mat_t_vec / cross (no BLAS call, no copies) equal numba's `@` and np.cross bit for bit,
    so that replacing them changed no recorded array."""
    from numba import njit

    from gcs_formation.control.kernels import cross, mat_t_vec, mat_vec

    @njit
    def blas(R, v, w):
        return R @ v, R.T @ v, np.cross(v, w)

    rng = np.random.default_rng(5)
    for _ in range(2000):
        R = rotation_zyx(*rng.uniform(-3.2, 3.2, 3)) * rng.choice([1.0, 7.3])
        v, w = rng.standard_normal(3) * 10.0 ** rng.integers(-3, 3), rng.standard_normal(3)
        a, b, c = blas(R, v, w)
        assert np.array_equal(mat_vec(R, v), a) and np.array_equal(mat_t_vec(R, v), b)
        assert np.array_equal(cross(v, w), c)
    assert not np.array_equal(mat_vec(R, v), R.T @ v)  # not a transpose mix-up
