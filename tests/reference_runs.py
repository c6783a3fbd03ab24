"""Fingerprints of reference runs: every recorded array of a lockstep `run` (and of `simulate`), hashed.

A refactor changes no result: the lockstep runs of the built-in scenarios record the same arrays, bit
for bit, before and after it. `tests/test_reference_runs.py` holds the code to the fingerprints in
`tests/data/reference_runs.json`; a change that is meant to move the numbers re-records them, and its
commit says why:

    python -m tests.reference_runs --write
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REFERENCE = Path(__file__).parent / "data" / "reference_runs.json"
SCENARIOS = ("paper", "paper-yaw", "paper-tuned", "swarm21")
DURATION_S = {"paper": 20.0, "paper-yaw": 8.0, "paper-tuned": 8.0, "swarm21": 4.0}
"""Simulated seconds per run: the paper scenario whole; its variants and the swarm (21 vehicles) shorter, for
the suite's time (the layout move was checked on 20 s of each)."""
VEHICLES_PER_PLANT = {"paper-yaw": 3, "paper-tuned": 3, "swarm21": 21}
"""Plant processes: the paper scenario in `run`'s default layout (one per vehicle), its variants and the
swarm with every vehicle in one plant process, for the suite's time (layouts record the same arrays:
tests/test_shard.py; each fingerprint was the same in both layouts when this was set)."""


def fingerprint(record: object) -> dict[str, str]:
    """sha256 of each recorded array's dtype, shape and bytes, by array name."""
    from gcs_formation.log.record import ARRAYS

    out = {}
    for name in ARRAYS:
        a = np.ascontiguousarray(getattr(record, name))
        h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
        out[name] = h.hexdigest()
    return out


def lockstep_fingerprint(scenario: str) -> dict[str, str]:
    """Fly `gcs-formation run --lockstep` on loopback and fingerprint the arrays its log holds."""
    from gcs_formation.log.reader import read_log
    from gcs_formation.run.ports import free_port

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "run.mcap"
        args = [sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", scenario, "--lockstep", "--json",
                "--duration", str(DURATION_S[scenario]), "--log", str(log),
                "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--run-id", f"ref{os.getpid()}{scenario}"]
        if scenario in VEHICLES_PER_PLANT:
            args += ["--vehicles-per-plant", str(VEHICLES_PER_PLANT[scenario])]
        r = subprocess.run(args, capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            raise RuntimeError(f"run --scenario {scenario} failed ({r.returncode}): {r.stderr[-2000:]}")
        return fingerprint(read_log(log).record)


def simulate_fingerprint(scenario: str) -> dict[str, str]:
    from gcs_formation.scenario.parse import load_scenario
    from gcs_formation.simulate import simulate

    rec, _ = simulate(load_scenario(scenario), True, duration_s=DURATION_S[scenario])
    return fingerprint(rec)


def record_all() -> dict[str, dict[str, dict[str, str]]]:
    return {s: {"lockstep": lockstep_fingerprint(s), "simulate": simulate_fingerprint(s)} for s in SCENARIOS}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help=f"re-record {REFERENCE}")
    args = p.parse_args()
    got = record_all()
    if args.write:
        REFERENCE.parent.mkdir(exist_ok=True)
        REFERENCE.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        print(f"wrote {REFERENCE}")
    else:
        ref = json.loads(REFERENCE.read_text())
        bad = [(s, p, a) for s in got for p in got[s] for a in got[s][p] if got[s][p][a] != ref[s][p][a]]
        print("identical" if not bad else f"differ: {bad}")


if __name__ == "__main__":
    main()
