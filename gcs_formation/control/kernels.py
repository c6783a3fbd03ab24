"""Small compiled helpers the controllers share: integrators with hold, clamps and norm limits."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from gcs_formation.control.outputs import M_CUT, M_THRSAT, M_TILTSAT


@njit(cache=True)
def integrate(mem: np.ndarray, i: int, e: float, h: float, hold: bool) -> float:
    if not hold:
        mem[i] += e * h
    return mem[i]


@njit(cache=True)
def limit_norm(v: np.ndarray, vmax: float) -> tuple[np.ndarray, bool]:
    n = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
    if n > vmax:
        return v * (vmax / n), True
    return v, False


@njit(cache=True)
def clamp(x: float, lo: float, hi: float) -> tuple[float, bool]:
    if x < lo:
        return lo, True
    if x > hi:
        return hi, True
    return x, False


@njit(cache=True)
def saturated_before(mem: np.ndarray) -> bool:
    return mem[M_CUT] > 0.5 or mem[M_TILTSAT] > 0.5 or mem[M_THRSAT] > 0.5
