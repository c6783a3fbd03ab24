"""Monte Carlo studies over the in-process path (issue 6): controllers against wind and vehicle spreads.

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

import csv
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from gcs_formation.control.registry import CONTROLLERS, UnknownControllerError, get_controller
from gcs_formation.scenario.model import Scenario, ScenarioError

Row = dict[str, Any]

# Factor ids of the independent sampling streams: adding a factor never changes another's draws.
_F_SPEED, _F_DIR, _F_VERT, _F_MASS, _F_INERTIA, _F_SEED = range(1, 7)
STATUSES = ("ok", "saturated", "lost", "diverged")
_MARK = {"ok": "", "saturated": " S", "lost": " L", "diverged": " D"}
FINAL_WINDOW_S = 1.0
"""The end of a flight over which a diverged run is told from one that lost the formation and came back."""


class StudyError(ScenarioError):
    """Bad study input (a range, a controller, a scheduler): one line, exit 2."""


# Distributions. -------------------------------------------------------------------------------------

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


# The study. ---------------------------------------------------------------------------------------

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
    if config.noise_seed is not None or config.sweep == "wind":
        seeds = [config.noise_seed] * n  # a sweep keeps one air (the scenario's seed unless given)
    else:
        seeds = [int(x) for x in stream(_F_SEED).integers(0, 2**24, n)]

    def opt(a: np.ndarray | None, k: int) -> float | None:
        return None if a is None else float(a[k])

    return [Condition(k, seeds[k], opt(speeds, k), opt(dirs, k), opt(vert, k),
                      None if mass is None else tuple(float(x) for x in np.clip(mass[k], 1e-3, None)),
                      None if inertia is None else tuple(float(x) for x in np.clip(inertia[k], 1e-3, None)))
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
        true, nom = v.true_params, v.nominal_params
        if cond.mass is not None:
            true = replace(true, mass_kg=nom.mass_kg * cond.mass[i])
        if cond.inertia is not None:
            f = cond.inertia[i]
            true = replace(true, ixx_kgm2=nom.ixx_kgm2 * f, iyy_kgm2=nom.iyy_kgm2 * f, izz_kgm2=nom.izz_kgm2 * f)
        vs.append(replace(v, wind=wind, true_params=true))
    out = replace(scenario, vehicles=tuple(vs), controller=controller)
    return out if cond.noise_seed is None else replace(out, seed=cond.noise_seed)


def fly_task(task: Task) -> Row:
    """Fly one run in-process and turn it into a results row (no wall time: rows are reproducible)."""
    from gcs_formation.log.metrics import summarize, tracking_errors
    from gcs_formation.simulate import simulate

    s = apply_condition(task.scenario, task.condition, task.controller)
    rec, _ = simulate(s, duration_s=task.duration_s)
    summary = summarize(rec, s.name, 0.0, s.metrics_from_s)
    win = rec.t_s >= s.metrics_from_s - 1e-9
    lead = s.leader_index
    c = task.condition
    row: Row = {"run": task.run, "condition": c.index, "controller": task.controller, "noise_seed": s.seed,
                "wind_speed_mps": s.vehicles[lead].wind.speed_mps,
                "wind_dir_deg": math.degrees(s.vehicles[lead].wind.direction_rad),
                "wind_vertical_mps": s.vehicles[lead].wind.vertical_mps}
    for v in s.vehicles:
        row[f"mass_factor_{v.sysid}"] = v.true_params.mass_kg / v.nominal_params.mass_kg
        row[f"inertia_factor_{v.sysid}"] = v.true_params.ixx_kgm2 / v.nominal_params.ixx_kgm2
    vehicles = summary["vehicles"]
    finite = bool(np.all(np.isfinite(rec.meas)))
    worst = max((max(v["max_error_m"]) for v in vehicles), default=math.nan)
    end = rec.t_s >= rec.t_s[-1] - FINAL_WINDOW_S - 1e-9
    final = float(np.abs(tracking_errors(rec)[end]).max()) if finite else math.nan
    sat_frac = [float(np.mean(rec.saturated[win, i])) if win.any() else 0.0 for i in range(rec.n_vehicles)]
    # Disturbance rate: RMS of |d delta_xyz / dt| (the true delta the estimators chase), worst vehicle.
    d = rec.true_delta[win][:, :, 0:3]
    rate = np.linalg.norm(np.diff(d, axis=0), axis=2) / s.control_period_s if len(d) > 1 else np.zeros((0, 1))
    rate = rate[np.all(np.isfinite(rate), axis=1)]
    est = [max(v["estimator_rms_error"]) for v in vehicles if v["estimator_rms_error"] is not None]
    followers = [v for v in vehicles if v["role"] == "follower"]
    if not finite or not math.isfinite(final) or final > task.fail_error_m:
        status = "diverged"
    elif not math.isfinite(worst) or worst > task.fail_error_m:
        status = "lost"
    elif max(sat_frac) > task.fail_saturation:
        status = "saturated"
    else:
        status = "ok"
    row.update({
        "status": status,
        "formation_rms_m": max((max(v["rms_error_m"]) for v in followers), default=math.nan),
        "formation_max_m": max((max(v["max_error_m"]) for v in followers), default=math.nan),
        "leader_rms_m": max(vehicles[lead]["rms_error_m"]),
        "final_error_m": final,
        "estimator_rms": max(est) if est else None,
        "disturbance_rate": float(np.sqrt(np.mean(rate**2, axis=0)).max()) if len(rate) else math.nan,
        "saturated_frac": max(sat_frac),
    })
    for v, frac in zip(vehicles, sat_frac, strict=True):
        p = f"v{v['sysid']}_"
        for key, vals in (("rms", v["rms_error_m"]), ("max", v["max_error_m"]), ("final", v["final_error_m"])):
            for ax, x in zip("xyz", vals, strict=True):
                row[f"{p}{key}_{ax}_m"] = x
        for ax, j in zip("xyz", range(3), strict=True):
            row[f"{p}est_rms_{ax}"] = None if v["estimator_rms_error"] is None else v["estimator_rms_error"][j]
        row[f"{p}peak_tilt_deg"] = v["peak_tilt_deg"]
        row[f"{p}saturated"] = int(v["saturated"])
        row[f"{p}saturated_frac"] = frac
    return row


# Running. -----------------------------------------------------------------------------------------

Progress = Callable[[int, int], None]


def _warm(scenario: Scenario, controllers: Iterable[str]) -> None:
    """Load (or compile) every compiled kernel once here, so that forked workers inherit them."""
    from gcs_formation.simulate import simulate

    for c in controllers:
        simulate(replace(scenario, controller=c), duration_s=0.01)


def _run_local(tasks: list[Task], workers: int, progress: Progress) -> list[Row]:
    if workers <= 1:
        rows = []
        for k, t in enumerate(tasks):
            rows.append(fly_task(t))
            progress(k + 1, len(tasks))
        return rows
    # fork: the workers inherit the loaded kernels (no second numba start-up per worker).
    ctx = multiprocessing.get_context("fork") if "fork" in multiprocessing.get_all_start_methods() else None
    rows = []
    with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=ctx) as pool:
        for fut in as_completed([pool.submit(fly_task, t) for t in tasks]):
            rows.append(fut.result())
            progress(len(rows), len(tasks))
    return rows


def _run_dask(tasks: list[Task], address: str, progress: Progress) -> list[Row]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise StudyError("--scheduler needs dask.distributed: pip install 'skein[cluster]'") from None
    try:
        client = Client(address, timeout=10, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise StudyError(f"--scheduler {address}: cannot connect: {exc}") from None
    rows = []
    with client, client.as_current():  # as_completed finds the client in this context, not a global default
        futures = client.map(fly_task, tasks, pure=False)
        for fut in dask_completed(futures):
            rows.append(fut.result())
            progress(len(rows), len(tasks))
    return rows


@dataclass
class StudyResult:
    rows: list[Row]
    results: Path
    plots: list[Path]
    summary: str
    wall_time_s: float
    conditions: list[Condition] = field(default_factory=list)


def run_study(config: StudyConfig, scenario: Scenario, out_dir: str | Path, workers: int | None = None,
              scheduler: str | None = None, fmt: str = "csv", plots: bool = True,
              progress: Progress | None = None) -> StudyResult:
    """Plan, fly (serially, on a process pool or on a Dask scheduler), write the results and the plots."""
    if fmt not in ("csv", "parquet"):
        raise StudyError(f"--format: must be csv or parquet, got {fmt!r}")
    if fmt == "parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise StudyError("--format parquet needs pyarrow (pip install pyarrow); csv needs nothing") from None
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StudyError(f"--out {out}: cannot create: {exc}") from None
    conditions = plan(config, scenario)
    tasks = [Task(k * len(config.controllers) + j, c, cond, scenario, config.duration_s, config.fail_error_m,
                  config.fail_saturation)
             for k, cond in enumerate(conditions) for j, c in enumerate(config.controllers)]
    report = progress or (lambda done, total: None)
    wall0 = time.perf_counter()
    if scheduler:
        rows = _run_dask(tasks, scheduler, report)
    else:
        n = workers if workers is not None else len(os.sched_getaffinity(0))
        if n > 1:
            _warm(scenario, config.controllers)
        rows = _run_local(tasks, n, report)
    rows.sort(key=lambda r: r["run"])
    wall = time.perf_counter() - wall0
    results = write_results(rows, out / f"results.{fmt}")
    text = summary_text(rows, config)
    (out / "summary.txt").write_text(text + "\n", encoding="utf-8")
    figs = write_plots(rows, out, sweep=config.sweep == "wind") if plots else []
    return StudyResult(rows, results, figs, text, wall, conditions)


# Results and plots. -------------------------------------------------------------------------------

def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        return repr(v)  # shortest round-trip: the file gives back every float exactly
    return str(v)


def write_results(rows: list[Row], path: Path) -> Path:
    cols = list(rows[0]) if rows else []
    if path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.table({c: [r.get(c) for r in rows] for c in cols}), path)
        return path
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in cols])
    return path


def read_results(path: str | Path) -> list[Row]:
    """The rows of a CSV results file, numbers as floats (empty cells None)."""
    rows = []
    with Path(path).open(newline="", encoding="utf-8") as f:
        for raw in csv.DictReader(f):
            row: Row = {}
            for k, v in raw.items():
                if v == "":
                    row[k] = None
                else:
                    try:
                        row[k] = float(v)
                    except ValueError:
                        row[k] = v
            rows.append(row)
    return rows


def _by_controller(rows: list[Row]) -> dict[str, list[Row]]:
    out: dict[str, list[Row]] = {}
    for r in rows:
        out.setdefault(r["controller"], []).append(r)
    return out


def failure_speeds(rows: list[Row]) -> dict[str, float | None]:
    """Per controller, the lowest wind speed of a run that failed (None: none failed)."""
    out = {}
    for c, rs in _by_controller(rows).items():
        bad = [r["wind_speed_mps"] for r in rs if r["status"] != "ok"]
        out[c] = min(bad) if bad else None
    return out


def summary_text(rows: list[Row], config: StudyConfig) -> str:
    """Human tables: per controller statistics; in a sweep, the error at every wind speed."""
    groups = _by_controller(rows)
    lines = [f"{len(rows)} runs, {len(groups)} controllers, seed {config.seed}"
             + (", wind sweep" if config.sweep else ""),
             "formation RMS = the worst follower's worst-axis RMS error (cm); failures: "
             f"S saturated > {config.fail_saturation:g} of the time, L lost (error > {config.fail_error_m:g} m "
             "in the metric window), D diverged (still off at the end, or not finite)",
             "",
             f"{'controller':<18} {'runs':>5} {'median':>8} {'mean':>8} {'p90':>8} {'max':>8} "
             f"{'leader med':>10} {'est med':>8} {'sat':>4} {'lost':>4} {'div':>4}"]
    for c, rs in groups.items():
        f = np.array([r["formation_rms_m"] for r in rs], float) * 100
        ld = np.array([r["leader_rms_m"] for r in rs], float) * 100
        est = [r["estimator_rms"] for r in rs if r["estimator_rms"] is not None]
        lines.append(f"{c:<18} {len(rs):>5} {np.nanmedian(f):8.2f} {np.nanmean(f):8.2f} "
                     f"{np.nanpercentile(f, 90):8.2f} {np.nanmax(f):8.2f} {np.nanmedian(ld):10.2f} "
                     f"{(f'{np.median(est):8.3f}' if est else '       -')} "
                     f"{sum(r['status'] == 'saturated' for r in rs):>4} {sum(r['status'] == 'lost' for r in rs):>4} "
                     f"{sum(r['status'] == 'diverged' for r in rs):>4}")
    if config.sweep == "wind":
        names = list(groups)
        lines += ["", "| wind (m/s) | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
        speeds = sorted({r["wind_speed_mps"] for r in rows})
        for sp in speeds:
            cells = []
            for c in names:
                r = next(x for x in groups[c] if x["wind_speed_mps"] == sp)
                cells.append(f"{100 * r['formation_rms_m']:.2f}{_MARK[r['status']]}")
            lines.append(f"| {sp:g} | " + " | ".join(cells) + " |")
        fails = failure_speeds(rows)
        lines.append("| fails at | " + " | ".join(
            f"{fails[c]:g} m/s" if fails[c] is not None else f"no failure up to {max(speeds):g}" for c in names) + " |")
    return "\n".join(lines)


def write_plots(rows: list[Row], out: Path, sweep: bool = False) -> list[Path]:
    """Formation error against wind speed per controller, box plots per controller, and estimator
    error against disturbance rate (Figure objects and the Agg canvas: no pyplot global state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    groups = _by_controller(rows)
    paths = []

    def log_scale(ax: Any, values: Iterable[float], axis: str = "y") -> None:
        # Errors span decades; a log axis needs positive data (a degenerate study has none).
        v = np.asarray(list(values), float)
        if np.any(np.isfinite(v) & (v > 0)):
            (ax.set_yscale if axis == "y" else ax.set_xscale)("log")

    def save(fig: Figure, name: str) -> None:
        FigureCanvasAgg(fig)
        path = out / name
        fig.savefig(path, dpi=100)
        paths.append(path)

    fig = Figure(figsize=(8, 5), layout="constrained")
    ax = fig.add_subplot()
    for k, (c, rs) in enumerate(groups.items()):
        rs = sorted(rs, key=lambda r: r["wind_speed_mps"])
        x = np.array([r["wind_speed_mps"] for r in rs], float)
        y = np.array([r["formation_rms_m"] for r in rs], float) * 100
        color = f"C{k}"
        ax.plot(x, y, "o-" if sweep else "o", color=color, label=c, alpha=1.0 if sweep else 0.7, ms=4)
        bad = np.array([r["status"] != "ok" for r in rs])
        if bad.any():
            ax.plot(x[bad], y[bad], "x", color=color, ms=10, mew=2)
    log_scale(ax, (r["formation_rms_m"] for r in rows))
    ax.set_xlabel("wind speed (m/s)")
    ax.set_ylabel("formation RMS error, worst follower and axis (cm)")
    ax.set_title("Formation error against wind speed (x: failed run)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    save(fig, "formation_error_vs_wind.png")

    fig = Figure(figsize=(9, 4.5), layout="constrained")
    for j, (key, title) in enumerate((("formation_rms_m", "formation RMS, worst follower (cm)"),
                                      ("leader_rms_m", "leader tracking RMS (cm)"))):
        ax = fig.add_subplot(1, 2, j + 1)
        data = [np.array([r[key] for r in rs], float) * 100 for rs in groups.values()]
        ax.boxplot([d[np.isfinite(d)] for d in data])
        ax.set_xticks(range(1, len(groups) + 1), list(groups))
        ax.set_title(title)
        log_scale(ax, np.concatenate(data))
        ax.tick_params(axis="x", labelrotation=20)
        ax.grid(True, axis="y", which="both", alpha=0.3)
    save(fig, "formation_error_boxplot.png")

    fig = Figure(figsize=(8, 5), layout="constrained")
    ax = fig.add_subplot()
    pts_all = []
    for k, (c, rs) in enumerate(groups.items()):
        pts = [(r["disturbance_rate"], r["estimator_rms"]) for r in rs if r["estimator_rms"] is not None]
        if pts:
            pts_all += pts
            x, y = np.array(pts, float).T
            ax.plot(x, y, "o", color=f"C{k}", label=c, ms=4)
    if pts_all:
        log_scale(ax, (p[0] for p in pts_all), "x")
        log_scale(ax, (p[1] for p in pts_all))
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no controller with an estimator in this study", ha="center", transform=ax.transAxes)
    ax.set_xlabel("disturbance rate: RMS |d delta_xyz / dt|, worst vehicle (m/s^3)")
    ax.set_ylabel("estimator RMS error, worst vehicle and axis (m/s^2)")
    ax.set_title("Estimator error against disturbance rate")
    ax.grid(True, which="both", alpha=0.3)
    save(fig, "estimator_error_vs_disturbance_rate.png")
    return paths


def controller_names(text: str) -> tuple[str, ...]:
    """`all` or a comma-separated list."""
    if text.strip() == "all":
        return tuple(CONTROLLERS)
    return tuple(x.strip() for x in text.split(",") if x.strip())
