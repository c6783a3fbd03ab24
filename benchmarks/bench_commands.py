"""The plant's command receive, compiled decode against pymavlink, by the number of wrenches a
datagram holds (what `sitl_plant.server._BATCH_MIN_BYTES` is chosen from).

    python benchmarks/bench_commands.py [--vehicles 1,2,3,5,10] [--rounds 5000]

One plant `Server` in this process (lockstep, all vehicles armed, nothing stepped); per round a
socket on loopback sends one datagram with a THRUST_TORQUE_TARGET for every vehicle, stamped with
its frame, and the server receives, decodes, checks and holds them (`Server._receive`). Printed:
microseconds per datagram, the send and read included, for each decoder.
"""

from __future__ import annotations

import argparse
import sys
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.plant_harness import armed_plant
from mavlink_dialect import mavlink
from sitl_plant.wire import server as server_mod


def per_datagram_us(n: int, rounds: int, compiled: bool) -> float:
    saved = server_mod._BATCH_MIN, server_mod._BATCH_MIN_BYTES
    try:
        with armed_plant(n, "bench_commands") as plant:
            srv, eps, mav = plant.srv, plant.srv.endpoints, plant.mav
            hover = srv.plant.params[0].hover_thrust_n
            data = b"".join(mavlink.MAVLink_thrust_torque_target_message(ep.frame_us, ep.sysid, 1, hover,
                                                                         [0.01, 0.0, 0.0]).pack(mav) for ep in eps)
            server_mod._BATCH_MIN, server_mod._BATCH_MIN_BYTES = (1, 1) if compiled else (10**9, 10**9)

            def one() -> None:
                for ep in eps:
                    ep.has_command = False
                plant.receive(data, 0.0)

            one()
            if not all(ep.has_command for ep in eps):
                raise RuntimeError("bench_commands: a command was not taken")
            return timeit.timeit(one, number=rounds) / rounds * 1e6
    finally:
        server_mod._BATCH_MIN, server_mod._BATCH_MIN_BYTES = saved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", default="1,2,3,5,10")
    ap.add_argument("--rounds", type=int, default=5000)
    args = ap.parse_args()
    print("| wrenches per datagram | bytes | compiled decode µs | pymavlink µs |\n| --- | --- | --- | --- |")
    for n in (int(x) for x in args.vehicles.split(",")):
        fast, slow = per_datagram_us(n, args.rounds, True), per_datagram_us(n, args.rounds, False)
        print(f"| {n} | {40 * n} | {fast:.1f} | {slow:.1f} |")


if __name__ == "__main__":
    main()
