"""What a cold start compiles: each process kind's numba kernels, from an empty cache.

    python benchmarks/bench_compile.py [--paths plant station simulate:backstepping-hosm ...] [--json]

Each path runs in a fresh interpreter with its own empty `NUMBA_CACHE_DIR` (as after an install), and
the figure is that interpreter's CPU time (user + system), its imports included (about 0.7 s):

- `plant`: a plant process's kernels (`sitl_plant.wire.warmup`, run by every `sitl-plant` at start);
- `station`: the ground station's batch path (`gcs_formation.station.fleet_io.warm_up`);
- `simulate:<controller>`: an in-process flight of the paper scenario with that controller (the
  physics, the controller's law, the recorder), 0.02 s simulated;
- `run`: the real `gcs-formation run --scenario paper --duration 0.2 --no-log`, default layout (three
  plant processes, the wind service and the station, all starting at once), start to exit: a fresh
  install's first run.

Each figure is CPU seconds and wall seconds.

The machine's speed varies by a sixth from run to run here: compare figures of one run, or by turns.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs_formation.run.ports import free_port  # noqa: E402

SNIPPETS = {
    "plant": ("from sitl_plant.config import PlantConfig, VehicleConfig\n"
              "from sitl_plant.wire.server import Server\n"
              "Server(PlantConfig(vehicles=(VehicleConfig(sysid=1, port=0),))).close()\n"),
    "station": "from gcs_formation.station.fleet_io import warm_up\nwarm_up()\n",
    "simulate": ("from dataclasses import replace\n"
                 "from gcs_formation.scenario.parse import load_scenario\n"
                 "from gcs_formation.simulate import simulate\n"
                 "simulate(replace(load_scenario('paper'), controller={controller!r}), duration_s=0.02)\n"),
}
DEFAULT_PATHS = ("plant", "station", "simulate:backstepping-hosm", "simulate:pid", "run")


def command(path: str) -> list[str]:
    """The command line that `path` runs."""
    if path == "run":
        return [sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "paper", "--duration", "0.2",
                "--no-log", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--run-id",
                f"bench-compile-{os.getpid()}"]
    kind, _, controller = path.partition(":")
    if kind not in SNIPPETS or (kind == "simulate") != bool(controller):
        raise SystemExit(f"bench_compile: unknown path {path!r} (plant, station, simulate:<controller>, run)")
    return [sys.executable, "-c", SNIPPETS[kind].format(controller=controller)]


def cold(path: str) -> dict[str, float]:
    """CPU and wall seconds of `path`'s command with an empty kernel cache (its children's CPU included)."""
    with tempfile.TemporaryDirectory(prefix="skein-bench-compile-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        r = subprocess.run(command(path), cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"bench_compile: {path} failed: {r.stderr[-1500:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"cpu_s": round(cpu, 1), "wall_s": round(wall, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", nargs="+", default=list(DEFAULT_PATHS))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    for p in args.paths:
        command(p)  # every name checked before the first compile
    out = {p: cold(p) for p in args.paths}
    if args.json:
        print(json.dumps({"cold": out, "load_average_1min": round(os.getloadavg()[0], 2)}))
        return
    for p, f in out.items():
        print(f"{p}: {f['cpu_s']:.1f} s of CPU, {f['wall_s']:.1f} s wall, from an empty kernel cache")
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
