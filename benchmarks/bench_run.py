"""Issue 4 figure: `gcs-formation run --scenario paper` in lockstep, processes included, and its log.

    python benchmarks/bench_run.py [--duration 20] [--vehicles-per-plant 1 3] [--repeat 1] [--no-log] [--json]

For each layout it runs the real command (one plant process per vehicle, or N per process, the wind
service, the ground station, all on loopback) and reports:

- total wall time: from starting `run` to its exit (process start-up, connecting, configuring, the
  flight, the landing, stopping every child);
- flight wall time: the station's own `wall_time_s` (the flight and its landing);
- the real-time factor of each: simulated time / wall time;
- the log's size per simulated second;
- the CPU time each child used per simulated second (user + system, sampled from /proc until it
  exits): what dominates. On 2 cores the sum over the children, halved, bounds the wall time.

The machine's load average is printed with the figures: on 2 cores, other work changes them a lot.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")


def _kind(cmdline: str) -> str:
    if "sitl_plant.cli" in cmdline:
        return "plant process"
    if "gcs_formation.log.offload" in cmdline:
        return "log writer"
    return "wind service" if " wind " in cmdline else "ground station" if " fly " in cmdline else "other"


def watch_cpu(pid: int, stop: threading.Event, out: dict[int, tuple[str, float]]) -> None:
    """CPU seconds of each child of `pid`, the last value read before it exited."""
    while not stop.is_set():
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                if int(fields[1]) != pid:
                    continue
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            kind = _kind(cmd)
            if kind == "other" and int(entry) in out:  # a zombie has no command line: keep what it was
                kind = out[int(entry)][0]
            out[int(entry)] = (kind, (int(fields[11]) + int(fields[12])) / TICK)
        stop.wait(0.2)


def one_run(duration: float, per_plant: int, log: Path | None) -> dict:
    args = [sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "paper", "--duration", repr(duration),
            "--json", "--vehicles-per-plant", str(per_plant), "--run-id", f"bench{os.getpid()}",
            "--zenoh-listen", "tcp/127.0.0.1:0"]
    args += ["--log", str(log)] if log is not None else ["--no-log"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cpu: dict[int, tuple[str, float]] = {}
    stop = threading.Event()
    watcher = threading.Thread(target=watch_cpu, args=(proc.pid, stop, cpu), daemon=True)
    watcher.start()
    stdout, stderr = proc.communicate(timeout=600)
    total = time.perf_counter() - t0
    stop.set()
    watcher.join()
    out = subprocess.CompletedProcess(args, proc.returncode, stdout, stderr)
    if out.returncode != 0:
        raise SystemExit(f"run failed: {out.stderr.strip()}")
    summary = json.loads(out.stdout)
    sim = summary["sim_time_s"]
    result = {"vehicles_per_plant": per_plant, "sim_time_s": sim, "total_wall_s": total,
              "flight_wall_s": summary["wall_time_s"], "total_rt_factor": sim / total,
              "flight_rt_factor": sim / summary["wall_time_s"], "load_avg_1min": os.getloadavg()[0]}
    by_kind: dict[str, float] = {}
    for kind, seconds in cpu.values():
        by_kind[kind] = by_kind.get(kind, 0.0) + seconds
    result["cpu_s_per_sim_s"] = {k: v / sim for k, v in sorted(by_kind.items())}
    if log is not None:
        size = log.stat().st_size
        result |= {"log_bytes": size, "log_mb_per_sim_s": size / 1e6 / sim}
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--vehicles-per-plant", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--repeat", type=int, default=1, help="runs per layout; the best is reported")
    ap.add_argument("--no-log", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as d:
        for per_plant in args.vehicles_per_plant:
            runs = [one_run(args.duration, per_plant, None if args.no_log else Path(d) / f"run{per_plant}-{i}.mcap")
                    for i in range(args.repeat)]
            results.append(min(runs, key=lambda r: r["total_wall_s"]))
    if args.json:
        print(json.dumps(results))
        return
    for r in results:
        procs = f"{3 // r['vehicles_per_plant'] + (3 % r['vehicles_per_plant'] > 0)} plant process(es)"
        line = (f"run --scenario paper (lockstep, {procs} + wind service + ground station): "
                f"{r['sim_time_s']:.1f} s simulated; total {r['total_wall_s']:.2f} s wall "
                f"({r['total_rt_factor']:.2f}x real time), flight and landing {r['flight_wall_s']:.2f} s "
                f"({r['flight_rt_factor']:.2f}x); load average {r['load_avg_1min']:.1f}")
        if "log_bytes" in r:
            line += f"; log {r['log_bytes'] / 1e6:.1f} MB, {r['log_mb_per_sim_s']:.2f} MB per simulated second"
        cpu = ", ".join(f"{k} {v:.2f}" for k, v in r["cpu_s_per_sim_s"].items())
        print(line + f"\n    CPU seconds per simulated second: {cpu} (sampled every 0.2 s)")


if __name__ == "__main__":
    main()
