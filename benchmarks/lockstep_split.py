"""Where a lockstep control period goes: the paper scenario, one plant process, the station here.

    python benchmarks/lockstep_split.py [--scenario paper | --vehicles N] [--duration 10] [--json]

(`--vehicles N`: `scale.py`'s swarm of N vehicles, 1 leader and N - 1 followers, 500 Hz.)

A lockstep period is a strict round trip: the station reads frame k of every vehicle, computes and
sends the commands, then the plant steps and sends frame k + 1. Per period this prints (median and
90th percentile, microseconds, over the flight); period = station_decode + station_compute +
plant_turn:

- `station_decode`: the station's receive of the frames (one poll: scan, match, convert);
- `station_compute`: frames in to commands out (controller, packing, the send syscall);
- `plant_turn`: commands out to the next frames in, less the station's decode: the plant's
  receive, step and send, and both wire crossings;
- `station_tail`: what the station does after the send (the record), during the plant's turn;
- `period`: the whole round trip.

The timings come from wrapping three of the station's methods with clock reads (about 1 us each),
so the rate printed is a little below `scale.py --target lockstep_paper_rtf`'s.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.scale import fly_sitl, swarm  # noqa: E402
from gcs_formation.scenario.parse import load_scenario  # noqa: E402
from gcs_formation.station.fleet_io import FleetIO  # noqa: E402
from gcs_formation.station.flight import Station  # noqa: E402


class Marks:
    """Clock reads around the station's receive, its send and its frame generator."""

    def __init__(self) -> None:
        self.got: list[float] = []
        self.sent: list[float] = []
        self.resumed: list[float] = []
        self.decode: list[tuple[float, float]] = []

    def install(self) -> Callable[[], None]:
        send, decode, frames = FleetIO.send_wrenches, FleetIO._decode, Station._lockstep_frames
        marks = self

        def send_wrenches(io: FleetIO, *a: Any, **k: Any) -> None:
            send(io, *a, **k)
            marks.sent.append(time.perf_counter())

        def _decode(io: FleetIO, *a: Any, **k: Any) -> None:
            t = time.perf_counter()
            decode(io, *a, **k)
            marks.decode.append((t, time.perf_counter()))

        def _lockstep_frames(st: Station, *a: Any, **k: Any) -> Iterator[Any]:
            for item in frames(st, *a, **k):
                marks.got.append(time.perf_counter())
                yield item
                marks.resumed.append(time.perf_counter())

        FleetIO.send_wrenches, FleetIO._decode = send_wrenches, _decode  # type: ignore[method-assign]
        Station._lockstep_frames = _lockstep_frames  # type: ignore[method-assign]

        def undo() -> None:
            FleetIO.send_wrenches, FleetIO._decode, Station._lockstep_frames = send, decode, frames

        return undo

    def split(self) -> dict[str, dict[str, float]]:
        n = min(len(self.got), len(self.sent), len(self.resumed)) - 1
        got, sent, res = (np.array(x[:n + 1]) for x in (self.got, self.sent, self.resumed))
        dec = np.array(self.decode)
        # The decode that completed period k + 1's frames: the last one that ended by got[k + 1].
        last = np.searchsorted(dec[:, 1], got[1:n + 1], side="right") - 1
        decode = dec[last, 1] - dec[last, 0]
        parts = {
            "station_decode": decode,
            "station_compute": sent[:n] - got[:n],
            "plant_turn": got[1:n + 1] - sent[:n] - decode,
            "station_tail": res[:n] - sent[:n],
            "period": got[1:n + 1] - got[:n],
        }
        return {k: {"median_us": float(np.median(v) * 1e6), "p90_us": float(np.percentile(v, 90) * 1e6)}
                for k, v in parts.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--vehicles", type=int, help="instead of --scenario: scale.py's swarm of this many")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    s = swarm(args.vehicles) if args.vehicles else load_scenario(args.scenario)
    marks = Marks()
    undo = marks.install()
    try:
        rec, summary = fly_sitl(s, args.duration, lockstep=True)
    finally:
        undo()
    out = {"scenario": s.name, "vehicles": len(s.vehicles), "real_time_factor":
           summary["sim_time_s"] / rec.meta["flight_wall_s"], "split": marks.split()}
    if args.json:
        print(json.dumps(out))
        return
    print(f"{s.name}, {len(s.vehicles)} vehicles, lockstep: {out['real_time_factor']:.2f}x real time "
          f"(with the clock reads)")
    print("| part of a period | median µs | p90 µs |\n| --- | --- | --- |")
    for name, v in out["split"].items():
        print(f"| {name} | {v['median_us']:.0f} | {v['p90_us']:.0f} |")


if __name__ == "__main__":
    main()
