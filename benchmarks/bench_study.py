"""Issue 17 figures: paper-scenario studies with `gcs-formation study`'s batched runs.

    python benchmarks/bench_study.py [--runs 1000] [--each 100] [--workers N] [--scheduler ADDRESS] [--json]

Two studies, each a real Monte Carlo (wind speed 0-15 m/s, any direction, true mass and inertia
factors 0.9-1.2 per vehicle, 20 s each), with the results file and the three plots written as the
command does; the wall time covers all of it:

- `--runs` runs of one controller (backstepping-hosm; target: 1000 in 60 s on 2 cores);
- `--each` runs of each of the four controllers (target: 100 each in 30 s).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

from gcs_formation.control.registry import CONTROLLERS, DEFAULT_CONTROLLER
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.study.config import StudyConfig, parse_dist
from gcs_formation.study.runner import run_study

TARGET_ONE_S_PER_1000 = 60.0
TARGET_EACH_S_PER_100 = 30.0


def study(controllers: tuple[str, ...], runs: int, workers: int | None, scheduler: str | None) -> dict:
    config = StudyConfig(controllers, runs, seed=2024, wind_speed=parse_dist("0:15", "w"),
                         wind_dir_deg=parse_dist("0:360", "d"), mass=parse_dist("0.9:1.2", "m"),
                         inertia=parse_dist("0.9:1.2", "i"))
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        result = run_study(config, load_scenario("paper"), out, workers=workers, scheduler=scheduler)
        wall = time.perf_counter() - t0
    return {"controllers": list(controllers), "runs": len(result.rows), "wall_time_s": round(wall, 2),
            "per_run_s": round(wall / len(result.rows), 4),
            "statuses": {s: sum(r["status"] == s for r in result.rows)
                         for s in ("ok", "lost", "saturated", "diverged")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=1000, help="runs of one controller (0: skip)")
    ap.add_argument("--each", type=int, default=100, help="runs of each of the four controllers (0: skip)")
    ap.add_argument("--workers", type=int, help="local worker processes (default: the machine's cores)")
    ap.add_argument("--scheduler", help="a Dask scheduler address instead of local processes")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out: dict = {"cores": len(os.sched_getaffinity(0)), "workers": args.workers, "scheduler": args.scheduler}
    if args.runs > 0:
        one = study((DEFAULT_CONTROLLER,), args.runs, args.workers, args.scheduler)
        one["target_s"] = TARGET_ONE_S_PER_1000 * args.runs / 1000
        one["meets_target"] = one["wall_time_s"] <= one["target_s"]
        out["one_controller"] = one
    if args.each > 0:
        each = study(tuple(CONTROLLERS), args.each, args.workers, args.scheduler)
        each["target_s"] = TARGET_EACH_S_PER_100 * args.each / 100
        each["meets_target"] = each["wall_time_s"] <= each["target_s"]
        out["four_controllers"] = each
    if args.json:
        print(json.dumps(out))
        return
    for key, what in (("one_controller", "of one controller"), ("four_controllers", "of each of 4 controllers")):
        if key in out:
            r = out[key]
            n = r["runs"] // len(r["controllers"])
            print(f"{n} paper-scenario runs {what} (20 s each): {r['wall_time_s']:.1f} s wall on {out['cores']} cores, "
                  f"{r['per_run_s']:.3f} s per run (target {r['target_s']:.0f} s: "
                  f"{'met' if r['meets_target'] else 'MISSED'}); {r['statuses']}")


if __name__ == "__main__":
    main()
