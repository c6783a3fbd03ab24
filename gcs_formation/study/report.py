"""A study's results: the CSV of its rows, the summary table per controller, and its figures."""

from __future__ import annotations

import csv
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from gcs_formation.study.config import Row, StudyConfig

_MARK = {"ok": "", "saturated": " S", "lost": " L", "diverged": " D"}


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
