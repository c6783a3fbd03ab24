"""What a process of the project costs to start: importing the station's and the plant's entry
points, with their modules' bytecode cached and without (as where PYTHONDONTWRITEBYTECODE is set
and nothing has been byte-compiled: the tests byte-compile the project first, tests/conftest.py).

    python benchmarks/bench_startup.py [--repeats 5] [--json]

Best of `repeats` CPU times (user + system) of a fresh interpreter that imports the module and
exits, from a copy of the project's packages: first without their bytecode, then byte-compiled.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = ("gcs_formation.cli.main", "gcs_formation.station.flight", "sitl_plant.cli", "sitl_plant.wire.server")
"""The command lines, and what `fly` and a plant process import besides."""
PACKAGES = ("mavlink_dialect", "sitl_plant", "gcs_formation")


def import_cpu_s(tree: Path, module: str) -> float:
    """CPU seconds of `python -c "import module"` from the project copy `tree` (bytecode not written)."""
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(tree)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-c", f"import {module}"], cwd=tree, env=env, check=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    import compileall

    result: dict[str, dict[str, float]] = {m: {} for m in MODULES}
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp)  # a copy of the project's packages without their caches: the dependencies keep theirs
        for package in PACKAGES:
            shutil.copytree(ROOT / package, tree / package, ignore=shutil.ignore_patterns("__pycache__"))
        for m in MODULES:
            result[m]["uncached_cpu_s"] = min(import_cpu_s(tree, m) for _ in range(args.repeats))
        for package in PACKAGES:
            compileall.compile_dir(tree / package, quiet=2)
        for m in MODULES:
            result[m]["cached_cpu_s"] = min(import_cpu_s(tree, m) for _ in range(args.repeats))
    if args.json:
        print(json.dumps(result))
        return
    for m, r in result.items():
        print(f"import {m}: {r['cached_cpu_s']:.2f} s CPU with the project's bytecode cached, "
              f"{r['uncached_cpu_s']:.2f} s without (+{r['uncached_cpu_s'] - r['cached_cpu_s']:.2f} s)")


if __name__ == "__main__":
    main()
