"""The linear ESO (gcs_formation/control/eso.py) pinned to its definition: one step is the implicit
Euler step of dz1/dt = z2 + f_bar + 2 w (s - z1), dz2/dt = w^2 (s - z1) with the new measurement s,
solved here as the 2 x 2 linear system it is (not through the module's closed form)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from gcs_formation.control.eso import LinearESO, eso_step


def implicit_euler(z1: float, z2: float, s: float, f_bar: float, w: float, h: float) -> np.ndarray:
    """(z1+, z2+) from z1+ = z1 + h (z2+ + f_bar + 2 w (s - z1+)), z2+ = z2 + h w^2 (s - z1+)."""
    a = np.array([[1.0 + 2.0 * h * w, -h], [h * w * w, 1.0]])
    return np.linalg.solve(a, [z1 + h * f_bar + 2.0 * h * w * s, z2 + h * w * w * s])


def test_a_step_is_the_implicit_euler_step_of_its_channel_only():
    rng = np.random.default_rng(3)
    n = 3
    for _ in range(50):
        xi = rng.uniform(-5.0, 5.0, 2 * n)
        j = int(rng.integers(n))
        s, f_bar = rng.uniform(-5.0, 5.0, 2)
        w, h = rng.uniform(1.0, 200.0), rng.uniform(1e-3, 2e-2)
        before = xi.copy()
        eso_step(xi, j, n, s, f_bar, w, h)
        np.testing.assert_allclose(xi[[j, j + n]], implicit_euler(before[j], before[j + n], s, f_bar, w, h),
                                   rtol=1e-12, atol=1e-12)
        others = [i for i in range(2 * n) if i not in (j, j + n)]
        np.testing.assert_array_equal(xi[others], before[others])


def test_the_error_decays_by_the_double_pole_one_over_one_plus_h_w():
    """A constant disturbance d and s = its exact integral: the estimate errors e = (z1 - s, z2 - d)
    follow e+ = A^-1 e, the implicit step's error map, whose double eigenvalue is 1 / (1 + h w)."""
    w, h, d = 40.0, 0.005, 1.5
    eso = LinearESO(1, w, h)
    eso.reset(np.array([0.0]))
    errs = []
    for k in range(1, 200):
        z1, z2 = eso.update(np.array([d * h * k]), np.array([0.0]))
        errs.append((z1[0] - d * h * k, z2[0] - d))
    # s+ = s + h d: e1+ = e1 + h e2+ - 2 h w e1+, e2+ = e2 - h w^2 e1+, so A e+ = e.
    m = np.linalg.inv(np.array([[1.0 + 2.0 * h * w, -h], [h * w * w, 1.0]]))
    np.testing.assert_allclose(np.linalg.eigvals(m), [1.0 / (1.0 + h * w)] * 2, rtol=1e-6)
    for e, e_next in itertools.pairwise(errs):
        np.testing.assert_allclose(e_next, m @ e, rtol=1e-9, atol=1e-12)
    assert errs[0] == pytest.approx(m @ (0.0, -d))


def test_reset_and_update():
    eso = LinearESO(3, 30.0, 0.01)
    assert eso.xi.shape == (6,)  # z1 and z2 of each channel
    eso.xi[:] = 9.0
    eso.reset(np.array([1.0, -2.0, 0.5]))
    np.testing.assert_array_equal(eso.xi, [1.0, -2.0, 0.5, 0.0, 0.0, 0.0])  # z1 at the measurement, z2 at 0
    s, f_bar = np.array([1.5, -2.5, 0.25]), np.array([0.2, 0.0, -1.0])
    z1, z2 = eso.update(s, f_bar)
    assert z1.shape == z2.shape == (3,)
    for j in range(3):
        exp = implicit_euler([1.0, -2.0, 0.5][j], 0.0, s[j], f_bar[j], 30.0, 0.01)
        assert (z1[j], z2[j]) == pytest.approx(tuple(exp), rel=1e-12)
    state = eso.xi.copy()
    z1[:], z2[:] = 0.0, 0.0  # copies: the observer's state is its own
    np.testing.assert_array_equal(eso.xi, state)


@pytest.mark.parametrize("omega, h", [(0.0, 0.01), (-1.0, 0.01), (math.nan, 0.01), (10.0, 0.0), (10.0, -0.01),
                                      (10.0, math.nan)])
def test_needs_a_positive_bandwidth_and_period(omega, h):
    with pytest.raises(ValueError):
        LinearESO(1, omega, h)


def test_any_positive_bandwidth_and_period_will_do():
    eso = LinearESO(1, 0.5, 1e-4)  # below 1 both
    assert (eso.omega, eso.h) == (0.5, 1e-4)
