"""The HOSM estimator alone (Eq. 49-51), with its implicit discretisation (SPEC 5)."""

import math

import numpy as np
import pytest

from gcs_formation.control.gains import Gains
from gcs_formation.control.hosm import SuperTwistingEstimator, gain_condition_holds


def _run(l1: float, l2: float, h: float, t_end: float, delta, f_bar=lambda t: math.cos(3 * t)):
    """Exact channel ds/dt = f_bar(t) + delta(t), sampled every h; the estimator sees s and f_bar."""
    est = SuperTwistingEstimator(1, l1, l2, h)
    s = 0.0
    est.reset(np.array([s]))
    ts, err2, err1 = [], [], []
    n = round(t_end / h)
    for k in range(1, n + 1):
        t0, t1 = (k - 1) * h, k * h
        # Integrate the true channel over the step with a fine midpoint rule.
        for j in range(20):
            tm = t0 + (j + 0.5) * h / 20
            s += h / 20 * (f_bar(tm) + delta(tm))
        xi1, xi2 = est.update(np.array([s]), np.array([f_bar(t1)]))
        ts.append(t1)
        err1.append(xi1[0] - s)
        err2.append(xi2[0] - delta(t1))
    return np.array(ts), np.array(err1), np.array(err2)


def test_estimator_converges_in_finite_time_on_a_known_disturbance():
    delta = lambda t: 2.0 + math.sin(t)  # noqa: E731 - |d delta/dt| <= 1
    assert gain_condition_holds(8.0, 60.0, 1.0)
    ts, e1, e2 = _run(8.0, 60.0, 0.002, 6.0, delta)
    # Finite time: after some t_c, the error stays inside a band set by h, not decaying slowly.
    inside = np.abs(e2) < 0.02
    first = np.argmax(inside & np.flip(np.cumprod(np.flip(inside)).astype(bool)))
    assert ts[first] < 1.5, f"xi2 entered the band only at {ts[first]:.2f} s"
    assert np.max(np.abs(e2[ts > 2.0])) < 0.02
    assert np.max(np.abs(e1[ts > 2.0])) < 1e-6  # xi1 sits on the measurement (discrete sliding set)


def test_implicit_discretisation_does_not_chatter():
    """Forward Euler chatters with amplitude ~ l2 h; the implicit form stays within a tiny band."""
    delta = lambda t: 1.0  # noqa: E731
    _, _, e2 = _run(30.0, 1500.0, 0.002, 2.0, delta, f_bar=lambda t: 0.0)
    assert np.std(e2[-500:]) < 1e-6
    assert 1500.0 * 0.002 > 1.0  # the forward-Euler chatter this replaces would be ~3 units


def test_wrong_sign_model_is_absorbed_into_delta():
    """xi2 estimates whatever the nominal model misses, here a constant bias."""
    _, _, e2 = _run(8.0, 60.0, 0.002, 3.0, lambda t: -4.0, f_bar=lambda t: 0.5)
    assert abs(e2[-1]) < 1e-3


def test_gain_condition_eq51():
    assert gain_condition_holds(8.0, 60.0, 10.0)  # 3*10 + 2*(10/8)^2 = 33.1 < 60
    assert not gain_condition_holds(8.0, 30.0, 10.0)
    assert not gain_condition_holds(0.0, 60.0, 1.0)
    assert Gains().hosm_violations() == []
    bad = Gains(hosm_l2=(20.0, 60.0, 60.0, 1500.0, 1500.0, 1500.0))
    (msg,) = bad.hosm_violations()
    assert "HOSM x" in msg and "Eq. 51" in msg


@pytest.mark.parametrize("field,value", [("pos_k", (1.0, -1.0, 1.0)), ("hosm_l1", (1.0,) * 5),
                                         ("tilt_max_deg", 95.0), ("rate_k", (1.0, float("nan"), 1.0))])
def test_gains_validation(field, value):
    with pytest.raises(ValueError, match=field):
        Gains(**{field: value})
