"""What a study flies: its configuration (controllers, runs, spreads of wind and vehicles as `Dist`s),
and the conditions and tasks it plans from a scenario.

Monte Carlo studies over the in-process path (issue 6): controllers against wind and vehicle spreads.

A study draws N conditions (wind speed, direction and vertical component; per-vehicle true mass and
inertia factors; the wind-noise seed) from the study seed, and every controller flies every condition
(paired runs: the controllers see the very same air and vehicles). `--sweep wind` lays the wind speed
on an even grid instead of drawing it. Conditions are drawn before anything runs, each factor from
its own stream (`default_rng([seed, factor])`), so a study is a pure function of its inputs: the
same seed gives the same results file, bit for bit, whether it runs serially, on a process pool or
on a Dask cluster of the same machine type.

    run_study(config, out_dir, ...) -> StudyResult    # rows, results file, plots, summary text

Each run is a row of the summary metrics (`metrics.summarize`, flattened per vehicle) plus the
study's own aggregates: the worst follower's worst-axis RMS formation error, the leader's, the worst
estimator error, the disturbance rate, the saturated time fraction and a status:

    diverged   not finite, or still off by more than fail_error_m over the flight's last second
    lost       off by more than fail_error_m at some time after metrics_from_s (and back by the end)
    saturated  some vehicle saturated for more than fail_saturation of the metric window
    ok         none of these
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from gcs_formation.control.registry import CONTROLLERS, UnknownControllerError, get_controller
from gcs_formation.scenario.model import Scenario, ScenarioError
from sitl_plant.physics.sensors import SensorParams

Row = dict[str, Any]

# Factor ids of the independent sampling streams: adding a factor never changes another's draws.
_F_SPEED, _F_DIR, _F_VERT, _F_MASS, _F_INERTIA, _F_SEED, _F_SENSOR, _F_TURB = range(1, 9)

STATUSES = ("ok", "saturated", "lost", "diverged")

FINAL_WINDOW_S = 1.0
"""The end of a flight over which a diverged run is told from one that lost the formation and came back."""


class StudyError(ScenarioError):
    """Bad study input (a range, a controller, a scheduler): one line, exit 2."""


@dataclass(frozen=True)
class Dist:
    """A distribution of one factor: const X, uniform on [a, b], normal (a = mean, b = std), or a choice
    among `values`."""

    kind: str
    a: float = 0.0
    b: float = 0.0
    values: tuple[float, ...] = ()
    text: str = ""

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.kind == "const":
            return np.full(n, self.a)
        if self.kind == "uniform":
            return rng.uniform(self.a, self.b, n)
        if self.kind == "normal":
            return rng.normal(self.a, self.b, n)
        return np.asarray(self.values)[rng.integers(0, len(self.values), n)]

    def grid(self, n: int) -> np.ndarray:
        """n evenly spaced points over the range (the sweep), or the choices in order."""
        if self.kind == "uniform":
            return np.linspace(self.a, self.b, n)
        if self.kind == "choice":
            return np.asarray(self.values)
        if self.kind == "normal":
            raise StudyError(f"{self.text!r}: a sweep needs a range LO:HI or a choice, not a normal distribution")
        return np.full(1, self.a)

    @property
    def support(self) -> tuple[float, float]:
        if self.kind == "const":
            return self.a, self.a
        if self.kind == "uniform":
            return self.a, self.b
        if self.kind == "normal":
            return self.a - 4.0 * self.b, self.a + 4.0 * self.b
        return min(self.values), max(self.values)


_GRAMMAR = "X, LO:HI, uniform:LO:HI, normal:MEAN:STD or choice:A,B,..."


def parse_dist(text: str, option: str, lo: float | None = None, hi: float | None = None,
               strict_lo: bool = False) -> Dist:
    """Parse a factor's distribution; the support (a normal's mean +- 4 std) must lie within [lo, hi]."""

    def num(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise StudyError(f"{option}: expected {_GRAMMAR}, got {text!r}") from None
        if not math.isfinite(v):
            raise StudyError(f"{option}: values must be finite, got {text!r}")
        return v

    parts = text.strip().split(":")
    head = parts[0].lower()
    if head in ("uniform", "normal", "choice", "const"):
        kind, args = head, parts[1:]
    else:
        kind, args = ("uniform" if len(parts) == 2 else "const"), parts
    if kind == "choice":
        vals = tuple(num(x) for x in ":".join(args).split(",") if x.strip()) if args else ()
        if not vals:
            raise StudyError(f"{option}: choice needs at least one value, got {text!r}")
        d = Dist("choice", values=vals, text=text)
    elif kind == "const":
        if len(args) != 1:
            raise StudyError(f"{option}: expected {_GRAMMAR}, got {text!r}")
        d = Dist("const", num(args[0]), text=text)
    else:
        if len(args) != 2:
            raise StudyError(f"{option}: expected {_GRAMMAR}, got {text!r}")
        a, b = num(args[0]), num(args[1])
        if kind == "uniform" and a > b:
            raise StudyError(f"{option}: bad range {text!r}: need LO <= HI")
        if kind == "normal" and b < 0.0:
            raise StudyError(f"{option}: bad distribution {text!r}: the standard deviation must be >= 0")
        d = Dist(kind, a, b, text=text)
    s_lo, s_hi = d.support
    if lo is not None and (s_lo <= lo if strict_lo else s_lo < lo):
        what = "the mean - 4 std" if kind == "normal" else "every value"
        raise StudyError(f"{option}: bad range {text!r}: {what} must be {'>' if strict_lo else '>='} {lo:g}")
    if hi is not None and s_hi > hi:
        what = "the mean + 4 std" if kind == "normal" else "every value"
        raise StudyError(f"{option}: bad range {text!r}: {what} must be <= {hi:g}")
    return d


@dataclass(frozen=True)
class StudyConfig:
    """What to fly. A factor left None keeps the scenario's own value (per vehicle)."""

    controllers: tuple[str, ...]
    runs: int
    """Conditions (each flown by every controller); in a sweep, the number of grid points."""
    seed: int = 0
    wind_speed: Dist | None = None
    """Mean wind speed, m/s, the same for every vehicle of a run."""
    wind_dir_deg: Dist | None = None
    wind_vertical: Dist | None = None
    """Vertical wind, m/s (SPEC 3: off by default)."""
    mass: Dist | None = None
    """True/nominal mass factor, drawn per vehicle (heterogeneous formations)."""
    inertia: Dist | None = None
    """True/nominal inertia factor (all three axes), drawn per vehicle."""
    sensor_noise: Dist | None = None
    """Sensor noise level: a factor on `REFERENCE_SENSORS` (0: perfect sensors), the same for every
    vehicle of a run."""
    turbulence: Dist | None = None
    """Dryden turbulence: the wind speed at 6 m, W20 (m/s; 0: none), every vehicle of a run."""
    sweep: str | None = None
    """"wind": the wind speed on an even grid of `runs` points over its range (default 0:15)."""
    noise_seed: int | None = None
    """The wind-noise seed of every run; None draws one per condition (a sweep uses the scenario's)."""
    duration_s: float | None = None
    fail_error_m: float = 1.0
    """Error bound (m, any axis, any vehicle): above it after metrics_from_s a run lost the formation, and
    still above it at the end (or not finite) it diverged."""
    fail_saturation: float = 0.5
    """A run with any vehicle saturated for more than this fraction of the metric window saturated."""

    def __post_init__(self) -> None:
        if not self.controllers:
            raise StudyError("--controllers: give at least one controller")
        for c in self.controllers:
            try:
                get_controller(c)
            except UnknownControllerError as exc:
                raise StudyError(f"--controllers: {exc}") from None
        if len(set(self.controllers)) != len(self.controllers):
            raise StudyError("--controllers: a controller is listed twice")
        if not 1 <= self.runs <= 1_000_000:
            raise StudyError(f"--runs: must be from 1 to 1000000, got {self.runs}")
        if not 0 <= self.seed < 2**63:
            raise StudyError(f"--seed: must be >= 0, got {self.seed}")
        if self.sweep not in (None, "wind"):
            raise StudyError(f"--sweep: must be 'wind', got {self.sweep!r}")
        if self.noise_seed is not None and not 0 <= self.noise_seed < 2**24:
            raise StudyError(f"--noise-seed: must be from 0 to 2^24 - 1, got {self.noise_seed}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise StudyError(f"--duration: must be > 0, got {self.duration_s}")
        if not self.fail_error_m > 0.0 or not 0.0 <= self.fail_saturation <= 1.0:
            raise StudyError("--fail-error must be > 0 and --fail-saturation in [0, 1]")


@dataclass(frozen=True)
class Condition:
    """One drawn condition; None keeps the scenario's value."""

    index: int
    noise_seed: int | None
    wind_speed: float | None
    wind_dir_deg: float | None
    wind_vertical: float | None
    mass: tuple[float, ...] | None
    inertia: tuple[float, ...] | None
    sensor_noise: float | None = None
    turbulence: float | None = None


REFERENCE_SENSORS = SensorParams(pos_std_m=0.05, vel_std_mps=0.05, att_std_rad=0.0087, rate_std_radps=0.01,
                                 accel_std_mps2=0.1)
"""Sensor noise level 1 (`--sensor-noise 1`): white noise of a good outdoor navigation filter's output
per control period: 5 cm, 5 cm/s, 0.5 deg, 0.01 rad/s (and 0.1 m/s^2 on the logged acceleration)."""


def sensors_at(level: float) -> SensorParams:
    """`REFERENCE_SENSORS` scaled by `level` (0: perfect)."""
    return SensorParams(**{f.name: getattr(REFERENCE_SENSORS, f.name) * level for f in fields(SensorParams)})


@dataclass(frozen=True)
class Task:
    """One flight: a condition flown by one controller (picklable: it goes to a worker)."""

    run: int
    controller: str
    condition: Condition
    scenario: Scenario
    duration_s: float | None
    fail_error_m: float
    fail_saturation: float


def plan(config: StudyConfig, scenario: Scenario) -> list[Condition]:
    """Draw every condition up front, each factor from its own stream."""
    n_v = len(scenario.vehicles)

    def stream(factor: int) -> np.random.Generator:
        return np.random.default_rng([config.seed, factor])

    n = config.runs
    speeds: np.ndarray | None = None
    if config.sweep == "wind":
        speeds = (config.wind_speed or Dist("uniform", 0.0, 15.0, text="0:15")).grid(n)
        n = len(speeds)
    elif config.wind_speed is not None:
        speeds = config.wind_speed.sample(stream(_F_SPEED), n)
    dirs = config.wind_dir_deg.sample(stream(_F_DIR), n) if config.wind_dir_deg else None
    vert = config.wind_vertical.sample(stream(_F_VERT), n) if config.wind_vertical else None
    mass = config.mass.sample(stream(_F_MASS), n * n_v).reshape(n, n_v) if config.mass else None
    inertia = config.inertia.sample(stream(_F_INERTIA), n * n_v).reshape(n, n_v) if config.inertia else None
    sensor = config.sensor_noise.sample(stream(_F_SENSOR), n) if config.sensor_noise else None
    turb = config.turbulence.sample(stream(_F_TURB), n) if config.turbulence else None
    if config.noise_seed is not None or config.sweep == "wind":
        seeds = [config.noise_seed] * n  # a sweep keeps one air (the scenario's seed unless given)
    else:
        seeds = [int(x) for x in stream(_F_SEED).integers(0, 2**24, n)]

    def opt(a: np.ndarray | None, k: int) -> float | None:
        return None if a is None else float(a[k])

    return [Condition(k, seeds[k], opt(speeds, k), opt(dirs, k), opt(vert, k),
                      None if mass is None else tuple(float(x) for x in np.clip(mass[k], 1e-3, None)),
                      None if inertia is None else tuple(float(x) for x in np.clip(inertia[k], 1e-3, None)),
                      None if sensor is None else max(float(sensor[k]), 0.0),
                      None if turb is None else max(float(turb[k]), 0.0))
            for k in range(n)]


def apply_condition(scenario: Scenario, cond: Condition, controller: str) -> Scenario:
    """The scenario as this run flies it."""
    vs = []
    for i, v in enumerate(scenario.vehicles):
        wind = v.wind
        if cond.wind_speed is not None:
            wind = replace(wind, speed_mps=max(cond.wind_speed, 0.0))
        if cond.wind_dir_deg is not None:
            wind = replace(wind, direction_rad=math.radians(cond.wind_dir_deg))
        if cond.wind_vertical is not None:
            wind = replace(wind, vertical_mps=cond.wind_vertical)
        if cond.turbulence is not None:
            wind = replace(wind, turbulence_w20_mps=cond.turbulence)
        true, nom = v.true_params, v.nominal_params
        if cond.mass is not None:
            true = replace(true, mass_kg=nom.mass_kg * cond.mass[i])
        if cond.inertia is not None:
            f = cond.inertia[i]
            true = replace(true, ixx_kgm2=nom.ixx_kgm2 * f, iyy_kgm2=nom.iyy_kgm2 * f, izz_kgm2=nom.izz_kgm2 * f)
        sensors = v.sensors if cond.sensor_noise is None else sensors_at(cond.sensor_noise)
        vs.append(replace(v, wind=wind, true_params=true, sensors=sensors))
    out = replace(scenario, vehicles=tuple(vs), controller=controller)
    return out if cond.noise_seed is None else replace(out, seed=cond.noise_seed)


def controller_names(text: str) -> tuple[str, ...]:
    """`all` or a comma-separated list."""
    if text.strip() == "all":
        return tuple(CONTROLLERS)
    return tuple(x.strip() for x in text.split(",") if x.strip())
