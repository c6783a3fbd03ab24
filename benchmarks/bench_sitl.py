"""Issue 3 figure: the SITL path in lockstep, multi-process over UDP, paper scenario wall time.

    python benchmarks/bench_sitl.py [--duration 20] [--processes 1|3] [--json]

--processes 1: one sitl-plant process hosts the three vehicles; 3: one process per vehicle. The
wall time covers the scenario's flight only (not connecting, configuring or landing).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs_formation.formation_controller import FormationController
from gcs_formation.log.metrics import summarize
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.station.flight import Station
from tests.sitl_helpers import plant_process


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--processes", type=int, choices=(1, 3), default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    s = load_scenario("paper")
    with contextlib.ExitStack() as stack:
        if args.processes == 1:
            addresses = stack.enter_context(plant_process([1, 2, 3]))
        else:
            addresses = {}
            for sysid in (1, 2, 3):
                addresses.update(stack.enter_context(plant_process([sysid])))
        station = Station(s, addresses)
        stack.callback(station.close)
        station.connect(15.0)
        station.configure()
        station.arm()
        rec = station.fly(FormationController(s), lockstep=True, duration_s=args.duration)
    flight_wall = rec.meta["flight_wall_s"]  # the scenario part, without the landing
    summary = summarize(rec, s.name, flight_wall)
    result = {"processes": args.processes, "sim_time_s": summary["sim_time_s"], "wall_time_s": flight_wall,
              "real_time_factor": summary["sim_time_s"] / flight_wall}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"SITL lockstep, paper scenario, {args.processes} plant process(es) + ground station: "
              f"{result['sim_time_s']:.1f} s simulated in {flight_wall:.2f} s wall "
              f"({result['real_time_factor']:.2f}x real time)")


if __name__ == "__main__":
    main()
