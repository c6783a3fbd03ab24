"""Issue 7: swarm scale. One command, three targets, and a scaling table.

    python benchmarks/scale.py --json      # the three targets, one JSON object, in under a minute
    python benchmarks/scale.py             # the targets and the scaling table (1 to 200 vehicles),
                                           # and its plot, docs/figures/scale.png
    python benchmarks/scale.py --realtime-only | --table-only
    python benchmarks/scale.py --busy 1 --json   # each target quiet, then beside 1 busy loop (issue 16)
    python benchmarks/scale.py --busy 1 --json --rt-priority 20   # the real-time targets' loops under
                                                                  # SCHED_FIFO (the plant 20, the station 21)

`--busy N` starts N busy loops (`python -c "while True: pass"`, what a user's editor, browser or
second job looks like), measures every target beside them, stops them, and gives the quiet and the
busy figures in one JSON object. Each figure is the median of `--repeats` runs (3 by default), each
in a fresh process.

Targets:

- real time: 1 leader + 100 followers (`swarm21 --followers 100 --shape grid`, 100 Hz control,
  1 kHz physics), one `sitl-plant` process hosting the 101 vehicles, the ground station in this
  process: share of control periods met, p99 telemetry-to-command latency, and whether the formation
  held (every follower within 10 cm RMS and 30 cm of its slot after take-off, no link lost);
- lockstep, 1 leader + 20 followers (`swarm21`, 500 Hz control): simulated s per wall s;
- lockstep, the paper scenario, plant and ground station in separate processes: simulated s per wall s;
- lockstep, 1 leader + 100 followers, 500 Hz, one plant process: simulated s per wall s;
- real time, 1 leader + 200 followers at 100 Hz in one plant process (as the first target).

The scaling table gives the cost of one control period against the number of vehicles, in-process
(physics and controller) and over MAVLink in lockstep (one plant process + the station), with the
anchors' published real-time factors beside it. Wall times cover the flight (not connecting,
configuring or landing).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs_formation.formation_controller import FormationController  # noqa: E402
from gcs_formation.log.metrics import summarize  # noqa: E402
from gcs_formation.scenario.model import Scenario  # noqa: E402
from gcs_formation.scenario.parse import load_scenario  # noqa: E402
from gcs_formation.simulate import simulate  # noqa: E402
from gcs_formation.station.flight import Station  # noqa: E402
from sitl_plant.common.priority import run_at_priority  # noqa: E402
from tests.sitl_helpers import child_pids, plant_process  # noqa: E402

ANCHORS = [
    ("ArduPilot SITL (1 vehicle per process)", 1, 20.0),
    ("PX4 + Gazebo", 4, 0.2),
    ("gym-pybullet-drones", 1, 15.5),
    ("gym-pybullet-drones", 10, 2.1),
]
"""(simulator, vehicles, real-time factor) as the issue quotes their published figures."""

STABLE_RMS_M = 0.10
STABLE_MAX_M = 0.30


def at_rate(s: Scenario, control_hz: float) -> Scenario:
    return replace(s, control_period_s=1.0 / control_hz)


def swarm(n_vehicles: int, control_hz: float = 500.0) -> Scenario:
    base = at_rate(load_scenario("swarm21"), control_hz)
    if n_vehicles == 1:  # the leader alone
        return replace(base, name="swarm21-leader", vehicles=(base.vehicles[base.leader_index],))
    return base if n_vehicles == 21 and control_hz == 500.0 else base.with_followers(n_vehicles - 1, "grid", 1.0)


def fly_sitl(s: Scenario, duration_s: float, lockstep: bool, vehicles_per_process: int | None = None,
             rt_priority: int | None = None):
    """Plant process(es) + this process's station; returns (record, summary). Both sides keep their
    default lockstep spin (poll without sleeping for 0.5 ms): with a core each that is the fastest
    (paper, idle machine: 4.5x spinning, 2.6x blocking); with other work on the cores it is the
    slowest (at a load of 2: 1.7x spinning, 3.4x blocking). `rt_priority` (real time): the plants'
    control loops under SCHED_FIFO at it, this station's one above (`run --rt-priority`)."""
    sysids = [v.sysid for v in s.vehicles]
    per = vehicles_per_process or len(sysids)
    extra = ["--control-period", repr(s.control_period_s), "--physics-dt", repr(s.physics_dt_s),
             *(["--rt-priority", str(rt_priority)] if rt_priority is not None else [])]
    with contextlib.ExitStack() as stack:
        addresses: dict[int, tuple[str, int]] = {}
        for i in range(0, len(sysids), per):
            addresses.update(stack.enter_context(plant_process(sysids[i:i + per], lockstep=lockstep, extra=extra)))
        station = Station(s, addresses)
        stack.callback(station.close)
        station.connect(120.0)  # a first run after a code change compiles the kernels (numba cache)
        station.configure(30.0)
        station.arm(True, 30.0)
        plants = child_pids(os.getpid())
        if rt_priority is not None:
            run_at_priority(rt_priority + 1)
        cpu0, plant0, wall0 = time.process_time(), sum(map(cpu_s, plants)), time.monotonic()
        rec = station.fly(FormationController(s), lockstep=lockstep, duration_s=duration_s)
        wall = time.monotonic() - wall0
        # CPU shares of the whole flight (landing included): the station (this process) and the plants.
        rec.meta["station_cpu_share"] = (time.process_time() - cpu0) / wall
        rec.meta["plant_cpu_share"] = (sum(map(cpu_s, plants)) - plant0) / wall
    return rec, summarize(rec, s.name, rec.meta["flight_wall_s"], s.metrics_from_s)


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process, from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def realtime_target(duration_s: float = 10.0, n_vehicles: int = 101, rt_priority: int | None = None) -> dict:
    s = swarm(n_vehicles, control_hz=100.0)
    rec, summary = fly_sitl(s, duration_s, lockstep=False, rt_priority=rt_priority)
    rt = rec.meta.get("realtime", {})
    followers = [v for v in summary["vehicles"] if v["role"] == "follower"]
    worst_rms = max(max(v["rms_error_m"]) for v in followers)
    worst_max = max(max(v["max_error_m"]) for v in followers)
    stable = (all(math.isfinite(x) for x in (worst_rms, worst_max)) and worst_rms < STABLE_RMS_M
              and worst_max < STABLE_MAX_M and not rec.meta.get("lost"))
    return {"vehicles": len(s.vehicles), "control_hz": 1.0 / s.control_period_s,
            "deadlines_met": rt.get("deadlines_met", 0.0), "p99_latency_ms": rt.get("p99_latency_ms", math.inf),
            "stable": bool(stable), "worst_follower_rms_m": worst_rms, "worst_follower_max_m": worst_max,
            "latency_p50_ms": rt.get("p50_latency_ms"), "latency_max_ms": rt.get("max_latency_ms"),
            "periods": rt.get("periods"), "station_cpu_share": rec.meta["station_cpu_share"],
            "plant_cpu_share": rec.meta["plant_cpu_share"]}


def lockstep_rtf(s: Scenario, duration_s: float, vehicles_per_process: int | None = None) -> float:
    rec, summary = fly_sitl(s, duration_s, lockstep=True, vehicles_per_process=vehicles_per_process)
    # On stderr, outside the JSON: the CPU shares, spinning included.
    print(f"{s.name} lockstep: station {rec.meta['station_cpu_share']:.2f} of a core, plants "
          f"{rec.meta['plant_cpu_share']:.2f}", file=sys.stderr)
    return summary["sim_time_s"] / rec.meta["flight_wall_s"]


TARGETS = {  # each takes the real-time loops' --rt-priority (None: the default policy)
    "realtime": lambda rt: realtime_target(rt_priority=rt),
    "lockstep_21_rtf": lambda rt: lockstep_rtf(swarm(21), 6.0),
    "lockstep_paper_rtf": lambda rt: lockstep_rtf(load_scenario("paper"), 20.0),
    "lockstep_101_rtf": lambda rt: lockstep_rtf(swarm(101), 2.0),
    "realtime_201": lambda rt: realtime_target(n_vehicles=201, rt_priority=rt),
}
JSON_KEYS = ("realtime", "lockstep_21_rtf", "lockstep_paper_rtf", "lockstep_101_rtf", "realtime_201")


def median_of(runs: list) -> object:
    """The median run of a figure: a number's median; for a real-time target, each number's median
    and `stable` only if every run held the formation."""
    if not isinstance(runs[0], dict):
        return statistics.median(runs)
    out = {k: statistics.median([r[k] for r in runs]) for k, v in runs[0].items()
           if isinstance(v, int | float) and not isinstance(v, bool)}
    out["stable"] = all(r["stable"] for r in runs)
    out["runs"] = len(runs)
    return out


def targets(repeats: int = 1, rt_priority: int | None = None) -> dict:
    """Each target in a fresh process of its own, `repeats` times, the median: measured after a
    101-vehicle flight in the same process, the lockstep rates came out a third lower (its garbage
    and memory stay behind)."""
    out = {}
    for name in TARGETS:
        runs = []
        for _ in range(repeats):
            rt = ["--rt-priority", str(rt_priority)] if rt_priority is not None else []
            r = subprocess.run([sys.executable, __file__, "--target", name, *rt], capture_output=True, text=True,
                               timeout=300)
            if r.returncode != 0:
                raise SystemExit(f"scale.py: target {name} failed: {r.stderr.strip().splitlines()[-1:]}")
            runs.append(json.loads(r.stdout))
        out[name] = median_of(runs)
        print(f"  {name}: {out[name]}", file=sys.stderr)
    return out


@contextlib.contextmanager
def busy_loops(n: int) -> Iterator[list[int]]:
    """`n` processes that each keep a core busy, stopped (by their pid) however the block ends."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        time.sleep(0.5)  # running, not starting
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(timeout=10)


def scaling_rows(counts: tuple[int, ...]) -> list[dict]:
    rows = []
    simulate(swarm(2), duration_s=0.2)  # load the compiled kernels before anything is timed
    for n in counts:
        s = swarm(n)
        sim_s = 1.0
        _, wall = simulate(s, duration_s=sim_s)
        periods = round(sim_s / s.control_period_s)
        rtf_sitl = lockstep_rtf(s, 0.6 if n > 50 else 1.0)
        rows.append({"vehicles": n, "inprocess_us_per_period": wall / periods * 1e6, "inprocess_rtf": sim_s / wall,
                     "sitl_us_per_period": s.control_period_s / rtf_sitl * 1e6, "sitl_rtf": rtf_sitl})
        print(f"  {n} vehicles done", file=sys.stderr)
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    n = [r["vehicles"] for r in rows]
    ax.loglog(n, [r["inprocess_rtf"] for r in rows], "o-", label="Skein in-process (physics + controller)")
    ax.loglog(n, [r["sitl_rtf"] for r in rows], "s-", label="Skein SITL lockstep (MAVLink/UDP, 2 processes)")
    for name, count, rtf in ANCHORS:
        ax.loglog([count], [rtf], "x", markersize=9, label=f"{name}: {rtf:g}x @ {count}")
    ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("vehicles")
    ax.set_ylabel("real-time factor (sim s / wall s), 500 Hz control")
    ax.set_title("Cost against vehicle count, 2-core machine")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="measure the three targets, print one JSON object")
    ap.add_argument("--realtime-only", action="store_true")
    ap.add_argument("--table-only", action="store_true")
    ap.add_argument("--counts", default="1,5,10,21,50,101,200")
    ap.add_argument("--plot", default=str(ROOT / "docs" / "figures" / "scale.png"))
    ap.add_argument("--busy", type=int, default=0, metavar="N",
                    help="also measure the targets beside N busy loops (with --json: quiet and busy)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per target figure, the median (default 3)")
    ap.add_argument("--rt-priority", type=int, metavar="N",
                    help="real-time targets: the plant's control loop under SCHED_FIFO at N, the station's at N + 1")
    ap.add_argument("--target", choices=tuple(TARGETS), help=argparse.SUPPRESS)  # one target, for targets()
    args = ap.parse_args()
    t0 = time.monotonic()
    if args.target:
        print(json.dumps(TARGETS[args.target](args.rt_priority)))
        return
    if args.realtime_only:
        print(json.dumps(realtime_target(rt_priority=args.rt_priority), indent=None if args.json else 2))
        return
    if args.repeats < 1 or args.busy < 0:
        ap.error("--repeats must be at least 1 and --busy at least 0")
    result = None if args.table_only else targets(args.repeats, args.rt_priority)
    if args.json:
        quiet = {k: result[k] for k in JSON_KEYS}
        if args.busy:
            with busy_loops(args.busy):
                busy = targets(args.repeats, args.rt_priority)
            print(json.dumps({"quiet": quiet, "busy": {k: busy[k] for k in JSON_KEYS}, "busy_loops": args.busy,
                              "repeats": args.repeats, "rt_priority": args.rt_priority}))
        else:
            print(json.dumps(quiet))
        print(f"measured in {time.monotonic() - t0:.0f} s", file=sys.stderr)
        return
    if result is not None:
        rt = result["realtime"]
        print("| target | measured | goal |\n| --- | --- | --- |")
        print(f"| real time, {rt['vehicles']} vehicles at {rt['control_hz']:g} Hz: control periods met | "
              f"{100 * rt['deadlines_met']:.2f} % | >= 99 % |")
        print(f"| real time: p99 telemetry-to-command latency | {rt['p99_latency_ms']:.2f} ms | < 5 ms |")
        print(f"| real time: formation stable (worst follower RMS / max) | {rt['stable']} "
              f"({100 * rt['worst_follower_rms_m']:.1f} / {100 * rt['worst_follower_max_m']:.1f} cm) | stable |")
        print(f"| lockstep, 21 vehicles at 500 Hz | {result['lockstep_21_rtf']:.2f}x real time | >= 2x |")
        paper = result["lockstep_paper_rtf"]
        print(f"| lockstep, paper scenario, plant and station processes | {paper:.2f}x | >= 8x |")
        print()
    rows = scaling_rows(tuple(int(c) for c in args.counts.split(",")))
    print("| vehicles | in-process us/period | in-process RTF | SITL lockstep us/period | SITL RTF |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['vehicles']} | {r['inprocess_us_per_period']:.0f} | {r['inprocess_rtf']:.1f}x | "
              f"{r['sitl_us_per_period']:.0f} | {r['sitl_rtf']:.2f}x |")
    for name, count, rtf in ANCHORS:
        print(f"| {count} ({name}, published) | | | | {rtf:g}x |")
    plot(rows, Path(args.plot))
    print(f"\nplot: {args.plot}; measured in {time.monotonic() - t0:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
