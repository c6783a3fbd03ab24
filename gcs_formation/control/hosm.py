"""Super-twisting HOSM disturbance estimator (Eq. 49-51, Moreno and Osorio 2008), per channel.

    dxi1/dt = -l1 |xi1 - s|^(1/2) sign(xi1 - s) + xi2 + f_bar
    dxi2/dt = -l2 sign(xi1 - s)

xi1 tracks the measured velocity-level state s, xi2 the lumped disturbance delta in
ds/dt = f_bar + delta. Discretised with implicit Euler (closed form, SPEC 5): forward Euler makes
xi2 chatter with amplitude about l2 h, which the rate loop would turn into rotor chatter.
"""

from __future__ import annotations

import math

import numpy as np

from mavlink_dialect.compiled import kernel


@kernel
def hosm_step(xi: np.ndarray, j: int, n: int, s: float, f_bar: float, l1: float, l2: float, h: float) -> None:
    """One implicit-Euler step of channel j; xi1 at xi[j], xi2 at xi[j + n]."""
    xi1, xi2 = xi[j], xi[j + n]
    p = xi1 + h * (xi2 + f_bar) - s
    if abs(p) <= h * h * l2:
        # Inside the discrete sliding set: xi1 lands on s exactly, xi2 absorbs the rest.
        xi[j] = s
        xi[j + n] = xi2 - p / h
    else:
        sg = 1.0 if p > 0.0 else -1.0
        r = 0.5 * (-h * l1 + math.sqrt((h * l1) ** 2 + 4.0 * (abs(p) - h * h * l2)))
        xi[j] = s + sg * r * r
        xi[j + n] = xi2 - h * l2 * sg


def gain_condition_holds(l1: float, l2: float, delta_rate_bound: float) -> bool:
    """Eq. 51: finite-time convergence when l1 > 0 and l2 > 3 D + 2 (D / l1)^2, D >= |d delta/dt|."""
    d = delta_rate_bound
    return l1 > 0.0 and l2 > 3.0 * d + 2.0 * (d / l1) ** 2


class SuperTwistingEstimator:
    """A bank of independent channels with the same gains: the estimator as a standalone system.

    Input per update: the measured states s and the nominal model's accelerations f_bar over the
    last step. Output: xi1 (estimate of s) and xi2 (estimate of delta)."""

    def __init__(self, n: int, l1: float, l2: float, h: float) -> None:
        self.n, self.l1, self.l2, self.h = n, l1, l2, h
        self.xi = np.zeros(2 * n)

    def reset(self, s: np.ndarray) -> None:
        self.xi[: self.n] = s
        self.xi[self.n:] = 0.0

    def update(self, s: np.ndarray, f_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        for j in range(self.n):
            hosm_step(self.xi, j, self.n, float(s[j]), float(f_bar[j]), self.l1, self.l2, self.h)
        return self.xi[: self.n].copy(), self.xi[self.n:].copy()
