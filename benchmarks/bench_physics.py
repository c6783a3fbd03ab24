"""Physics cost per vehicle-step (microseconds) for 1, 10 and 100 vehicles in one process.

Two paths, both at the plant's 1 ms RK4 step with the paper's wind on every vehicle:

- `Plant.step`: what the in-process simulator and the SITL server pay, the wind query included
  (one `PaperWind.wind_enu` per step for the whole fleet, then one `step_fleet` call);
- `step_fleet`: the raw compiled kernel alone, wind held, n steps in one call.

The vehicles start at 20 m with thrust = true weight and a small torque (so the rotors differ) and
are put back there before every repeat, so they are always flying: the ground shortcut, which is
much cheaper, is never taken. Numba compiles (or loads its cache) during a warm-up that is not
timed; each figure is the best of several repeats.

    python benchmarks/bench_physics.py [--json] [--steps N] [--repeats R] [--fleets 1 10 100]

Targets: <= 30 us for one vehicle, <= 5 us per vehicle-step at 100 vehicles.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl_plant.physics.dynamics import step_fleet
from sitl_plant.physics.params import PAPER_VARIATION, InitialState, VehicleParams
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.wind import PaperWind, WindParams

TARGET_SINGLE_US = 30.0
TARGET_FLEET_US = 5.0
TARGET_FLEET_N = 100


def make_plant(n: int) -> Plant:
    params = [VehicleParams().varied(PAPER_VARIATION, PAPER_VARIATION) for _ in range(n)]
    side = math.ceil(math.sqrt(n))
    initial = [InitialState(pos_enu_m=(2.0 * (i % side), 2.0 * (i // side), 20.0)) for i in range(n)]
    winds = [WindParams(speed_mps=10.0 if i == 0 else 5.0, direction_rad=7.0 * math.pi / 4.0) for i in range(n)]
    plant = Plant(params, initial, wind=PaperWind(winds, seed=1))
    start(plant)
    return plant


def start(plant: Plant) -> None:
    plant.reset()
    for i, p in enumerate(plant.params):
        plant.set_command(i, p.mass_kg * p.gravity_mps2, np.array([1e-3, -1e-3, 1e-4]))


def _best(fn, repeats: int, setup=None) -> float:
    best = math.inf
    for _ in range(repeats):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench(n: int, steps: int, repeats: int) -> dict[str, float]:
    plant = make_plant(n)
    plant.step(10)  # warm-up: compile or load the kernels
    plant.wind.wind_enu(steps * plant.physics_dt_s, plant.state[:, 0:3])  # fill the noise table
    plant_s = _best(lambda: plant.step(steps), repeats, setup=lambda: start(plant))
    airborne = bool(np.all(plant.state[:, 2] > 1.0))
    # The raw kernel on the same start, with the wind of the first step held.
    start(plant)
    X0 = plant.state.copy()
    X = X0.copy()
    W = plant.rotor_cmd.copy()
    wind = plant.wind_now.copy()
    P = plant._P.copy()
    step_fleet(X, W, wind, P, plant.physics_dt_s, 1)

    def reset_x() -> None:
        X[:] = X0

    kernel_s = _best(lambda: step_fleet(X, W, wind, P, plant.physics_dt_s, steps), repeats, setup=reset_x)
    airborne = airborne and bool(np.all(X[:, 2] > 1.0))
    # The wind query alone, as Plant.step makes it.
    pos = plant.state[:, 0:3]
    t0 = plant.t_s
    dt = plant.physics_dt_s

    def winds() -> None:
        for k in range(steps):
            plant.wind.wind_enu(t0 + k * dt, pos)

    wind_s = _best(winds, repeats)
    if not airborne:
        raise RuntimeError("a vehicle reached the ground: the figures would time the resting shortcut")
    per = 1e6 / (steps * n)
    return {"n": n, "steps": steps, "plant_us": plant_s * per, "kernel_us": kernel_s * per,
            "wind_us": wind_s * per, "plant_step_us": plant_s * 1e6 / steps}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--steps", type=int, default=1000,
                    help="physics steps per timed repeat, at most 3000 (3 s aloft; default 1000)")
    ap.add_argument("--repeats", type=int, default=5, help="repeats, best kept (default 5)")
    ap.add_argument("--fleets", type=int, nargs="+", default=[1, 10, 100], help="fleet sizes")
    args = ap.parse_args(argv)
    rows = [bench(n, args.steps, args.repeats) for n in args.fleets]
    checks = {}
    for r in rows:
        if r["n"] == 1:
            checks["single_plant_us<=30"] = r["plant_us"] <= TARGET_SINGLE_US
        if r["n"] == TARGET_FLEET_N:
            checks["fleet100_plant_us<=5"] = r["plant_us"] <= TARGET_FLEET_US
    ok = all(checks.values())
    if args.json:
        print(json.dumps({"unit": "microseconds per vehicle-step", "physics_dt_s": 0.001, "rows": rows,
                          "targets": {"single_us": TARGET_SINGLE_US, "fleet100_us": TARGET_FLEET_US},
                          "checks": checks, "ok": ok, "python": platform.python_version(),
                          "machine": platform.machine()}, indent=2))
    else:
        print(f"physics cost per vehicle-step (us), RK4 at 1 kHz, best of {args.repeats} x {args.steps} steps")
        print(f"{'vehicles':>8} {'Plant.step':>11} {'step_fleet':>11} {'wind query':>11} {'Plant.step/step':>16}")
        for r in rows:
            print(f"{r['n']:>8} {r['plant_us']:>11.2f} {r['kernel_us']:>11.2f} {r['wind_us']:>11.2f} "
                  f"{r['plant_step_us']:>14.1f}us")
        for name, passed in checks.items():
            print(f"target {name}: {'met' if passed else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
