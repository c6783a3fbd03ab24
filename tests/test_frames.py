"""Frame conversions ENU/FLU <-> NED/FRD (mavlink_dialect.frames)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from numpy.typing import ArrayLike

from mavlink_dialect import frames as fr

PI = np.pi
T_W = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # world ENU -> NED
T_B = np.diag([1.0, -1.0, -1.0])  # body FLU -> FRD

Convert = Callable[[ArrayLike], np.ndarray]


def _random_euler(rng: np.random.Generator, n: int) -> np.ndarray:
    """Attitudes away from gimbal lock: pitch in (-pi/2, pi/2), roll and yaw anywhere."""
    return np.column_stack(
        [rng.uniform(-PI, PI, n), rng.uniform(-PI / 2 + 1e-3, PI / 2 - 1e-3, n), rng.uniform(-PI, PI, n)]
    )


def _angle_close(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.allclose(fr.wrap_pi(np.asarray(a) - np.asarray(b)), 0.0, atol=1e-12))


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def test_vector_values() -> None:
    np.testing.assert_array_equal(fr.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(fr.ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(fr.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(fr.frd_to_flu([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(fr.body_rates_flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(fr.euler_rates_enu_to_ned([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    # Same as the matrices used in the consistency test.
    v = np.array([0.3, -1.7, 2.9])
    np.testing.assert_array_equal(fr.enu_to_ned(v), T_W @ v)
    np.testing.assert_array_equal(fr.flu_to_frd(v), T_B @ v)


@pytest.mark.parametrize(
    ("forward", "back"),
    [
        (fr.enu_to_ned, fr.ned_to_enu),
        (fr.ned_to_enu, fr.enu_to_ned),
        (fr.flu_to_frd, fr.frd_to_flu),
        (fr.frd_to_flu, fr.flu_to_frd),
        (fr.body_rates_flu_to_frd, fr.body_rates_frd_to_flu),
        (fr.body_rates_frd_to_flu, fr.body_rates_flu_to_frd),
        (fr.euler_rates_enu_to_ned, fr.euler_rates_ned_to_enu),
        (fr.euler_rates_ned_to_enu, fr.euler_rates_enu_to_ned),
    ],
)
def test_vector_round_trips(forward: Convert, back: Convert) -> None:
    rng = np.random.default_rng(1)
    single = rng.normal(size=3)
    batch = rng.normal(size=(50, 3))
    np.testing.assert_array_equal(back(forward(single)), single)
    np.testing.assert_array_equal(back(forward(batch)), batch)
    out = forward(batch)
    assert out.shape == (50, 3) and out.dtype == np.float64
    # Row-wise on a batch equals one vector at a time.
    np.testing.assert_array_equal(out, np.array([forward(row) for row in batch]))
    # Pure: the input is not modified.
    copy = batch.copy()
    forward(batch)
    np.testing.assert_array_equal(batch, copy)


def test_rejects_wrong_shape() -> None:
    with pytest.raises(ValueError):
        fr.enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError):
        fr.euler_enu_to_ned(np.zeros((4, 2)))


def test_climbing_vehicle_has_falling_z_ned() -> None:
    vel_enu = np.array([1.0, 2.0, 3.0])  # climbing at 3 m/s while moving north-east
    vel_ned = fr.enu_to_ned(vel_enu)
    assert vel_ned[2] == -3.0
    p0_enu = np.array([5.0, -2.0, 10.0])
    p1_ned = fr.enu_to_ned(p0_enu + 0.1 * vel_enu)
    assert p1_ned[2] < fr.enu_to_ned(p0_enu)[2]
    np.testing.assert_allclose(vel_ned[:2], [2.0, 1.0])  # north = 2, east = 1


@pytest.mark.parametrize(
    ("yaw_enu", "yaw_ned"),
    [
        (PI / 2, 0.0),
        (0.0, PI / 2),
        (PI, -PI / 2),
        (-PI / 2, PI),
        (PI / 4, PI / 4),
        (-3 * PI / 4, -3 * PI / 4),
    ],
    ids=["north", "east", "west", "south", "north-east", "south-west"],
)
def test_heading(yaw_enu: float, yaw_ned: float) -> None:
    got = fr.euler_enu_to_ned([0.1, 0.2, yaw_enu])
    assert got[0] == 0.1 and got[1] == -0.2
    assert got[2] == pytest.approx(yaw_ned, abs=1e-15)
    assert fr.euler_ned_to_enu([0.0, 0.0, yaw_ned])[2] == pytest.approx(fr.wrap_pi(yaw_enu), abs=1e-15)


def test_euler_round_trips() -> None:
    rng = np.random.default_rng(2)
    for convert, inverse in (
        (fr.euler_enu_to_ned, fr.euler_ned_to_enu),
        (fr.euler_ned_to_enu, fr.euler_enu_to_ned),
    ):
        batch = _random_euler(rng, 200)
        back = inverse(convert(batch))
        np.testing.assert_allclose(back[:, :2], batch[:, :2], atol=0.0)
        assert _angle_close(back[:, 2], batch[:, 2])
        single = inverse(convert(batch[0]))
        assert single.shape == (3,) and _angle_close(single, batch[0])
        # Yaw always comes out wrapped.
        assert np.all((convert(batch)[:, 2] > -PI) & (convert(batch)[:, 2] <= PI))


def test_rotation_matrix_is_zyx() -> None:
    rng = np.random.default_rng(3)
    for roll, pitch, yaw in _random_euler(rng, 20):
        R = fr.rotation_body_to_world(roll, pitch, yaw)
        assert R.shape == (3, 3)
        np.testing.assert_allclose(R, _rz(yaw) @ _ry(pitch) @ _rx(roll), atol=1e-14)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0)
    # Yaw pi/2 about z: body x (forward) points along world y.
    np.testing.assert_allclose(
        fr.rotation_body_to_world(0.0, 0.0, PI / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15
    )
    # Batched angles give a stack of matrices.
    e = _random_euler(rng, 5)
    stack = fr.rotation_body_to_world(e[:, 0], e[:, 1], e[:, 2])
    assert stack.shape == (5, 3, 3)
    for i in range(5):
        np.testing.assert_array_equal(stack[i], fr.rotation_body_to_world(*e[i]))


def test_euler_conversion_matches_frame_change_of_rotation() -> None:
    # R_ned_frd = T_w R_enu_flu T_b: the converted angles must describe the same physical attitude.
    rng = np.random.default_rng(4)
    euler_enu = _random_euler(rng, 200)
    euler_ned = fr.euler_enu_to_ned(euler_enu)
    for e_enu, e_ned in zip(euler_enu, euler_ned, strict=True):
        expected = T_W @ fr.rotation_body_to_world(*e_enu) @ T_B
        np.testing.assert_allclose(fr.rotation_body_to_world(*e_ned), expected, atol=1e-12)
        # And the other way round.
        back = fr.euler_ned_to_enu(e_ned)
        np.testing.assert_allclose(
            fr.rotation_body_to_world(*back), T_W @ fr.rotation_body_to_world(*e_ned) @ T_B, atol=1e-12
        )


def _skew_to_vec(S: np.ndarray) -> np.ndarray:
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def test_rates_match_finite_differences() -> None:
    # A smooth attitude trajectory in ENU/FLU; differentiate its NED/FRD counterpart numerically.
    t0, h = 0.3, 1e-6
    a0, w, acc = np.array([0.2, -0.4, 2.9]), np.array([0.7, -1.1, 0.9]), np.array([0.3, 0.5, -0.8])

    def euler_enu(t: float) -> np.ndarray:
        return a0 + w * t + 0.5 * acc * t**2

    def euler_ned(t: float) -> np.ndarray:
        return fr.euler_enu_to_ned(euler_enu(t))

    # Euler rates and accelerations; wrap_pi of the differences guards against a yaw wrap near t0.
    rate_ned = fr.wrap_pi(euler_ned(t0 + h) - euler_ned(t0 - h)) / (2 * h)
    np.testing.assert_allclose(rate_ned, fr.euler_rates_enu_to_ned(w + acc * t0), atol=1e-6)
    hh = 1e-4
    second = fr.wrap_pi(euler_ned(t0 + hh) - euler_ned(t0)) - fr.wrap_pi(euler_ned(t0) - euler_ned(t0 - hh))
    np.testing.assert_allclose(second / hh**2, fr.euler_rates_enu_to_ned(acc), atol=1e-4)

    # Body rates: R^T dR/dt = [omega]x in each convention.
    def rot_enu(t: float) -> np.ndarray:
        return fr.rotation_body_to_world(*euler_enu(t))

    def rot_ned(t: float) -> np.ndarray:
        return fr.rotation_body_to_world(*euler_ned(t))

    omega_flu = _skew_to_vec(rot_enu(t0).T @ (rot_enu(t0 + h) - rot_enu(t0 - h)) / (2 * h))
    omega_frd = _skew_to_vec(rot_ned(t0).T @ (rot_ned(t0 + h) - rot_ned(t0 - h)) / (2 * h))
    np.testing.assert_allclose(fr.body_rates_flu_to_frd(omega_flu), omega_frd, atol=1e-6)
    np.testing.assert_allclose(fr.body_rates_frd_to_flu(omega_frd), omega_flu, atol=1e-6)


def test_wrap_pi_edge_cases() -> None:
    assert fr.wrap_pi(PI) == PI
    assert fr.wrap_pi(-PI) == PI
    assert fr.wrap_pi(3 * PI) == PI
    assert fr.wrap_pi(-3 * PI) == PI
    assert fr.wrap_pi(0.0) == 0.0
    assert fr.wrap_pi(2 * PI) == pytest.approx(0.0, abs=1e-15)
    assert fr.wrap_pi(PI / 2) == PI / 2
    assert fr.wrap_pi(-PI / 2) == -PI / 2
    assert fr.wrap_pi(1.5 * PI) == pytest.approx(-PI / 2)
    just_above = np.nextafter(PI, np.inf)
    assert -PI < fr.wrap_pi(just_above) < -PI + 1e-12
    assert fr.wrap_pi(np.nextafter(-PI, np.inf)) == np.nextafter(-PI, np.inf)


def test_wrap_pi_arrays() -> None:
    rng = np.random.default_rng(5)
    a = np.concatenate([rng.uniform(-50, 50, 10_000), [PI, -PI, 3 * PI, -3 * PI, 0.0]])
    r = fr.wrap_pi(a)
    assert r.shape == a.shape
    assert np.all((r > -PI) & (r <= PI))
    k = (a - r) / (2 * PI)
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)
    np.testing.assert_array_equal(fr.wrap_pi(r), r)  # idempotent
    np.testing.assert_array_equal(fr.wrap_pi(a.reshape(-1, 5)), r.reshape(-1, 5))
