"""Subcommands of the controller comparison and robustness studies: `study`, and `--controller`.

    gcs-formation study --scenario paper --controllers all --runs 25 --seed 1 --out DIR [--json]
    gcs-formation study --scenario paper --controllers all --sweep wind --out DIR    # 0..15 m/s
    gcs-formation simulate --scenario paper --controller pid

Bad input (a range, a controller, a scheduler that does not answer) exits with 2 and one line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import TextIO

from gcs_formation.control.registry import CONTROLLERS


class ProgressBar:
    """A one-line progress bar on a stream (a TTY redraws in place; a log gets a line every 10 %)."""

    def __init__(self, stream: TextIO, width: int = 30) -> None:
        self.stream, self.width = stream, width
        self.tty = stream.isatty()
        self.t0 = time.perf_counter()
        self._last_decile = -1

    def __call__(self, done: int, total: int) -> None:
        frac = done / total if total else 1.0
        decile = int(frac * 10)
        if not self.tty and decile == self._last_decile and done < total:
            return
        self._last_decile = decile
        fill = round(self.width * frac)
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / done * (total - done) if done else 0.0
        line = f"[{'#' * fill}{'.' * (self.width - fill)}] {done}/{total} runs  {elapsed:5.1f} s  eta {eta:5.1f} s"
        self.stream.write(("\r" + line if self.tty else line + "\n") + ("\n" if self.tty and done >= total else ""))
        self.stream.flush()


def _int(text: str, option: str, lo: int = 0) -> int:
    from gcs_formation.study.config import StudyError

    try:
        v = int(text)
    except ValueError:
        raise StudyError(f"{option}: expected an integer, got {text!r}") from None
    if v < lo:
        raise StudyError(f"{option}: must be >= {lo}, got {v}")
    return v


def _float(text: str, option: str) -> float:
    from gcs_formation.study.config import StudyError

    try:
        return float(text)
    except ValueError:
        raise StudyError(f"{option}: expected a number, got {text!r}") from None


def cmd_study(args: argparse.Namespace) -> int:
    from gcs_formation.scenario.parse import load_scenario
    from gcs_formation.study.config import StudyConfig, controller_names, parse_dist
    from gcs_formation.study.runner import run_study

    def dist(text: str | None, option: str, **bounds: float | bool) -> object:
        return None if text is None else parse_dist(text, option, **bounds)  # type: ignore[arg-type]

    sweep = args.sweep
    config = StudyConfig(
        controllers=controller_names(args.controllers),
        runs=_int(args.runs if args.runs is not None else ("16" if sweep else "10"), "--runs", lo=1),
        seed=_int(args.seed, "--seed"),
        wind_speed=dist(args.wind_speed, "--wind-speed", lo=0.0, hi=60.0),  # type: ignore[arg-type]
        wind_dir_deg=dist(args.wind_dir, "--wind-dir", lo=-720.0, hi=720.0),  # type: ignore[arg-type]
        wind_vertical=dist(args.wind_vertical, "--wind-vertical", lo=-20.0, hi=20.0),  # type: ignore[arg-type]
        mass=dist(args.mass, "--mass", lo=0.0, hi=10.0, strict_lo=True),  # type: ignore[arg-type]
        inertia=dist(args.inertia, "--inertia", lo=0.0, hi=10.0, strict_lo=True),  # type: ignore[arg-type]
        sensor_noise=dist(args.sensor_noise, "--sensor-noise", lo=0.0, hi=100.0),  # type: ignore[arg-type]
        turbulence=dist(args.turbulence, "--turbulence", lo=0.0, hi=60.0),  # type: ignore[arg-type]
        sweep=sweep,
        noise_seed=None if args.noise_seed is None else _int(args.noise_seed, "--noise-seed"),
        duration_s=args.duration,
        fail_error_m=_float(args.fail_error, "--fail-error"),
        fail_saturation=_float(args.fail_saturation, "--fail-saturation"),
    )
    workers = None if args.workers is None else _int(args.workers, "--workers", lo=1)
    scenario = load_scenario(args.scenario)
    if args.frame:
        scenario = scenario.with_frame(args.frame)
    progress = None if args.json else ProgressBar(sys.stderr)
    result = run_study(config, scenario, args.out, workers=workers, scheduler=args.scheduler, fmt=args.format,
                       plots=not args.no_plots, progress=progress)
    if args.json:
        print(json.dumps({"runs": len(result.rows), "wall_time_s": result.wall_time_s,
                          "results": str(result.results), "plots": [str(p) for p in result.plots]}))
    else:
        print(result.summary)
        print(f"\n{len(result.rows)} runs in {result.wall_time_s:.1f} s; results {result.results}; "
              f"plots {', '.join(str(p) for p in result.plots) or 'none'}")
    return 0


def add_commands(sub: argparse._SubParsersAction, common: Callable[[argparse.ArgumentParser], None]) -> None:
    """Register this module's subcommands on the `gcs-formation` parser, and the `--controller` hook of
    the flight commands (their scenario's controller is overridden in `cli.common.scenario_from_args`)."""
    names = ", ".join(CONTROLLERS)
    for name in ("simulate", "fly"):
        if name in sub.choices:
            sub.choices[name].add_argument("--controller", metavar="NAME",
                                           help=f"fly this controller instead of the scenario's ({names})")

    p = sub.add_parser("study", help="Monte Carlo study of controllers over wind and vehicle spreads, in-process",
                       description="Every controller flies every drawn condition (paired runs). A DIST is X, "
                       "LO:HI (uniform), uniform:LO:HI, normal:MEAN:STD or choice:A,B,...; a factor left out "
                       "keeps the scenario's value. Writes results.csv (one row a run), summary.txt and plots "
                       "into --out.")
    p.add_argument("--scenario", default="paper", help="built-in name (paper, paper-yaw, swarm21) or a TOML path")
    p.add_argument("--controllers", default="all", metavar="LIST", help=f"comma-separated, or all ({names})")
    p.add_argument("--runs", metavar="N", help="conditions, each flown by every controller (default 10; "
                   "a sweep: grid points, default 16)")
    p.add_argument("--seed", default="0", metavar="S", help="study seed: every draw derives from it")
    p.add_argument("--out", default="study", metavar="DIR", help="directory for results, summary and plots")
    p.add_argument("--sweep", choices=("wind",), help="wind: the wind speed on an even grid over --wind-speed "
                   "(default 0:15), the other factors as given")
    p.add_argument("--wind-speed", metavar="DIST", help="mean wind speed (m/s), the same for every vehicle")
    p.add_argument("--wind-dir", metavar="DIST", help="wind direction (deg, ENU, the wind's velocity vector)")
    p.add_argument("--wind-vertical", metavar="DIST", help="vertical wind (m/s); off by default")
    p.add_argument("--mass", metavar="DIST", help="true/nominal mass factor, drawn per vehicle")
    p.add_argument("--inertia", metavar="DIST", help="true/nominal inertia factor, drawn per vehicle")
    p.add_argument("--sensor-noise", metavar="DIST", help="sensor noise level, a factor on the reference "
                   "sensors (1: 5 cm, 5 cm/s, 0.5 deg, 0.01 rad/s white noise); off by default")
    p.add_argument("--turbulence", metavar="DIST", help="Dryden turbulence: the wind speed at 6 m, W20 (m/s); "
                   "off by default")
    p.add_argument("--noise-seed", metavar="N", help="one wind-noise seed for every run (default: one drawn per "
                   "condition; a sweep keeps the scenario's)")
    p.add_argument("--frame", choices=("full", "yaw"), help="override the scenario's formation frame")
    p.add_argument("--duration", type=float, metavar="S", help="override the scenario's duration (s)")
    p.add_argument("--workers", metavar="N", help="local worker processes (default: the machine's cores)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on this Dask distributed scheduler "
                   "(tcp://HOST:PORT; needs skein[cluster])")
    p.add_argument("--format", default="csv", choices=("csv", "parquet"), help="results file (parquet needs pyarrow)")
    p.add_argument("--fail-error", default="1.0", metavar="M", help="largest error (m) above which a run diverged")
    p.add_argument("--fail-saturation", default="0.5", metavar="FRAC",
                   help="saturated time fraction above which a run failed by saturation")
    p.add_argument("--no-plots", action="store_true", help="write no figures")
    p.add_argument("--json", action="store_true", help="print one JSON object (runs, wall_time_s, results, plots); "
                   "no progress bar")
    p.set_defaults(func=cmd_study)
