"""Filtered numerical derivatives (SPEC 5a): a critically damped second-order filter per signal.

    y'' = w^2 (u - y) - 2 w y'

y follows u with two poles at -w; y' is the derivative estimate. Semi-implicit Euler at the
control period h is stable and accurate while w h << 1 (here at most 0.04).
"""

from __future__ import annotations

import numpy as np

from mavlink_dialect.compiled import kernel


@kernel
def filter2_step(mem: np.ndarray, i: int, u: float, omega: float, h: float) -> float:
    """Advance the filter whose (y, y') live at mem[i], mem[i + 1]; returns the derivative y'."""
    y, dy = mem[i], mem[i + 1]
    dy += h * (omega * omega * (u - y) - 2.0 * omega * dy)
    y += h * dy
    mem[i], mem[i + 1] = y, dy
    return dy


@kernel
def filter2_reset(mem: np.ndarray, i: int, u: float) -> None:
    """Start at rest on u: no derivative kick from the first sample."""
    mem[i], mem[i + 1] = u, 0.0
