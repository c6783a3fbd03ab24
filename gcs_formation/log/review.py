"""`gcs-formation review`: a run's summary, figures and time series from its MCAP log alone.

The summary is `metrics.summarize` of the record rebuilt from the log, so it is the very one the run
printed. The figures are the paper's (Vera Vaca et al. 2025, Figs. 3-9); several logs are overlaid
(solid, dashed, dotted, ...), the way the paper compares the controller with and without HOSM.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gcs_formation.log.metrics import format_summary, summarize, tracking_errors
from gcs_formation.log.reader import LogContents, read_log
from gcs_formation.log.record import FlightRecord
from gcs_formation.log.schemas import LogError
from mavlink_dialect.frames import rotation_body_to_world

AXES = ("x", "y", "z")
CHANNELS = ("x", "y", "z", "roll", "pitch", "yaw")
STYLES = ("-", "--", ":", "-.")


@dataclass
class Run:
    """One reviewed log: what it holds, how it is labelled in figures and file names."""

    log: LogContents
    label: str
    stem: str

    @property
    def rec(self) -> FlightRecord:
        return self.log.record


def load_runs(paths: list[str], warn: Callable[[str], None]) -> list[Run]:
    """Read every log (LogError on the first that cannot be read); warn about cut or failed runs."""
    logs = [read_log(p) for p in paths]
    runs = []
    stems = [lg.path.stem for lg in logs]
    for i, lg in enumerate(logs):
        rec = lg.record
        if len(rec.t_s) == 0:
            raise LogError(f"{lg.path}: holds no complete control period")
        if lg.truncated:
            warn(f"{lg.path}: truncated ({lg.message}); reviewed up to t = {rec.t_s[-1]:.3f} s "
                 f"({len(rec.t_s)} control periods)")
        if lg.status not in (None, "ok"):
            warn(f"{lg.path}: the run ended with {lg.status}")
        stem = stems[i] if stems.count(stems[i]) == 1 else f"{stems[i]}_{i + 1}"
        runs.append(Run(lg, f"{stem} ({'HOSM' if rec.estimation else 'no HOSM'})", stem))
    return runs


def summary_of(run: Run) -> dict:
    lg = run.log
    return summarize(lg.record, lg.scenario_name, lg.wall_time_s or 0.0, lg.metrics_from_s)


def format_comparison(runs: list[Run], summaries: list[dict]) -> str:
    """Side by side: each run's RMS error per vehicle, and the worst-axis ratio to the first run."""
    head = f"{'sysid':>5} {'role':<8} " + " ".join(f"{r.label[:30]:<30}" for r in runs)
    if len(runs) > 1:
        head += " worst-axis ratio to the first"
    lines = ["RMS error x/y/z (cm)", head]
    base = summaries[0]["vehicles"]
    for j, v in enumerate(base):
        cells = []
        ratios = []
        for s in summaries:
            vs = s["vehicles"]
            if j >= len(vs) or vs[j]["sysid"] != v["sysid"]:
                cells.append(f"{'-':<30}")
                continue
            rms = vs[j]["rms_error_m"]
            cells.append(f"{' '.join(f'{100 * x:6.2f}' for x in rms):<30}")
            ratios.append(max(rms) / max(v["rms_error_m"]) if max(v["rms_error_m"]) > 0 else float("nan"))
        line = f"{v['sysid']:>5} {v['role']:<8} " + " ".join(cells)
        if len(runs) > 1:
            line += " " + " ".join(f"{x:.2f}" for x in ratios[1:])
        lines.append(line)
    return "\n".join(lines)


# Time series as CSV. -------------------------------------------------------------------------------

def csv_columns(rec: FlightRecord, i: int) -> tuple[list[str], np.ndarray]:
    """Vehicle i's time series: column names and a (K, C) array (exact: written with 17 digits)."""
    err = tracking_errors(rec)[:, i]
    ref_name, ref = ("p_ref", rec.p_ref) if i == rec.leader else ("L_d", rec.offsets[:, i])
    groups: list[tuple[list[str], np.ndarray]] = [
        (["t_s"], rec.t_s[:, None]),
        ([f"pos_enu_{a}" for a in AXES], rec.meas[:, i, 0:3]),
        ([f"vel_enu_{a}" for a in AXES], rec.meas[:, i, 3:6]),
        (["roll", "pitch", "yaw"], rec.meas[:, i, 6:9]),
        ([f"omega_flu_{a}" for a in AXES], rec.meas[:, i, 9:12]),
        (["thrust_n"] + [f"torque_flu_{a}" for a in AXES], rec.cmd[:, i]),
        ([f"{ref_name}_{a}" for a in AXES], ref),
        ([f"v_d_{a}" for a in AXES], rec.v_d[:, i]),
        (["sin_phi_d", "sin_theta_d"], rec.sin_d[:, i]),
        ([f"ctrl_error_{a}" for a in AXES], rec.error[:, i]),
        ([f"formation_error_{a}" for a in AXES], err),
        ([f"xi1_{c}" for c in CHANNELS], rec.xi1[:, i]),
        ([f"xi2_{c}" for c in CHANNELS], rec.xi2[:, i]),
        ([f"f_bar_{c}" for c in CHANNELS], rec.f_bar[:, i]),
        ([f"true_accel_{c}" for c in CHANNELS], rec.true_accel[:, i]),
        ([f"true_delta_{c}" for c in CHANNELS], rec.true_delta[:, i]),
        ([f"wind_enu_{a}" for a in AXES], rec.wind_enu[:, i]),
        (["saturated", "resting"], np.stack([rec.saturated[:, i], rec.resting[:, i]], axis=1).astype(float)),
    ]
    if rec.flown is rec.true_state:  # a sensor model stood between: the true state beside the measured one
        groups.append(([f"true_{n}" for n in (*(f"pos_enu_{a}" for a in AXES), *(f"vel_enu_{a}" for a in AXES),
                                               "roll", "pitch", "yaw", *(f"omega_flu_{a}" for a in AXES))],
                       rec.true_state[:, i]))
    names = [n for g, _ in groups for n in g]
    return names, np.hstack([a for _, a in groups])


def write_csv(runs: list[Run], directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for run in runs:
        for i, sysid in enumerate(run.rec.sysids):
            names, data = csv_columns(run.rec, i)
            path = directory / f"{run.stem}_sysid{sysid}.csv"
            np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")
            written.append(path)
    return written


# Figures. ------------------------------------------------------------------------------------------

def _figure(rows: int, cols: int, title: str, **kw: Any) -> tuple[Any, np.ndarray]:
    from matplotlib.figure import Figure  # Figure objects, not pyplot: no global figure state

    fig = Figure(figsize=(11, 2.6 * rows + 1.0), layout="constrained")
    axs = np.atleast_2d(fig.subplots(rows, cols, squeeze=False, **kw))
    fig.suptitle(title)
    return fig, axs


def _save(fig: Any, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # Agg: headless

    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100)
    return path


def _robust_limits(ax: Any, series: list[np.ndarray], t: list[np.ndarray], from_s: float, q: float = 0.2) -> None:
    """y limits from the data after `from_s`, between its q and 100 - q percentiles (a lift-off or
    touch-down spike should not flatten the rest)."""
    vals = np.concatenate([s[tt >= from_s] for s, tt in zip(series, t, strict=True)] or [np.zeros(1)])
    vals = vals[np.isfinite(vals)]
    if len(vals):
        lo, hi = np.percentile(vals, [q, 100 - q])
        pad = 0.15 * (hi - lo) + 1e-9
        ax.set_ylim(lo - pad, hi + pad)


def _vehicle_name(rec: FlightRecord, i: int) -> str:
    return f"{rec.roles[i]} {rec.sysids[i]}" if rec.roles[i] == "leader" else f"follower {rec.sysids[i]}"


def desired_positions(rec: FlightRecord) -> np.ndarray:
    """(K, N, 3): the leader's P_ref, and each follower's desired position P_L - R L_d (world)."""
    lead = rec.meas[:, rec.leader]
    K = len(rec.t_s)
    zero = np.zeros(K)
    R = rotation_body_to_world(zero, zero, lead[:, 8]) if rec.frame == "yaw" else \
        rotation_body_to_world(lead[:, 6], lead[:, 7], lead[:, 8])
    out = lead[:, None, 0:3] - np.einsum("kij,knj->kni", R, rec.offsets)
    out[:, rec.leader] = rec.p_ref
    return out


def fig_paths(runs: list[Run], path: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 8), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    r0 = runs[0].rec
    ax.plot(*r0.p_ref.T, color="k", lw=1, ls=(0, (4, 3)), label="leader reference P_ref")
    for r, run in enumerate(runs):
        rec = run.rec
        for i in range(rec.n_vehicles):
            p = rec.meas[:, i, 0:3]
            ax.plot(*p.T, color=f"C{i}", ls=STYLES[r % 4], lw=1.3, label=f"{_vehicle_name(rec, i)}, {run.label}")
            ax.scatter(*p[0], color=f"C{i}", marker="o", s=18)
            ax.scatter(*p[-1], color=f"C{i}", marker="s", s=18)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    ax.set_title("Fig. 3: paths in 3D (o start, s end)")
    ax.legend(fontsize=7, loc="upper left")
    return _save(fig, path)


def fig_positions(runs: list[Run], path: Path) -> Path:
    sensed = any(run.rec.flown is run.rec.true_state for run in runs)
    fig, axs = _figure(3, 1, "Fig. 4: positions against time (thin dotted: desired"
                       + ("; faint: measured, where sensors stood between)" if sensed else ")"), sharex=True)
    for r, run in enumerate(runs):
        rec, des = run.rec, desired_positions(run.rec)
        for a in range(3):
            ax = axs[a, 0]
            for i in range(rec.n_vehicles):
                if rec.flown is rec.true_state:
                    ax.plot(rec.t_s, rec.meas[:, i, a], color=f"C{i}", ls=STYLES[r % 4], lw=0.6, alpha=0.35)
                ax.plot(rec.t_s, rec.flown[:, i, a], color=f"C{i}", ls=STYLES[r % 4], lw=1.2,
                        label=f"{_vehicle_name(rec, i)}, {run.label}")
                if r == 0:
                    ax.plot(rec.t_s, des[:, i, a], color=f"C{i}", ls=":", lw=0.8)
            ax.set_ylabel(f"{AXES[a]} (m)")
    axs[-1, 0].set_xlabel("t (s)")
    axs[0, 0].legend(fontsize=7, ncol=2)
    return _save(fig, path)


def fig_errors(runs: list[Run], path: Path) -> Path:
    fig, axs = _figure(3, 1, "Fig. 5: formation errors e = L - L_d (followers), tracking error P - P_ref (leader)",
                       sharex=True)
    for r, run in enumerate(runs):
        rec, err = run.rec, tracking_errors(run.rec)
        for a in range(3):
            for i in range(rec.n_vehicles):
                axs[a, 0].plot(rec.t_s, 100 * err[:, i, a], color=f"C{i}", ls=STYLES[r % 4], lw=1.1,
                               label=f"{_vehicle_name(rec, i)}, {run.label}")
    from_s = runs[0].log.metrics_from_s
    errs = [(run.rec, tracking_errors(run.rec)) for run in runs]
    for a in range(3):
        axs[a, 0].set_ylabel(f"e_{AXES[a]} (cm)")
        axs[a, 0].axhline(0, color="k", lw=0.5)
        axs[a, 0].axvline(from_s, color="gray", lw=0.6, ls="--")
        # Fitted to the metrics window: the assembly from the initial positions would flatten the rest.
        _robust_limits(axs[a, 0], [100 * e[:, i, a] for rec, e in errs for i in range(rec.n_vehicles)],
                       [rec.t_s for rec, _ in errs for _ in range(rec.n_vehicles)], from_s, q=0.0)
    axs[-1, 0].set_xlabel("t (s)  (dashed: start of the metrics window; y fitted to it)")
    axs[0, 0].legend(fontsize=7, ncol=2)
    return _save(fig, path)


def fig_attitude(runs: list[Run], path: Path) -> Path:
    fig, axs = _figure(2, 2, "Fig. 6: roll and pitch (thin dotted: reference) and their sine errors",
                       sharex=True)
    for r, run in enumerate(runs):
        rec = run.rec
        for i in range(rec.n_vehicles):
            kw = {"color": f"C{i}", "ls": STYLES[r % 4], "lw": 1.1}
            for a, name in ((0, "roll"), (1, "pitch")):
                ang = rec.meas[:, i, 6 + a]
                ref = np.arcsin(np.clip(rec.sin_d[:, i, a], -1, 1))
                axs[0, a].plot(rec.t_s, np.degrees(ang), label=f"{_vehicle_name(rec, i)}, {run.label}", **kw)
                axs[0, a].plot(rec.t_s, np.degrees(ref), color=f"C{i}", ls=":", lw=0.8)
                axs[1, a].plot(rec.t_s, np.sin(ang) - rec.sin_d[:, i, a], **kw)
                axs[0, a].set_ylabel(f"{name} (deg)")
                axs[1, a].set_ylabel(f"sin({name}) - sin({name}_d)")
    for a in range(2):
        axs[1, a].set_xlabel("t (s)")
    axs[0, 0].legend(fontsize=7)
    return _save(fig, path)


def fig_estimator(runs: list[Run], axis: int, number: int, path: Path) -> Path:
    rec0 = runs[0].rec
    n = rec0.n_vehicles
    fig, axs = _figure(2, n, f"Fig. {number}: HOSM on {AXES[axis]}: xi1 against the tracked velocity, xi2 against "
                             "the true delta (dotted)", sharex=True)
    est = [run for run in runs if run.rec.estimation]
    if not est:
        fig.text(0.5, 0.5, "no run with estimation: xi1, xi2 are not computed", ha="center")
    for r, run in enumerate(est):
        rec = run.rec
        for i in range(min(n, rec.n_vehicles)):
            c, ls = f"C{i}", STYLES[r % 4]
            axs[0, i].plot(rec.t_s, rec.meas[:, i, 3 + axis], color="k", ls=ls, lw=0.8, label=f"v_{AXES[axis]}")
            axs[0, i].plot(rec.t_s, rec.xi1[:, i, axis], color=c, ls=ls, lw=1.0, label=f"xi1, {run.label}")
            axs[1, i].plot(rec.t_s, rec.true_delta[:, i, axis], color="k", ls=":", lw=1.0, label="true delta")
            axs[1, i].plot(rec.t_s, rec.xi2[:, i, axis], color=c, ls=ls, lw=1.0, label=f"xi2, {run.label}")
    for i in range(n):
        axs[0, i].set_title(_vehicle_name(rec0, i))
        axs[0, i].set_ylabel(f"v_{AXES[axis]} (m/s)")
        axs[1, i].set_ylabel(f"delta_{AXES[axis]} (m/s^2)")
        axs[1, i].set_xlabel("t (s)")
        if est:
            rs = [run.rec for run in est if i < run.rec.n_vehicles]
            _robust_limits(axs[1, i], [x.true_delta[:, i, axis] for x in rs] + [x.xi2[:, i, axis] for x in rs],
                           [x.t_s for x in rs] * 2, 1.0)
        axs[0, i].legend(fontsize=7)
        axs[1, i].legend(fontsize=7)
    return _save(fig, path)


def write_plots(runs: list[Run], directory: Path) -> list[Path]:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise LogError("--plots needs matplotlib (pip install matplotlib)") from None
    directory.mkdir(parents=True, exist_ok=True)
    out = [fig_paths(runs, directory / "fig3_paths.png"),
           fig_positions(runs, directory / "fig4_positions.png"),
           fig_errors(runs, directory / "fig5_formation_errors.png"),
           fig_attitude(runs, directory / "fig6_attitude.png")]
    for axis in range(3):
        out.append(fig_estimator(runs, axis, 7 + axis, directory / f"fig{7 + axis}_estimator_{AXES[axis]}.png"))
    return out


def review(paths: list[str], as_json: bool = False, plots: str | None = None, csv: str | None = None,
           out: Callable[[str], None] = print, warn: Callable[[str], None] = print) -> int:
    """The `review` command: summaries to `out`, warnings to `warn`, files into the directories."""
    runs = load_runs(paths, warn)
    summaries = [summary_of(run) for run in runs]
    if as_json:
        out(json.dumps(summaries[0] if len(summaries) == 1 else summaries))
    else:
        for run, s in zip(runs, summaries, strict=True):
            lg = run.log
            out(f"== {lg.path}: {lg.command}, {len(lg.events)} events, status {lg.status or 'missing'}")
            out(format_summary(s))
        if len(runs) > 1:
            out(format_comparison(runs, summaries))
    for directory, write in ((csv, write_csv), (plots, write_plots)):
        if directory:
            try:
                written = write(runs, Path(directory))
            except OSError as exc:
                raise LogError(f"{directory}: cannot write: {exc.strerror or exc}") from None
            if not as_json:
                out(f"wrote {len(written)} files into {directory}")
    return 0
