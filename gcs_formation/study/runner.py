"""Flying a study: its tasks in batches flown in-process (`simulate_batch`), on local cores or on a Dask
cluster, into rows."""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gcs_formation.log.record import FlightRecord
from gcs_formation.scenario.model import Scenario
from gcs_formation.study.config import (
    FINAL_WINDOW_S,
    Condition,
    Row,
    StudyConfig,
    StudyError,
    Task,
    apply_condition,
    plan,
)
from gcs_formation.study.report import summary_text, write_plots, write_results

BATCH_RUNS = 32
"""The most runs one batch flies side by side (`simulate.simulate_batch`): large enough that a period's
Python is shared by many runs, small enough that a batch's records (about 13 MB a paper run) stay a
few hundred MB per worker."""


def fly_task(task: Task) -> Row:
    """Fly one run in-process and turn it into a results row (no wall time: rows are reproducible)."""
    return fly_batch([task])[0]


def fly_batch(tasks: list[Task]) -> list[Row]:
    """Fly runs in-process side by side (one batch, `simulate_batch`) and turn each into its results
    row: the rows `fly_task` gives each alone, bit for bit. Runs that cannot share a batch (other
    controllers, durations or formations) fly alone."""
    from gcs_formation.log.metrics import Summary
    from gcs_formation.simulate import batch_mismatch, fly_batch_record, simulate

    scenarios = [apply_condition(t.scenario, t.condition, t.controller) for t in tasks]
    if len(tasks) > 1 and len({t.duration_s for t in tasks}) == 1 and batch_mismatch(scenarios) is None:
        whole, recs, _ = fly_batch_record(scenarios, duration_s=tasks[0].duration_s)
        if all(v.sensors.off for s in scenarios for v in s.vehicles):
            # Every run's summary in one fold of the batch's record (each vehicle's sums as its run's alone).
            n = len(scenarios[0].vehicles)
            acc = Summary(scenarios[0].metrics_from_s)
            acc.add(whole, n_run=n)
            vehicles = acc.result(whole, "", 0.0)["vehicles"]
            return [_row(t, s, rec, vehicles[k * n:(k + 1) * n])
                    for k, (t, s, rec) in enumerate(zip(tasks, scenarios, recs, strict=True))]
    else:
        recs = [simulate(s, duration_s=t.duration_s)[0] for s, t in zip(scenarios, tasks, strict=True)]
    return [_row(t, s, rec) for t, s, rec in zip(tasks, scenarios, recs, strict=True)]


def _row(task: Task, s: Scenario, rec: FlightRecord, vehicles: list[dict] | None = None) -> Row:
    """The results row of one flown run; `vehicles`: its summary's (`metrics.summarize`), if known."""
    from gcs_formation.log.metrics import summarize, tracking_errors

    if vehicles is None:
        vehicles = summarize(rec, s.name, 0.0, s.metrics_from_s)["vehicles"]
    # The window's rows, a slice (time runs forward): views, not the copies a mask would make.
    win = slice(int(np.searchsorted(rec.t_s, s.metrics_from_s - 1e-9)), None)
    lead = s.leader_index
    c = task.condition
    row: Row = {"run": task.run, "condition": c.index, "controller": task.controller, "noise_seed": s.seed,
                "wind_speed_mps": s.vehicles[lead].wind.speed_mps,
                "wind_dir_deg": math.degrees(s.vehicles[lead].wind.direction_rad),
                "wind_vertical_mps": s.vehicles[lead].wind.vertical_mps,
                "turbulence_w20_mps": s.vehicles[lead].wind.turbulence_w20_mps,
                "sensor_noise": c.sensor_noise if c.sensor_noise is not None else 0.0}
    for v in s.vehicles:
        row[f"mass_factor_{v.sysid}"] = v.true_params.mass_kg / v.nominal_params.mass_kg
        row[f"inertia_factor_{v.sysid}"] = v.true_params.ixx_kgm2 / v.nominal_params.ixx_kgm2
    finite = bool(np.all(np.isfinite(rec.meas)))
    worst = max((max(v["max_error_m"]) for v in vehicles), default=math.nan)
    end = rec.t_s >= rec.t_s[-1] - FINAL_WINDOW_S - 1e-9
    lo = int(np.argmax(end))  # the errors from the final window's first row on (each row's its own)
    final = float(np.abs(tracking_errors(rec, lo)[end[lo:]]).max()) if finite else math.nan
    windowed = win.start < len(rec.t_s)
    sat_frac = [float(np.mean(rec.saturated[win, i])) if windowed else 0.0 for i in range(rec.n_vehicles)]
    # Disturbance rate: RMS of |d delta_xyz / dt| (the true delta the estimators chase), worst vehicle.
    d = rec.true_delta_xyz(win)
    rate = np.linalg.norm(np.diff(d, axis=0), axis=2) / s.control_period_s if len(d) > 1 else np.zeros((0, 1))
    rate = rate[np.all(np.isfinite(rate), axis=1)]
    est = [max(v["estimator_rms_error"]) for v in vehicles if v["estimator_rms_error"] is not None]
    cmd = rec.cmd[win]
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
        # Control effort over the window, worst vehicle: thrust RMS about its mean (N), torque RMS norm (N.m).
        "thrust_rms_n": float(np.sqrt(np.mean((cmd[:, :, 0] - cmd[:, :, 0].mean(axis=0)) ** 2, axis=0)).max())
        if len(cmd) else math.nan,
        "torque_rms_nm": float(np.sqrt(np.mean(np.sum(cmd[:, :, 1:4] ** 2, axis=2), axis=0)).max())
        if len(cmd) else math.nan,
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


Progress = Callable[[int, int], None]


def _warm(scenario: Scenario, controllers: Iterable[str]) -> None:
    """Load (or compile) every compiled kernel once here, so that forked workers inherit them."""
    from gcs_formation.simulate import simulate_batch

    for c in controllers:
        s = replace(scenario, controller=c)
        simulate_batch([s, s], duration_s=0.01)


def batches(tasks: list[Task], workers: int) -> list[list[Task]]:
    """The tasks in batches of one controller each, of at most BATCH_RUNS runs, and at least two
    batches per worker where there are enough runs (so that no core waits on the last long one)."""
    by_controller: dict[str, list[Task]] = {}
    for t in tasks:
        by_controller.setdefault(t.controller, []).append(t)
    most = max(1, min(BATCH_RUNS, math.ceil(len(tasks) / (2 * max(workers, 1)))))
    out = []
    for group in by_controller.values():
        size = math.ceil(len(group) / math.ceil(len(group) / most))  # even batches: 100 runs as 4 x 25
        out.extend(group[k:k + size] for k in range(0, len(group), size))
    return out


def _run_local(tasks: list[Task], workers: int, progress: Progress) -> list[Row]:
    rows: list[Row] = []
    if workers <= 1:
        for batch in batches(tasks, 1):
            rows.extend(fly_batch(batch))
            progress(len(rows), len(tasks))
        return rows
    # fork: the workers inherit the loaded kernels (no second numba start-up per worker).
    ctx = multiprocessing.get_context("fork") if "fork" in multiprocessing.get_all_start_methods() else None
    work = batches(tasks, workers)
    with ProcessPoolExecutor(min(workers, len(work)), mp_context=ctx) as pool:
        for fut in as_completed([pool.submit(fly_batch, b) for b in work]):
            rows.extend(fut.result())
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
        workers = max(len(client.scheduler_info().get("workers", {})), 1)
        futures = client.map(fly_batch, batches(tasks, workers), pure=False)  # a Dask task is a batch
        for fut in dask_completed(futures):
            rows.extend(fut.result())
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
