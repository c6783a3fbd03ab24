"""Dryden turbulence, low-altitude form of MIL-F-8785C, per vehicle, seeded (a wind option beside the
paper's gusts).

Intensity and scale lengths come from the wind speed at 6 m (20 ft, W20) and the altitude h (in feet
inside the formulas, clamped to the specification's 10 to 1000 ft):

    L_w = h,   L_u = L_v = h / (0.177 + 0.000823 h)^1.2
    sigma_w = 0.1 W20,   sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4

and the one-sided power spectral densities (m^2/s^2 per rad/s, over omega >= 0), with V the speed at
which the frozen turbulence passes the vehicle (Taylor's hypothesis; for a vehicle holding station in
the wind, the wind itself: W20, at least 1 m/s):

    Phi_u(w) = sigma_u^2 (2 L_u / (pi V)) / (1 + (L_u w / V)^2)
    Phi_v(w) = sigma_v^2 (L_v / (pi V)) (1 + 3 (L_v w / V)^2) / (1 + (L_v w / V)^2)^2, Phi_w likewise

u lies along the mean wind's direction, v across it (to its left), w up. Each axis is a linear filter
on white noise, discretised exactly (the matrix exponential, Van Loan's covariance) at SAMPLE_S and
started from its stationary distribution; samples are interpolated linearly in time. The samples are a
pure function of (seed, vehicle key, sample index), drawn in blocks on demand, so any query order gives
the same air (lockstep runs stay reproducible, the in-process path and the SITL fly the same air).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mavlink_dialect.compiled import kernel
from sitl_plant.physics.params import vehicle_seeds

FT_M = 0.3048
SAMPLE_S = 0.01
"""Turbulence sample period (s): its spectrum is exact up to 50 Hz, far above what a vehicle feels."""
MIN_SPEED_MPS = 1.0
"""Taylor's speed floor: with no mean wind the field would never pass."""


@dataclass(frozen=True)
class DrydenScales:
    """Intensities (m/s) and scale lengths (m) of the three axes."""

    sigma_u: float
    sigma_v: float
    sigma_w: float
    length_u_m: float
    length_v_m: float
    length_w_m: float
    speed_mps: float
    """V: the speed at which the field passes the vehicle."""


def dryden_scales(w20_mps: float, altitude_m: float) -> DrydenScales:
    """MIL-F-8785C low-altitude intensities and scale lengths from the wind at 6 m and the altitude."""
    h_ft = min(max(altitude_m / FT_M, 10.0), 1000.0)
    k = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * w20_mps
    sigma_uv = sigma_w / k**0.4
    l_uv = h_ft / k**1.2 * FT_M
    return DrydenScales(sigma_uv, sigma_uv, sigma_w, l_uv, l_uv, h_ft * FT_M, max(w20_mps, MIN_SPEED_MPS))


def dryden_psd(axis: str, omega_radps: np.ndarray, scales: DrydenScales) -> np.ndarray:
    """The specification's one-sided PSD of axis 'u', 'v' or 'w' at omega (rad/s)."""
    sigma, length = {"u": (scales.sigma_u, scales.length_u_m), "v": (scales.sigma_v, scales.length_v_m),
                     "w": (scales.sigma_w, scales.length_w_m)}[axis]
    x = length * np.asarray(omega_radps, dtype=np.float64) / scales.speed_mps
    if axis == "u":
        return sigma**2 * (2.0 * length / (math.pi * scales.speed_mps)) / (1.0 + x * x)
    return sigma**2 * (length / (math.pi * scales.speed_mps)) * (1.0 + 3.0 * x * x) / (1.0 + x * x) ** 2


def _filters(scales: DrydenScales, dt: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per axis (A_d, chol(Q_d), C, chol(stationary covariance)) of the 2-state filter sqrt(pi) H(s),
    driven by white noise of unit intensity: its output's variance is the integral of Phi."""
    from scipy.linalg import cholesky, expm, solve_discrete_lyapunov  # here: 0.2 s off every process start
    out = []
    v = scales.speed_mps
    for axis, sigma, length in (("u", scales.sigma_u, scales.length_u_m), ("v", scales.sigma_v, scales.length_v_m),
                                ("w", scales.sigma_w, scales.length_w_m)):
        T = length / v
        if axis == "u":  # K / (1 + T s), K = sigma sqrt(2 L / V); a second, unused state keeps one kernel
            K = sigma * math.sqrt(2.0 * length / v)
            A = np.array([[-1.0 / T, 0.0], [0.0, -1.0]])
            B = np.array([[K / T], [0.0]])
            C = np.array([1.0, 0.0])
        else:  # K (1 + sqrt(3) T s) / (1 + T s)^2, K = sigma sqrt(L / V)
            K = sigma * math.sqrt(length / v)
            A = np.array([[0.0, 1.0], [-1.0 / T**2, -2.0 / T]])
            B = np.array([[0.0], [1.0]])
            C = np.array([K / T**2, K * math.sqrt(3.0) / T])
        n = A.shape[0]
        M = np.zeros((2 * n, 2 * n))
        M[:n, :n], M[:n, n:], M[n:, n:] = -A, B @ B.T, A.T
        F = expm(M * dt)
        Ad = F[n:, n:].T
        Qd = Ad @ F[:n, n:]
        Qd = 0.5 * (Qd + Qd.T) + 1e-300 * np.eye(n)
        P = solve_discrete_lyapunov(Ad, Qd)
        out.append((Ad, cholesky(Qd, lower=True), C, cholesky(0.5 * (P + P.T) + 1e-300 * np.eye(n), lower=True)))
    return out


@kernel
def _run_filter(Ad: np.ndarray, Lq: np.ndarray, C: np.ndarray, x: np.ndarray, xi: np.ndarray,
                out: np.ndarray) -> None:
    """out[k] = C x_k, x_{k+1} = Ad x_k + Lq xi[k] (x updated in place: the filter's state carries on)."""
    for k in range(xi.shape[0]):
        out[k] = C[0] * x[0] + C[1] * x[1]
        a = Ad[0, 0] * x[0] + Ad[0, 1] * x[1] + Lq[0, 0] * xi[k, 0] + Lq[0, 1] * xi[k, 1]
        b = Ad[1, 0] * x[0] + Ad[1, 1] * x[1] + Lq[1, 0] * xi[k, 0] + Lq[1, 1] * xi[k, 1]
        x[0], x[1] = a, b


@kernel
def _interpolate(table: np.ndarray, directions: np.ndarray, t: float, dt: float, out: np.ndarray) -> None:
    """Add each vehicle's turbulence at time t (linear between samples), turned from (u, v, w) to ENU."""
    f = max(t, 0.0) / dt
    k = math.floor(f + 1e-9)
    a = f - k
    if a < 0.0:
        a = 0.0
    for i in range(table.shape[0]):
        u = table[i, k, 0] + a * (table[i, k + 1, 0] - table[i, k, 0])
        v = table[i, k, 1] + a * (table[i, k + 1, 1] - table[i, k, 1])
        w = table[i, k, 2] + a * (table[i, k + 1, 2] - table[i, k, 2])
        c, s = math.cos(directions[i]), math.sin(directions[i])
        out[i, 0] += c * u - s * v
        out[i, 1] += s * u + c * v
        out[i, 2] += w


@kernel
def _interpolate_each(table: np.ndarray, directions: np.ndarray, times: np.ndarray, dt: float,
                      out: np.ndarray) -> None:
    for j in range(times.shape[0]):
        _interpolate(table, directions, times[j], dt, out[j])


class DrydenTurbulence:
    """Turbulence for a fleet: per vehicle W20 (m/s, 0 for none), altitude (m) and mean-wind direction
    (rad, ENU from east), seeded per vehicle key (and per vehicle seed, if a list is given)."""

    _BLOCK = 4096

    def __init__(self, w20_mps: list[float], altitude_m: list[float], direction_rad: list[float],
                 seed: int | Sequence[int], keys: list[int], dt: float = SAMPLE_S) -> None:
        self.dt = float(dt)
        self.scales = [dryden_scales(w, h) for w, h in zip(w20_mps, altitude_m, strict=True)]
        self._on = [w > 0.0 for w in w20_mps]
        self._filters = [_filters(s, self.dt) if on else None for s, on in zip(self.scales, self._on, strict=True)]
        self._rngs = [np.random.default_rng([sd, int(k), 0xD7])
                      for sd, k in zip(vehicle_seeds(seed, len(keys)), keys, strict=True)]
        self._directions = np.asarray(direction_rad, dtype=np.float64)
        self._state = []
        for f, rng in zip(self._filters, self._rngs, strict=True):  # stationary start: no transient
            self._state.append(None if f is None else [lc @ rng.standard_normal(2) for _, _, _, lc in f])
        self._table = np.zeros((len(keys), 0, 3))

    def _extend(self, n_samples: int) -> None:
        n0 = self._table.shape[1]
        n = n0
        while n < n_samples:
            n += self._BLOCK
        new = np.zeros((self._table.shape[0], n - n0, 3))
        for i, (f, rng) in enumerate(zip(self._filters, self._rngs, strict=True)):
            if f is None:
                continue
            xi = rng.standard_normal((3, n - n0, 2))
            for axis in range(3):
                Ad, Lq, C, _ = f[axis]
                _run_filter(Ad, Lq, C, self._state[i][axis], xi[axis], new[i, :, axis])
        self._table = np.concatenate([self._table, new], axis=1)

    def _cover(self, t_s: float) -> None:
        """Draw the samples up to the one after time t_s."""
        need = math.floor(max(t_s, 0.0) / self.dt + 1e-9) + 2
        if need > self._table.shape[1]:
            self._extend(need)

    def add_to(self, t_s: float, wind_enu: np.ndarray) -> np.ndarray:
        """wind_enu (N, 3) plus each vehicle's turbulence at t_s (in place; returned)."""
        self._cover(float(t_s))
        _interpolate(self._table, self._directions, float(t_s), self.dt, wind_enu)
        return wind_enu

    def add_to_each(self, times_s: np.ndarray, winds_enu: np.ndarray) -> np.ndarray:
        """`add_to` at each time: winds_enu (T, N, 3), in place; returned."""
        if len(times_s):
            self._cover(float(np.max(times_s)))
            _interpolate_each(self._table, self._directions, np.ascontiguousarray(times_s, dtype=np.float64),
                              self.dt, winds_enu)
        return winds_enu
