"""Linear extended state observer (ESO, the active-disturbance-rejection family), per channel.

For a channel ds/dt = f_bar + delta, with s the measured velocity-level state and f_bar the nominal
model's acceleration under the applied input (the same input as the HOSM estimator):

    dz1/dt = z2 + f_bar + 2 w (s - z1)
    dz2/dt = w^2 (s - z1)

z1 tracks s and z2 the lumped disturbance delta; both error poles sit at -w (the bandwidth omega_o).
Discretised with implicit Euler, like the HOSM (SPEC 5): with s the new measurement and
p = z1 + h (z2 + f_bar) - s, the step has the closed form

    z1 <- s + p / (1 + h w)^2,      z2 <- z2 - h w^2 p / (1 + h w)^2

whose error poles are 1 / (1 + h w), inside the unit circle for every w and h (forward Euler needs
h w < 1 and rings near it).
"""

from __future__ import annotations

import numpy as np

from mavlink_dialect.compiled import kernel


@kernel
def eso_step(xi: np.ndarray, j: int, n: int, s: float, f_bar: float, omega: float, h: float) -> None:
    """One implicit-Euler step of channel j; z1 at xi[j], z2 at xi[j + n] (the HOSM's layout)."""
    p = xi[j] + h * (xi[j + n] + f_bar) - s
    d = (1.0 + h * omega) ** 2
    xi[j] = s + p / d
    xi[j + n] = xi[j + n] - h * omega * omega * p / d


class LinearESO:
    """A bank of independent channels with one bandwidth: the observer as a standalone system."""

    def __init__(self, n: int, omega: float, h: float) -> None:
        if not omega > 0.0 or not h > 0.0:
            raise ValueError(f"need omega > 0 and h > 0, got {omega}, {h}")
        self.n, self.omega, self.h = n, omega, h
        self.xi = np.zeros(2 * n)

    def reset(self, s: np.ndarray) -> None:
        self.xi[: self.n] = s
        self.xi[self.n:] = 0.0

    def update(self, s: np.ndarray, f_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        for j in range(self.n):
            eso_step(self.xi, j, self.n, float(s[j]), float(f_bar[j]), self.omega, self.h)
        return self.xi[: self.n].copy(), self.xi[self.n:].copy()
