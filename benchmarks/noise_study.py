"""Issue 17's study: each controller against sensor noise and against turbulence (the paper's open question:
how do the HOSM estimators, which differentiate what they see, hold up against real measurements?).

    python benchmarks/noise_study.py [--runs 10] [--out docs/figures] [--json]

Every controller flies `--runs` paper-scenario runs (20 s, the paper's wind, a fresh wind-noise seed per
run, paired across controllers) at each sensor noise level (a factor on `study.config.REFERENCE_SENSORS`:
level 1 is 5 cm, 5 cm/s, 0.5 deg and 0.01 rad/s of white noise) with still turbulence, and at each
Dryden turbulence intensity (W20, m/s) with perfect sensors. It prints a markdown table of medians per
controller and level (formation RMS error, the estimator's RMS error, thrust and torque RMS, time with a
rotor saturated) and writes two figures, `sensor-noise.png` and `turbulence.png`, into --out.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from gcs_formation.control.registry import CONTROLLERS
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.study.config import StudyConfig, parse_dist
from gcs_formation.study.runner import run_study

NOISE_LEVELS = (0.0, 0.25, 0.5, 1.0, 2.0)
TURBULENCE_W20 = (0.0, 5.0, 10.0, 15.0)
METRICS = (("formation_rms_m", "formation RMS (cm)", 100.0), ("estimator_rms", "estimator RMS (m/s^2)", 1.0),
           ("thrust_rms_n", "thrust RMS (N)", 1.0), ("torque_rms_nm", "torque RMS (mN.m)", 1000.0),
           ("saturated_frac", "rotor saturated (%)", 100.0))
"""(row key, table heading, scale): the medians reported; "runs not ok" counts lost, saturated (a rotor at
its limit for more than half the window) and diverged runs."""


def sweep(factor: str, levels: tuple[float, ...], runs: int) -> dict[str, dict[float, dict[str, float]]]:
    """Median of each metric per controller and level (a study per level, the same seed: paired air)."""
    out: dict[str, dict[float, dict[str, float]]] = {c: {} for c in CONTROLLERS}
    for level in levels:
        config = StudyConfig(tuple(CONTROLLERS), runs, seed=17, **{factor: parse_dist(repr(level), factor)})
        with tempfile.TemporaryDirectory() as tmp:
            rows = run_study(config, load_scenario("paper"), tmp, plots=False).rows
        for c in CONTROLLERS:
            mine = [r for r in rows if r["controller"] == c]
            out[c][level] = {key: _median([r[key] for r in mine]) for key, _, _ in METRICS}
            out[c][level]["lost"] = float(sum(r["status"] != "ok" for r in mine))
    return out


def _median(values: list) -> float:
    """The median of the numbers given (None: the controller has no estimator), NaN if none."""
    xs = [float(v) for v in values if v is not None]
    return float(np.median(xs)) if xs else float("nan")


def table(result: dict[str, dict[float, dict[str, float]]], what: str) -> str:
    lines = [f"| controller | {what} | " + " | ".join(label for _, label, _ in METRICS) + " | runs not ok |",
             "| --- | --- |" + " --- |" * (len(METRICS) + 1)]
    for c, by_level in result.items():
        for level, m in by_level.items():
            cells = ["-" if np.isnan(m[key]) else f"{m[key] * scale:.3g}" for key, _, scale in METRICS]
            lines.append(f"| {c} | {level:g} | " + " | ".join(cells) + f" | {m['lost']:.0f} |")
    return "\n".join(lines)


def figure(result: dict[str, dict[float, dict[str, float]]], xlabel: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    for n, (c, by_level) in enumerate(result.items()):
        x = list(by_level)
        for ax, (key, label, scale) in zip(axs, (METRICS[0], METRICS[1], METRICS[3]), strict=True):
            y = [by_level[v][key] * scale for v in x]
            if not all(np.isnan(y)):
                ax.plot(x, y, "o-", color=f"C{n}", label=c)
            ax.set_xlabel(xlabel)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
    axs[0].legend(fontsize=8)
    fig.suptitle(f"Paper scenario, medians of the runs at each level: against {xlabel}")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=10, help="runs per controller and level")
    ap.add_argument("--out", default="docs/figures", help="directory for the two figures")
    ap.add_argument("--json", action="store_true", help="print the medians as JSON instead of tables")
    args = ap.parse_args()
    noise = sweep("sensor_noise", NOISE_LEVELS, args.runs)
    turb = sweep("turbulence", TURBULENCE_W20, args.runs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    figure(noise, "sensor noise level", out / "sensor-noise.png")
    figure(turb, "turbulence W20 (m/s)", out / "turbulence.png")
    if args.json:
        print(json.dumps({"sensor_noise": noise, "turbulence": turb}))
        return
    print(table(noise, "noise level"))
    print()
    print(table(turb, "W20 (m/s)"))


if __name__ == "__main__":
    main()
