"""Issue 4 figures: what an MCAP log costs the in-process run, and how big it is.

    python benchmarks/bench_log.py [--scenario paper] [--repeats 3] [--compression zstd|lz4|none] [--json]

Best of `repeats` wall times (the machine is shared), the run with and without `--log` (the wall time
with the log runs from opening it to its file being closed); the log's size
per simulated second; reading it back (`read_log`) and recomputing the summary from it.

And what the log costs the control loop that writes it, one more run with each call timed: a
period's `step` (median, 99th percentile) and each chunk's close, where its compression happens
(mean, largest). A station flying in real time pays these on its loop (`--scenario swarm21`: issue
18's soak).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType

from gcs_formation.log.metrics import summarize
from gcs_formation.log.reader import read_log
from gcs_formation.log.writer import open_log
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate


def loop_costs(s: object, path: Path, comp: CompressionType) -> dict[str, float]:
    """The log's per-period step and per-chunk close, timed on the loop that writes them (ms)."""
    steps: list[float] = []
    closes: list[float] = []
    with open_log(path, s, True, "simulate", compression=comp) as log:
        close = log._writer.flush  # the chunk's close: compression and the write

        def timed_close() -> None:
            t0 = time.perf_counter()
            close()
            closes.append(time.perf_counter() - t0)

        log._writer.flush = timed_close

        class Timed:
            def step(self, rec: object, k: int) -> None:
                t0 = time.perf_counter()
                log.step(rec, k)
                steps.append(time.perf_counter() - t0)

            def event(self, *args: object) -> None:
                log.event(*args)

            def close(self) -> None:
                pass

        rec, wall = simulate(s, True, sink=Timed())
        log.finish(wall, summarize(rec, s.name, wall, s.metrics_from_s))
    st, cl = 1e3 * np.array(steps), 1e3 * np.array(closes)
    return {"step_ms_p50": float(np.median(st)), "step_ms_p99": float(np.percentile(st, 99)),
            "chunk_close_ms_mean": float(cl.mean()) if len(cl) else 0.0,
            "chunk_close_ms_max": float(cl.max()) if len(cl) else 0.0, "chunk_closes": len(cl)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[args.compression]
    s = load_scenario(args.scenario)
    simulate(s, True, duration_s=0.1)  # compile / load the numba cache
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.mcap"
        plain, logged = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            simulate(s, True)
            plain.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            with open_log(path, s, True, "simulate", compression=comp) as log:
                rec, wall = simulate(s, True, sink=log)
                log.finish(wall, summarize(rec, s.name, wall, s.metrics_from_s))
            logged.append(time.perf_counter() - t0)
        size = path.stat().st_size
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        t0 = time.perf_counter()
        contents = read_log(path)
        summarize(contents.record, contents.scenario_name, 0.0, contents.metrics_from_s)
        read_s = time.perf_counter() - t0
        loop = loop_costs(s, path, comp)
    chunks = summary.chunk_indexes if summary else []
    result = {
        "scenario": s.name,
        "vehicles": len(s.vehicles),
        "sim_time_s": s.duration_s,
        "control_periods": len(rec.t_s),
        "compression": args.compression,
        "wall_s_without_log": min(plain),
        "wall_s_with_log": min(logged),
        "overhead_s": min(logged) - min(plain),
        "overhead_pct": 100 * (min(logged) / min(plain) - 1),
        "log_bytes": size,
        "log_bytes_per_sim_s": size / s.duration_s,
        "uncompressed_bytes": sum(c.uncompressed_size for c in chunks),
        "chunks": len(chunks),
        "read_and_summarize_s": read_s,
        **loop,
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"{s.name}: {len(s.vehicles)} vehicles, {s.duration_s:g} s simulated, {len(rec.t_s)} control periods, "
          f"{args.compression}, best of {args.repeats}")
    print(f"  run without log  {result['wall_s_without_log']:.3f} s wall")
    print(f"  run with log     {result['wall_s_with_log']:.3f} s wall  (+{result['overhead_s']:.3f} s, "
          f"+{result['overhead_pct']:.0f}%)")
    print(f"  log size         {size / 1e6:.2f} MB = {result['log_bytes_per_sim_s'] / 1e6:.3f} MB per simulated "
          f"second ({result['uncompressed_bytes'] / 1e6:.1f} MB uncompressed, {len(chunks)} chunks)")
    print(f"  read_log + summarize  {read_s:.3f} s")
    print(f"  on the writing loop: step p50 {loop['step_ms_p50']:.3f} ms, p99 {loop['step_ms_p99']:.3f} ms; "
          f"chunk close mean {loop['chunk_close_ms_mean']:.1f} ms, largest {loop['chunk_close_ms_max']:.1f} ms "
          f"({loop['chunk_closes']} chunks)")


if __name__ == "__main__":
    main()
