"""Wind models and the source interface the plant reads (SPEC section 3).

A wind source is anything with `wind_enu(t_s, pos_enu) -> (N, 3)`: the wind at simulated time t_s
for N vehicles at world positions pos_enu (N, 3). Everything is defined against simulated time, so
lockstep runs are deterministic whatever feeds the wind (a config, a Zenoh broadcast).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from mavlink_dialect.compiled import kernel
from sitl_plant.physics.params import vehicle_seeds
from sitl_plant.physics.turbulence import DrydenTurbulence


@runtime_checkable
class WindSource(Protocol):
    """What the plant reads the wind from. Implementations: `NoWind`, `PaperWind`, and the bus's
    `sitl_plant.bus.wind_source.ZenohWind`; `tests/test_interfaces.py` holds each to it."""

    def wind_enu(self, t_s: float, pos_enu: np.ndarray) -> np.ndarray:
        """Wind velocity (m/s, world ENU) per vehicle, shape (N, 3)."""
        ...


@dataclass(frozen=True)
class WindParams:
    """The paper's gusty horizontal wind for one vehicle (SPEC 3).

    V_w(t) = V_w0 (1 + speed_variation sin(omega t)), beta(t) = beta0 (1 + direction_variation
    sin(omega t)), plus uniform noise of amplitude noise_mps drawn afresh every noise_period_s.
    Direction is the angle of the wind's velocity vector from world x (east), counter-clockwise.
    """

    speed_mps: float = 0.0
    direction_rad: float = 0.0
    omega_radps: float = 0.1
    speed_variation: float = 0.1
    direction_variation: float = 0.2
    noise_mps: float = 0.025
    noise_period_s: float = 0.01
    vertical_mps: float = 0.0
    """Constant vertical component (the paper's future work), off by default."""
    constant_direction: bool = False
    """Read the paper's cos(beta0 + dbeta0) literally: a constant offset instead of a sinusoid."""
    turbulence_w20_mps: float = 0.0
    """Dryden turbulence (`turbulence.py`) of a wind of this speed at 6 m (20 ft); 0: none (the paper)."""
    turbulence_altitude_m: float = 10.0
    """The altitude that sets the turbulence's scale lengths (MIL-F-8785C: 3 to 300 m)."""

    def __post_init__(self) -> None:
        for name in ("speed_mps", "direction_rad", "omega_radps", "speed_variation", "direction_variation",
                     "noise_mps", "noise_period_s", "vertical_mps", "turbulence_w20_mps", "turbulence_altitude_m"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"wind {name} must be a finite number, got {v!r}")
        if self.speed_mps < 0.0 or self.noise_mps < 0.0 or self.turbulence_w20_mps < 0.0:
            raise ValueError("wind speed_mps, noise_mps and turbulence_w20_mps must be >= 0")
        if self.turbulence_altitude_m <= 0.0:
            raise ValueError("wind turbulence_altitude_m must be > 0")
        if self.noise_period_s <= 0.0:
            raise ValueError("wind noise_period_s must be > 0")


@runtime_checkable
class PureWind(WindSource, Protocol):
    """A wind source that is a pure function of time (not of position, nor of the order of queries): the
    plant may then ask it for a whole stretch of steps at once, in one compiled call."""

    def winds_at(self, times_s: np.ndarray) -> np.ndarray:
        """(T, N, 3): `wind_enu(t)` at each of the times, bit for bit."""
        ...


class NoWind:
    """Still air."""

    def wind_enu(self, t_s: float, pos_enu: np.ndarray) -> np.ndarray:
        return np.zeros((len(pos_enu), 3))


def _noise_bin(t: float, period: float) -> int:
    """The noise bin of time t. Small epsilon: t = k * period must land in bin k despite float rounding."""
    return math.floor(max(t, 0.0) / period + 1e-9)


_noise_bin_compiled = kernel(_noise_bin)


@kernel
def _paper_wind(t: float, table: np.ndarray, noise: np.ndarray) -> np.ndarray:
    out = np.empty((table.shape[0], 3))
    for i in range(table.shape[0]):
        v0, b0, om, dv, db, amp, period, vz, const = table[i]
        b = _noise_bin_compiled(t, period)
        s = math.sin(om * t)
        speed = v0 * (1.0 + dv * s)
        # constant_direction: the paper's literal beta0 + dbeta0; the speed still varies (its V_w(t)).
        beta = b0 * (1.0 + db * (1.0 if const > 0.5 else s))
        out[i, 0] = speed * math.cos(beta) + amp * noise[i, b, 0]
        out[i, 1] = speed * math.sin(beta) + amp * noise[i, b, 1]
        out[i, 2] = vz
    return out


@kernel
def _paper_winds(times: np.ndarray, table: np.ndarray, noise: np.ndarray) -> np.ndarray:
    out = np.empty((times.shape[0], table.shape[0], 3))
    for j in range(times.shape[0]):
        out[j] = _paper_wind(times[j], table, noise)
    return out


class PaperWind:
    """The paper's wind for a fleet, one `WindParams` per vehicle, noise seeded per vehicle.

    The noise is a pure function of (seed, vehicle key, time bin): a table drawn in order and
    extended on demand, so any query order gives the same wind. The key defaults to the vehicle's
    index; give the system ids as keys so that a vehicle gets the same gusts whichever process
    hosts it (the in-process path and the SITL then fly the same air). The seed may also be given
    per vehicle: a batch of runs flown as one fleet (`simulate.simulate_batch`) then gives each run's
    vehicles the air they fly alone.
    """

    _BLOCK = 2048

    def __init__(self, params: list[WindParams], seed: int | Sequence[int] = 0,
                 keys: list[int] | None = None) -> None:
        self.params = list(params)
        self.seeds = vehicle_seeds(seed, len(self.params))
        self.keys = list(keys) if keys is not None else list(range(len(self.params)))
        if len(self.keys) != len(self.params):
            raise ValueError("one noise key per vehicle")
        self._table = np.array([(w.speed_mps, w.direction_rad, w.omega_radps, w.speed_variation,
                                 w.direction_variation, w.noise_mps, w.noise_period_s, w.vertical_mps,
                                 float(w.constant_direction)) for w in self.params]).reshape(-1, 9)
        self._shortest = float(self._table[:, 6].min()) if len(self.params) else 1.0
        """The shortest noise period: the latest bin (`_noise_bin` is monotonic in the period)."""
        self._rngs = [np.random.default_rng([sd, k]) for sd, k in zip(self.seeds, self.keys, strict=True)]
        self._noise = np.zeros((len(self.params), 0, 2))
        self._turbulence = (DrydenTurbulence([w.turbulence_w20_mps for w in self.params],
                                             [w.turbulence_altitude_m for w in self.params],
                                             [w.direction_rad for w in self.params], self.seeds, self.keys)
                            if any(w.turbulence_w20_mps > 0.0 for w in self.params) else None)
        """Dryden turbulence on top of the gusts, where a vehicle asks for it (none in the paper)."""

    def _extend(self, n_bins: int) -> None:
        n = self._noise.shape[1]
        while n < n_bins:
            n += self._BLOCK
        new = np.stack([rng.uniform(-1.0, 1.0, size=(n - self._noise.shape[1], 2)) for rng in self._rngs])
        self._noise = np.concatenate([self._noise, new], axis=1)

    def _cover(self, t_s: float) -> None:
        """Draw the noise up to time t_s's bin."""
        last = _noise_bin(t_s, self._shortest)
        if last >= self._noise.shape[1]:
            self._extend(last + 1)

    def wind_enu(self, t_s: float, pos_enu: np.ndarray) -> np.ndarray:
        if not len(self.params):
            return np.zeros((0, 3))
        self._cover(float(t_s))
        out = _paper_wind(float(t_s), self._table, self._noise)
        return out if self._turbulence is None else self._turbulence.add_to(float(t_s), out)

    def winds_at(self, times_s: np.ndarray) -> np.ndarray:
        """`wind_enu` at each of these times (the plant's steps' stage times), one compiled call."""
        times = np.ascontiguousarray(times_s, dtype=np.float64)
        if not len(self.params) or not len(times):
            return np.zeros((len(times), len(self.params), 3))
        self._cover(float(times.max()))
        out = _paper_winds(times, self._table, self._noise)
        return out if self._turbulence is None else self._turbulence.add_to_each(times, out)
