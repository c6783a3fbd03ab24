"""The vehicle's sensors (issue 17): what the ground station measures of the true state.

A measurement row per vehicle has the controller's layout, the plant's `state[:, :12]`:

    0:3  pos_enu_m    3:6  vel_enu_mps    6:9  euler_rad (roll, pitch, yaw)    9:12  omega_flu_radps

plus, for the log only, the true acceleration `accel_enu` (m/s², 3 columns) through the same chain.
Each of the 15 channels goes through, in this order:

1. white noise, N(0, std) afresh every sample;
2. a bias: a constant drawn once per run from N(0, bias std), plus a random walk of intensity sigma
   per sqrt(s), bias += sigma sqrt(period) N(0, 1) each sample (so its variance is sigma² t);
3. quantisation to the nearest multiple of a step (0: none); then the yaw is wrapped to (-pi, pi];
4. delay and drops: the measurement taken at one sample is delivered `delay_s` (+ jitter) later; a
   dropped or a late sample leaves the station with the last delivered row.

Every random number is a pure function of (seed, vehicle key, sample index), the sample index being
round(t_s / period_s): a vehicle gets the same noise whichever process hosts it, alone or in any
fleet, and whatever time the calls start at. A vehicle whose parameters are all zero (`off`) is
the identity, bit for bit, and costs nothing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from mavlink_dialect.frames import wrap_pi_core
from sitl_plant.physics.params import vehicle_seeds

N_MEAS = 12
"""Columns of a measurement row (the controller's layout)."""
N_CH = 15
"""Channels the sensors process: the 12 measured ones and the 3 of accel_enu."""
YAW = 8
"""The yaw column, wrapped to (-pi, pi]."""
QUANTITIES = ("pos", "vel", "att", "rate", "accel")
"""The five 3-channel quantities, in column order."""
_SEED_TAG = 0x5E
"""Third seed word: the sensors' streams differ from the wind's ([seed, key]) of the same vehicle."""
_EPS = 1e-5
"""Slack on delay / period: a delay of exactly k periods must be k samples despite rounding, float32's
too (a SITL vehicle's SIM_SNS_DELAY of 0.004 s arrives as 0.0040000002 s: 2.0000001 periods)."""


@dataclass(frozen=True)
class SensorParams:
    """One vehicle's sensor errors, per quantity (each applies to its 3 channels alike).

    Every field is a finite number >= 0 (drop_prob also <= 1); all zero (the default) is a perfect
    sensor (`off`)."""

    pos_std_m: float = 0.0
    """White noise standard deviations, per sample."""
    vel_std_mps: float = 0.0
    att_std_rad: float = 0.0
    rate_std_radps: float = 0.0
    accel_std_mps2: float = 0.0
    pos_bias_m: float = 0.0
    """Standard deviations of the constant biases, drawn once per run and channel."""
    vel_bias_mps: float = 0.0
    att_bias_rad: float = 0.0
    rate_bias_radps: float = 0.0
    accel_bias_mps2: float = 0.0
    pos_walk_m_per_sqrt_s: float = 0.0
    """Random-walk intensities of the biases: the bias's std grows as sigma sqrt(t)."""
    vel_walk_mps_per_sqrt_s: float = 0.0
    att_walk_rad_per_sqrt_s: float = 0.0
    rate_walk_radps_per_sqrt_s: float = 0.0
    accel_walk_mps2_per_sqrt_s: float = 0.0
    pos_quant_m: float = 0.0
    """Quantisation steps: a measurement is rounded to the nearest multiple; 0: none."""
    vel_quant_mps: float = 0.0
    att_quant_rad: float = 0.0
    rate_quant_radps: float = 0.0
    accel_quant_mps2: float = 0.0
    delay_s: float = 0.0
    """Fixed transport delay, rounded up to whole sample periods (see `Sensors`)."""
    delay_jitter_s: float = 0.0
    """Extra delay per sample, uniform on [0, delay_jitter_s]; never makes time go back."""
    drop_prob: float = 0.0
    """Probability that a sample is lost (the station keeps the last delivered row)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            # bool is an int in Python; `true` where a number belongs is a mistake worth naming.
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{f.name}: must be a finite number, got {v!r}")
            if v < 0.0:
                raise ValueError(f"{f.name}: must be >= 0, got {v!r}")
        if self.drop_prob > 1.0:
            raise ValueError(f"drop_prob: must be <= 1, got {self.drop_prob!r}")

    @property
    def off(self) -> bool:
        """A perfect sensor: every field zero, the measurement is the truth bit for bit."""
        return all(getattr(self, f.name) == 0.0 for f in fields(self))

    def per_channel(self, kind: str) -> np.ndarray:
        """(15,) one kind of field ("std", "bias", "walk", "quant") spread over the channels."""
        names = {f.name.split("_")[0]: f.name for f in fields(self) if f.name.split("_")[1] == kind}
        return np.repeat([float(getattr(self, names[q])) for q in QUANTITIES], 3)


def delay_samples(delay_s: np.ndarray | float, period_s: float) -> np.ndarray:
    """Whole samples of delay: the newest sample at or before t - delay, i.e. the delay rounded UP to
    whole periods (a measurement never arrives sooner than its delay); exact multiples stay."""
    return np.maximum(np.ceil(np.asarray(delay_s, dtype=np.float64) / period_s - _EPS), 0.0).astype(np.int64)


class Sensors:
    """The sensors of a fleet of N vehicles, one `SensorParams` each (they may differ, some `off`).

    Call `measure` (or `measure_with_accel`) once per sample, at t_s = n * period_s with n increasing.
    The sample index is n = round(t_s / period_s): the draws and the bias walk are counted in it, so a
    run that starts late gets the draws of its sample times. A skipped sample is taken as the last one
    (held: nothing newer was measured).

    Delay: the measurement taken at sample s is delivered at the first sample n with
    n - s >= ceil((delay_s + jitter) / period_s) (`delay_samples`): the station sees the newest sample
    at or before t - delay, the delay rounded UP to whole periods. Until the first measurement is that
    old, the first one (the oldest available) is delivered. Jitter is drawn per delivery sample; when
    the delayed measurement would be older than the last delivered one, that one is delivered again
    (time never goes back). The noise belongs to the measurement (its sample), not to its delivery.

    Drops: with probability drop_prob a delivery sample is lost, and the output row repeats the last
    delivered one exactly; the first sample is never lost (there is nothing to hold yet).

    Cost: the random numbers are drawn per vehicle in blocks of `BLOCK` samples, in a fixed layout
    (so they are a pure function of (seed, key, sample index)), and turned into whole blocks of noise,
    lags and drops at once; a sample is then a few numpy operations over the vehicles that are on.
    Vehicles that are off are copied through; with all off `measure` returns the caller's own array.
    """

    BLOCK = 1024

    def __init__(self, params: Sequence[SensorParams], seed: int | Sequence[int], keys: Sequence[int],
                 period_s: float) -> None:
        """seed: one for the fleet, or one per vehicle (a batch of runs flown as one fleet, as `PaperWind`
        takes it); keys: one per vehicle, its system id, so that its noise does not depend on its host."""
        self.params = tuple(params)
        self.seeds = tuple(vehicle_seeds(seed, len(self.params)))
        self.keys = tuple(int(k) for k in keys)
        if len(self.keys) != len(self.params):
            raise ValueError(f"one key per vehicle: {len(self.params)} params, {len(self.keys)} keys")
        if not math.isfinite(period_s) or period_s <= 0.0:
            raise ValueError(f"period_s: must be a finite number > 0, got {period_s!r}")
        self.period_s = float(period_s)
        self._on = np.flatnonzero([not p.off for p in self.params])
        """The vehicles whose sensors are not perfect: the only rows processed."""
        self._all_on = len(self._on) == len(self.params)
        on = [self.params[i] for i in self._on]
        m = len(on)
        self._std = np.array([p.per_channel("std") for p in on]).reshape(m, N_CH)
        self._bias_std = np.array([p.per_channel("bias") for p in on]).reshape(m, N_CH)
        # sigma sqrt(period): the walk's step per sample, so that its variance after t is sigma² t.
        self._walk = np.array([p.per_channel("walk") for p in on]).reshape(m, N_CH) * math.sqrt(self.period_s)
        quant = np.array([p.per_channel("quant") for p in on]).reshape(m, N_CH)
        self._quantised = quant > 0.0
        self._quant = np.where(self._quantised, quant, 1.0)
        self._any_quant = (bool(self._quantised[:, :N_MEAS].any()), bool(self._quantised[:, N_MEAS:].any()))
        self._delay_s = np.array([p.delay_s for p in on])
        self._jitter_s = np.array([p.delay_jitter_s for p in on])
        self._drop = np.array([p.drop_prob for p in on])
        longest = int(delay_samples(self._delay_s + self._jitter_s, self.period_s).max(initial=0))
        self._ring_len = longest + 1
        """Measurements kept: enough for the longest delay, jitter included."""
        self._rows = np.arange(m)
        self.reset()

    @property
    def active(self) -> bool:
        """Whether any vehicle's sensor is not perfect (otherwise `measure` returns the truth)."""
        return len(self._on) > 0

    def reset(self) -> None:
        """Back to before the first sample: the same initial biases, the same sequence."""
        m = len(self._on)
        self._rngs = [np.random.default_rng([self.seeds[i], self.keys[i], _SEED_TAG]) for i in self._on]
        # The constant biases are each stream's first draws; the sample blocks follow.
        self._bias = (np.array([rng.standard_normal(N_CH) for rng in self._rngs]).reshape(m, N_CH)
                      * self._bias_std)
        self._block = -1
        self._walk_end = np.zeros((m, N_CH))
        """The walk's sum of unit steps at the end of the last block drawn."""
        self._noise = np.zeros((m, 0, N_CH))
        """Per sample of the block: white noise plus bias (constant and walk), added to the truth."""
        self._source = np.zeros((m, 0), dtype=np.int64)
        """Per sample of the block: the sample whose measurement its delay (jitter included) points to."""
        self._fresh = np.zeros((m, 0), dtype=bool)
        """Per sample of the block: delivered (not dropped); `_all_fresh`: by every vehicle."""
        self._all_fresh = np.zeros(0, dtype=bool)
        self._ring = np.full((self._ring_len, m, N_CH), np.nan)
        self._last_n: int | None = None
        self._src = np.zeros(m, dtype=np.int64)
        """Per vehicle: the sample index of the measurement last delivered."""
        self._out = np.zeros((m, N_CH))
        """Per vehicle: the row last delivered."""

    def measure(self, t_s: float, truth: np.ndarray) -> np.ndarray:
        """(N, 12) measured rows from the (N, 12) true rows at sample time t_s. With every vehicle off,
        `truth` itself; otherwise a new array whose rows of vehicles that are off are the truth's."""
        return self._sample(t_s, truth, None)[0]

    def measure_with_accel(self, t_s: float, truth: np.ndarray, accel_enu: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
        """`measure`, and the (N, 3) measured accel ENU (m/s²) from the true one: the same sample and the
        same delivery (one message). Call one of the two per sample; the 12 columns are the same either
        way. An accel delivered from a sample taken by `measure` is NaN (it was not measured)."""
        out, accel = self._sample(t_s, truth, accel_enu)
        assert accel is not None
        return out, accel

    def _sample(self, t_s: float, truth: np.ndarray, accel_enu: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray | None]:
        n_veh = len(self.params)
        if truth.shape != (n_veh, N_MEAS):
            raise ValueError(f"truth: must have shape ({n_veh}, {N_MEAS}), got {truth.shape}")
        if accel_enu is not None and accel_enu.shape != (n_veh, 3):
            raise ValueError(f"accel_enu: must have shape ({n_veh}, 3), got {accel_enu.shape}")
        n = self._index(t_s)
        if not self.active:
            self._last_n = n
            return truth, accel_enu
        while self._block < n // self.BLOCK:
            self._next_block()
        j = n - self._block * self.BLOCK
        on = self._on
        x = (truth if self._all_on else truth[on]) + self._noise[:, j, :N_MEAS]
        if self._any_quant[0]:
            x = self._quantise(x, slice(0, N_MEAS))
        yaw = x[:, YAW]
        if np.abs(yaw).max() >= math.pi:  # wrap_pi_core is the identity inside (-pi, pi): skip it there
            x[:, YAW] = wrap_pi_core(yaw)
        a = None
        if accel_enu is not None:
            a = (accel_enu if self._all_on else accel_enu[on]) + self._noise[:, j, N_MEAS:]
            if self._any_quant[1]:
                a = self._quantise(a, slice(N_MEAS, N_CH))
        self._deliver(n, j, x, a)
        self._last_n = n
        if self._all_on:
            out = self._out[:, :N_MEAS].copy()
        else:
            out = truth.copy()
            out[on] = self._out[:, :N_MEAS]
        if accel_enu is None:
            return out, None
        if self._all_on:
            return out, self._out[:, N_MEAS:].copy()
        accel_out = accel_enu.copy()
        accel_out[on] = self._out[:, N_MEAS:]
        return out, accel_out

    def _quantise(self, x: np.ndarray, cols: slice) -> np.ndarray:
        q = self._quant[:, cols]
        return np.where(self._quantised[:, cols], np.round(x / q) * q, x)

    def _index(self, t_s: float) -> int:
        """The sample index of t_s, checked to move forward."""
        if not math.isfinite(t_s):
            raise ValueError(f"t_s: must be finite, got {t_s!r}")
        n = round(t_s / self.period_s)
        if n < 0:
            raise ValueError(f"t_s: must be >= 0, got {t_s!r}")
        if self._last_n is not None and n <= self._last_n:
            raise ValueError(f"t_s: {t_s!r} is sample {n}, not after the last one ({self._last_n}): "
                             f"one call per period of {self.period_s!r} s, times increasing")
        return n

    def _next_block(self) -> None:
        """Draw the next BLOCK samples of every vehicle that is on, in each stream's fixed layout, and
        turn them into the block's noise, lags and drops."""
        m, b = len(self._on), self.BLOCK
        white = np.empty((m, b, N_CH))
        steps = np.empty((m, b, N_CH))
        uniform = np.empty((m, b, 2))
        for i, rng in enumerate(self._rngs):  # per vehicle, once per block: its own stream
            white[i] = rng.standard_normal((b, N_CH))
            steps[i] = rng.standard_normal((b, N_CH))
            uniform[i] = rng.random((b, 2))
        total = np.cumsum(steps, axis=1)
        # Exclusive sums: sample k's bias has k steps in it (none at sample 0: variance sigma² t).
        walk = self._walk_end[:, None, :] + np.concatenate([np.zeros((m, 1, N_CH)), total[:, :-1]], axis=1)
        self._walk_end = self._walk_end + total[:, -1]
        self._noise = self._std[:, None] * white + self._bias[:, None] + self._walk[:, None] * walk
        lag = delay_samples(self._delay_s[:, None] + uniform[:, :, 0] * self._jitter_s[:, None], self.period_s)
        self._source = (self._block + 1) * b + np.arange(b) - lag
        self._fresh = uniform[:, :, 1] >= self._drop[:, None]  # u in [0, 1): drop_prob 0 never drops, 1 always
        self._all_fresh = self._fresh.all(axis=0)
        self._block += 1

    def _deliver(self, n: int, j: int, x: np.ndarray, accel: np.ndarray | None) -> None:
        """Take sample n's measurement (accel NaN when not given) and update the rows delivered: delay
        and jitter, never back in time, drops held."""
        last = self._last_n
        fresh_all = last is None or bool(self._all_fresh[j])
        if self._ring_len == 1:  # no delay, no jitter: what is delivered is what was measured
            if fresh_all:
                self._out[:, :N_MEAS] = x
                self._out[:, N_MEAS:] = np.nan if accel is None else accel
            else:
                rows = self._fresh[:, j]
                self._out[rows, :N_MEAS] = x[rows]
                self._out[rows, N_MEAS:] = np.nan if accel is None else accel[rows]
            return
        ring, size = self._ring, self._ring_len
        slot = n % size
        if last is None:
            ring[:, :, :N_MEAS] = x  # the oldest available, until the first one is delay old
            ring[:, :, N_MEAS:] = np.nan if accel is None else accel
            self._src[:] = n
        else:
            if n > last + 1:
                # Samples skipped since the last call hold the last measurement (nothing newer was taken).
                ring[np.arange(max(last + 1, n - size + 1), n) % size] = ring[last % size].copy()
            ring[slot, :, :N_MEAS] = x
            ring[slot, :, N_MEAS:] = np.nan if accel is None else accel
        # self._src starts at the first sample: that clamp is the oldest available.
        src = np.maximum(self._source[:, j], self._src)
        if fresh_all:
            self._src = src
            self._out = ring[src % size, self._rows]
            return
        rows = np.flatnonzero(self._fresh[:, j])
        self._src[rows] = src[rows]
        self._out[rows] = ring[src[rows] % size, rows]
