"""Issue 3 figures: in-process paper scenario wall time, and controller cost per vehicle per update.

    python benchmarks/bench_controller.py [--json] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from gcs_formation.formation_controller import FormationController
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import build_plant, simulate


def controller_cost_us(name: str, updates: int = 5000) -> tuple[int, float]:
    """Mean cost of FormationController.update per vehicle (us), on states from a real flight."""
    s = load_scenario(name)
    plant = build_plant(s)
    ctrl = FormationController(s)
    # Fly 2 s first so that the states are airborne, not resting on the ground.
    for k in range(1000):
        out = ctrl.update(k * s.control_period_s, plant.state[:, :12])
        plant.set_commands(out[:, 0:4])
        plant.step(s.steps_per_control)
    meas = plant.state[:, :12].copy()
    t0 = time.perf_counter()
    for k in range(updates):
        ctrl.update(2.0 + k * s.control_period_s, meas)
    dt = time.perf_counter() - t0
    return len(s.vehicles), dt / updates / len(s.vehicles) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    s = load_scenario("paper")
    simulate(s, True, duration_s=0.1)  # compile / load the numba cache
    walls = {est: min(simulate(s, est)[1] for _ in range(args.repeats)) for est in (True, False)}
    cost = dict(controller_cost_us(n) for n in ("paper", "swarm21"))
    result = {
        "paper_in_process_wall_s": walls[True],
        "paper_in_process_wall_s_no_estimation": walls[False],
        "paper_real_time_factor": s.duration_s / walls[True],
        "controller_us_per_vehicle_update": {str(k): v for k, v in cost.items()},
        "numpy": np.__version__,
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"paper scenario in-process (3 vehicles, 20 s, 1 kHz physics, 500 Hz control): "
          f"{walls[True]:.3f} s wall ({result['paper_real_time_factor']:.0f}x real time), "
          f"{walls[False]:.3f} s without estimation")
    for n, us in cost.items():
        print(f"controller cost: {us:.2f} us per vehicle per update at {n} vehicles")


if __name__ == "__main__":
    main()
