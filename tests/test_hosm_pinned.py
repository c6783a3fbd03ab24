"""The super-twisting estimator's discrete update pinned to its definition (SPEC 5, issue 19).

`test_hosm.py` checks the closed loop with tolerant bands; here the one-step closed form of the
implicit-Euler discretisation is checked exactly, and the transient's rate against the gains."""

import math

import numpy as np
import pytest

from gcs_formation.control.hosm import SuperTwistingEstimator, gain_condition_holds, hosm_step


def _closed_form(xi1: float, xi2: float, s: float, f_bar: float, l1: float, l2: float, h: float):
    """SPEC 5, written out independently of the module."""
    p = xi1 + h * (xi2 + f_bar) - s
    if abs(p) <= h * h * l2:
        return s, xi2 - p / h
    r = (-h * l1 + math.sqrt((h * l1) ** 2 + 4.0 * (abs(p) - h * h * l2))) / 2.0
    return s + math.copysign(1.0, p) * r * r, xi2 - h * l2 * math.copysign(1.0, p)


def _step(xi1: float, xi2: float, s: float, f_bar: float, l1: float, l2: float, h: float):
    xi = np.array([9.0, xi1, 7.0, xi2])  # channel 1 of 2: xi1 at [1], xi2 at [3]
    hosm_step(xi, 1, 2, s, f_bar, l1, l2, h)
    assert xi[0] == 9.0 and xi[2] == 7.0  # the other channel untouched
    return float(xi[1]), float(xi[3])


CASES = [
    # (xi1, xi2, s, f_bar, l1, l2, h): outside the sliding set, both signs, and inside it.
    (0.0, 0.0, 1.0, 0.0, 8.0, 60.0, 0.002),
    (0.5, -0.3, -2.0, 0.7, 8.0, 60.0, 0.002),
    (1.0, 2.0, 0.2, -1.0, 30.0, 1500.0, 0.002),
    (0.0, 1.0, 0.0, 0.0, 5.0, 40.0, 0.01),  # p = 0.01 > h^2 l2 = 0.004
    (0.0, 0.1, 0.0, 0.0, 5.0, 40.0, 0.01),  # p = 0.001 <= 0.004: inside
    (0.0, -0.2, 0.001, 0.05, 5.0, 40.0, 0.01),  # p = -0.0025: inside, negative
    (3.0, 0.0, 0.0, 0.0, 2.0, 10.0, 0.05),  # large p, l1 h = 0.1
]


@pytest.mark.parametrize("case", CASES)
def test_one_step_equals_the_implicit_closed_form(case):
    got = _step(*case)
    want = _closed_form(*case)
    assert got == pytest.approx(want, rel=1e-12, abs=1e-15)


def test_closed_form_values_by_hand():
    # p = 1 - 0 = -1 (s = 1): r = (-0.5 + sqrt(0.25 + 4 (1 - 0.01))) / 2 with h = 0.05, l1 = 10, l2 = 4.
    h, l1, l2 = 0.05, 10.0, 4.0
    r = (-0.5 + math.sqrt(0.25 + 4.0 * (1.0 - 0.01))) / 2.0
    xi1, xi2 = _step(0.0, 0.0, 1.0, 0.0, l1, l2, h)
    assert xi1 == pytest.approx(1.0 - r * r, rel=1e-13)
    assert xi2 == pytest.approx(h * l2, rel=1e-13)  # + h l2 for p < 0
    # And it solves the implicit equation: xi1+ = xi1 + h(-l1 sqrt|e+| sign e+ + xi2+ + f_bar), e+ = xi1+ - s.
    e = xi1 - 1.0
    assert xi1 == pytest.approx(0.0 + h * (-l1 * math.sqrt(abs(e)) * math.copysign(1.0, e) + xi2), abs=1e-12)


def test_sliding_set_threshold_is_h_squared_l2():
    h, l2, l1 = 0.01, 40.0, 5.0
    thr = h * h * l2
    # Just inside: xi1 lands on s, xi2 absorbs p / h (which may exceed h l2 in magnitude only outside).
    xi1, xi2 = _step(thr * (1 - 1e-9), 0.0, 0.0, 0.0, l1, l2, h)
    assert xi1 == 0.0 and xi2 == pytest.approx(-thr / h)
    # Just outside: xi1 off s by r^2 > 0, xi2 moves by exactly h l2.
    xi1, xi2 = _step(thr * 1.5, 0.0, 0.0, 0.0, l1, l2, h)
    assert xi1 > 0.0 and xi2 == pytest.approx(-h * l2, rel=1e-14)
    r = (-h * l1 + math.sqrt((h * l1) ** 2 + 4.0 * 0.5 * thr)) / 2.0
    assert xi1 == pytest.approx(r * r, rel=1e-12)


@pytest.mark.parametrize("l2", [10.0, 60.0, 1500.0])
def test_second_state_moves_at_most_h_l2_per_step(l2):
    """The discontinuous term: |xi2+ - xi2| <= h l2 every step, with equality outside the sliding set."""
    h, l1 = 0.002, 8.0
    rng = np.random.default_rng(int(l2))
    outside = 0
    for _ in range(400):
        xi1, xi2, s, fb = rng.normal(0.0, 0.05, 4) * rng.choice([0.01, 1.0, 100.0])
        _, new2 = _step(xi1, xi2, s, fb, l1, l2, h)
        assert abs(new2 - xi2) <= h * l2 * (1 + 1e-12)
        p = xi1 + h * (xi2 + fb) - s
        if abs(p) > h * h * l2:
            outside += 1
            assert abs(new2 - xi2) == pytest.approx(h * l2, rel=1e-12)
    assert outside > 50


def test_bank_update_runs_every_channel_with_its_inputs():
    est = SuperTwistingEstimator(3, 8.0, 60.0, 0.002)
    est.reset(np.array([1.0, 2.0, 3.0]))
    assert np.array_equal(est.xi, [1.0, 2.0, 3.0, 0.0, 0.0, 0.0])
    s, fb = np.array([1.5, 2.0, 2.0]), np.array([0.0, 3.0, -1.0])
    xi1, xi2 = est.update(s, fb)
    for j in range(3):
        assert (xi1[j], xi2[j]) == pytest.approx(_closed_form(float(j + 1), 0.0, s[j], fb[j], 8.0, 60.0, 0.002))
    xi1[0] = 99.0  # the returned arrays are copies
    assert est.xi[0] != 99.0


def _transient(l1: float, l2: float, delta: float = 10.0, h: float = 0.002, t_end: float = 6.0) -> float:
    """Time until xi2 is within 1 % of a constant disturbance and stays there (ds/dt = delta, f_bar = 0)."""
    est = SuperTwistingEstimator(1, l1, l2, h)
    est.reset(np.array([0.0]))
    n = round(t_end / h)
    err = np.empty(n)
    for k in range(n):
        _, xi2 = est.update(np.array([delta * (k + 1) * h]), np.array([0.0]))
        err[k] = abs(xi2[0] - delta)
    bad = np.nonzero(err > 0.01 * delta)[0]
    assert len(bad) < n, "never converged"
    return (bad[-1] + 1) * h if len(bad) else 0.0


def test_convergence_rate_depends_on_the_gains():
    """The transient is l2-limited: xi2 rises at most l2 per second, so with delta = 10 it needs at
    least 10 / l2 s; larger gains converge faster (values measured with h = 2 ms, pinned to 2 steps)."""
    times = {g: _transient(*g) for g in [(4.0, 8.0), (8.0, 60.0), (30.0, 1500.0), (1.0, 60.0), (8.0, 30.0),
                                         (16.0, 60.0)]}
    for (_, l2), t in times.items():
        assert t >= 10.0 / l2
    want = {(4.0, 8.0): 1.704, (8.0, 60.0): 0.29, (30.0, 1500.0): 0.01, (1.0, 60.0): 1.606, (8.0, 30.0): 0.44,
            (16.0, 60.0): 0.176}
    for g, t in times.items():
        assert t == pytest.approx(want[g], abs=0.0041), g
    # l1 matters at a fixed l2 (too small oscillates, larger damps), and l2 at a fixed l1.
    assert times[(1.0, 60.0)] > times[(8.0, 60.0)] > times[(16.0, 60.0)]
    assert times[(8.0, 30.0)] > times[(8.0, 60.0)]


@pytest.mark.parametrize("l1,l2,d,holds", [
    (8.0, 33.125, 10.0, False),  # exactly 3 D + 2 (D / l1)^2 = 30 + 3.125: strict
    (8.0, 33.126, 10.0, True),
    (8.0, 10.0, 10.0, False),
    (1.0, 14.0, 2.0, False),  # 6 + 2 * 4
    (1.0, 14.001, 2.0, True),
    (0.5, 8.001, 1.0, False),  # 3 + 2 * 4 = 11
    (0.5, 11.001, 1.0, True),
    (4.0, 3.2, 1.0, True),  # 3 + 2/16 = 3.125
    (4.0, 3.12, 1.0, False),
    (-1.0, 100.0, 1.0, False),  # l1 must be > 0
    (0.0, 100.0, 0.0, False),
    (1e-3, 1.0, 0.0, True),  # D = 0: any l1 > 0 and l2 > 0
])
def test_gain_condition_eq51_at_its_boundary(l1, l2, d, holds):
    assert gain_condition_holds(l1, l2, d) is holds
