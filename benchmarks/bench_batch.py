"""Where a batched study's time goes: one paper run flown alone against a batch of runs flown side by
side (`simulate.simulate_batch`, with each run's results row), and the batch's profile by part.

    python benchmarks/bench_batch.py [--runs 32] [--json]

The runs are a study's (wind 0-15 m/s, any direction, mass and inertia 0.9-1.2, 20 s each). The
profile's shares are of the batch's own time under cProfile, which slows the Python parts a little.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import time

from gcs_formation.scenario.parse import load_scenario
from gcs_formation.study.config import StudyConfig, Task, parse_dist, plan
from gcs_formation.study.runner import fly_batch, fly_task

PARTS = {"compiled periods": ("fly_periods_backstepping", "fly_periods_pid"),
         "controller": ("formation_steps",), "physics": ("step_fleet_stages", "step_fleet_winds"),
         "record": ("write_row", "append"), "truth": ("true_outputs",),
         "wind": ("_paper_wind", "wind_enu", "_paper_winds", "winds_at"), "rows": ("_row",)}
"""Profile entries (function names) of each part; the rest is the control loop's own Python. A paper
run's periods are compiled chunks (`periods.fly_periods_*`: truth, controller, record, mixer and physics
in one entry); the other parts are the Python loop's, for runs that need it."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=32)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    s = load_scenario("paper")
    config = StudyConfig(("backstepping-hosm",), args.runs, seed=2024, wind_speed=parse_dist("0:15", "w"),
                         wind_dir_deg=parse_dist("0:360", "d"), mass=parse_dist("0.9:1.2", "m"),
                         inertia=parse_dist("0.9:1.2", "i"))
    tasks = [Task(k, "backstepping-hosm", c, s, 20.0, config.fail_error_m, config.fail_saturation)
             for k, c in enumerate(plan(config, s))]
    fly_batch(tasks[:2])  # compiled kernels loaded, not timed
    t0 = time.perf_counter()
    fly_task(tasks[0])
    alone = time.perf_counter() - t0
    t0 = time.perf_counter()
    fly_batch(tasks)
    batched = (time.perf_counter() - t0) / len(tasks)
    prof = cProfile.Profile()
    prof.runcall(fly_batch, tasks)
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in stats.values())  # tottime of every entry
    # Own time of each part's entries; the rows' with everything they call (summaries, errors).
    shares = {part: sum(v[3 if part == "rows" else 2] for (_, _, name), v in stats.items() if name in names) / total
              for part, names in PARTS.items()}
    shares["other"] = 1.0 - sum(shares.values())
    out = {"runs": len(tasks), "alone_s_per_run": round(alone, 4), "batched_s_per_run": round(batched, 4),
           "shares": {k: round(v, 3) for k, v in shares.items()}}
    if args.json:
        print(json.dumps(out))
        return
    print(f"one paper run alone {alone:.3f} s; in a batch of {len(tasks)} {batched:.3f} s per run "
          f"({alone / batched:.1f}x); the batch's time: "
          + ", ".join(f"{k} {100 * v:.0f} %" for k, v in shares.items() if v >= 0.005))


if __name__ == "__main__":
    main()
