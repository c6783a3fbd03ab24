"""Issue 6 figure: 100 paper-scenario runs of `gcs-formation study` (target: under 2 minutes on 2 cores).

    python benchmarks/bench_study.py [--runs 100] [--workers N] [--scheduler ADDRESS] [--json]

The runs are a real Monte Carlo: every controller flies runs / 4 conditions drawn with wind speed
0-15 m/s, any direction, and true mass and inertia factors 0.9-1.2 per vehicle, 20 s each, with the
results file and the three plots written as the command does. The wall time covers all of it.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

from gcs_formation.control.registry import CONTROLLERS
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.study.config import StudyConfig, parse_dist
from gcs_formation.study.runner import run_study

TARGET_S = 120.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=100, help="flights in total (a multiple of the controllers)")
    ap.add_argument("--workers", type=int, help="local worker processes (default: the machine's cores)")
    ap.add_argument("--scheduler", help="a Dask scheduler address instead of local processes")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    controllers = tuple(CONTROLLERS)
    config = StudyConfig(controllers, max(args.runs // len(controllers), 1), seed=2024,
                         wind_speed=parse_dist("0:15", "w"), wind_dir_deg=parse_dist("0:360", "d"),
                         mass=parse_dist("0.9:1.2", "m"), inertia=parse_dist("0.9:1.2", "i"))
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        result = run_study(config, load_scenario("paper"), out, workers=args.workers, scheduler=args.scheduler)
        wall = time.perf_counter() - t0
    n = len(result.rows)
    out_d = {"runs": n, "wall_time_s": wall, "per_run_s": wall / n, "target_s": TARGET_S,
             "meets_target": wall < TARGET_S * n / 100, "cores": len(os.sched_getaffinity(0)),
             "workers": args.workers, "scheduler": args.scheduler,
             "statuses": {s: sum(r["status"] == s for r in result.rows) for s in ("ok", "saturated", "diverged")}}
    if args.json:
        print(json.dumps(out_d))
        return
    print(f"{n} paper-scenario runs ({len(controllers)} controllers x {config.runs} conditions, 20 s each) in "
          f"{wall:.1f} s wall on {out_d['cores']} cores: {wall / n:.2f} s per run "
          f"(target: 100 in {TARGET_S:.0f} s, {'met' if out_d['meets_target'] else 'MISSED'})")


if __name__ == "__main__":
    main()
