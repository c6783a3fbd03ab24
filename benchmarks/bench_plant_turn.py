"""Where a lockstep plant turn goes, in-process, by vehicle count: the receive of one datagram holding
every vehicle's command (as a station on one socket sends them), the control period, the frames.

    python benchmarks/bench_plant_turn.py [--vehicles 3,21,101] [--rounds 200] [--repeat 7] [--json]

One plant `Server` in this process (lockstep, every vehicle armed and flying wrenches offboard); a
loopback socket plays the station. Per round: the station sends the commands (stamped with each
vehicle's frame) and the server receives them (`Server._receive`: read, decode, check, hold), steps
(`_control_period`) and sends the frames (`_send_frames`); the station drains them. Printed per
part: microseconds per turn, the best of --repeat runs of --rounds turns (the machine may be
shared: the best is the least disturbed). Not timed: building the commands, the station's drain.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.plant_harness import armed_plant
from mavlink_dialect import mavlink
from sitl_plant.physics.params import VehicleParams

PARTS = ("receive", "control", "frames")


def turn_us(n: int, rounds: int, repeat: int) -> dict[str, float]:
    with armed_plant(n, "bench_plant_turn") as plant:
        srv, eps, mav = plant.srv, plant.srv.endpoints, plant.mav
        hover = VehicleParams().hover_thrust_n
        best = dict.fromkeys(PARTS, float("inf"))
        now = 0.0
        for run in range(repeat + 1):  # run 0 warms up (offboard, caches), not counted
            total = dict.fromkeys(PARTS, 0.0)
            for _ in range(rounds):
                now += 0.002
                data = b"".join(mavlink.MAVLink_thrust_torque_target_message(ep.frame_us, ep.sysid, 1, 1.2 * hover,
                                                                             [0.01, 0.0, 0.0]).pack(mav) for ep in eps)
                t0 = time.perf_counter()
                plant.receive(data, now)
                t1 = time.perf_counter()
                if not all(ep.has_command for ep in eps):
                    raise SystemExit("bench_plant_turn: a command was not taken")
                srv._control_period(now, realtime=False)
                t2 = time.perf_counter()
                srv._send_frames(now)
                t3 = time.perf_counter()
                plant.drain()
                for part, dt in zip(PARTS, (t1 - t0, t2 - t1, t3 - t2), strict=True):
                    total[part] += dt
            if run:
                best = {p: min(best[p], total[p] / rounds * 1e6) for p in PARTS}
        return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", default="3,21,101")
    ap.add_argument("--rounds", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for n in (int(x) for x in args.vehicles.split(",")):
        parts = turn_us(n, args.rounds, args.repeat)
        rows.append({"vehicles": n, **{f"{p}_us": round(v, 1) for p, v in parts.items()},
                     "turn_us": round(sum(parts.values()), 1),
                     "per_vehicle_us": round(sum(parts.values()) / n, 2)})
    if args.json:
        print(json.dumps(rows))
        return
    print("| vehicles | receive µs | control µs | frames µs | turn µs | per vehicle µs |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['vehicles']} | {r['receive_us']} | {r['control_us']} | {r['frames_us']} | {r['turn_us']} | "
              f"{r['per_vehicle_us']} |")


if __name__ == "__main__":
    main()
