"""Issue 8: a systematic, seeded search for the `paper-tuned` gains over the in-process path.

    python benchmarks/tune.py [--iterations 60] [--seed 1] [--workers 2] [--json]

Random search in log space around the current gains, then coordinate refinement of the best.
A candidate flies both formation frames (full and yaw) at every corner of the robustness spread
(true mass and inertia x0.9, 1, 1.1; wind x0.8, 1, 1.2: 18 runs). Its score is the mean over the
runs of the worst follower's RMS error on any axis over [3, 20] s, plus penalties summed over the
runs: for a largest error above 10 cm, for any rotor or tilt limit reached after 3 s, for a leader
RMS above 1 cm, and for a run whose RMS is more than 15 % away from its frame's nominal run (the
requirement is 20 %). The mean, not the worst run, so that a candidate cannot meet the 15 % by
flying its nominal run worse. Prints the best gains as a TOML [gains] table to paste into
gcs_formation/scenarios/paper-tuned.toml.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from gcs_formation.control.gains import Gains
from gcs_formation.log.metrics import summarize
from gcs_formation.scenario.model import Scenario
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.scenario.trajectory import WaypointTrajectory
from gcs_formation.simulate import simulate

# The searched gains: (field, index or None for scalars) and the log-space spread of the search.
SCENARIO_KEYS = ("assembly_s", "blend_s")
"""Searched values that belong to the scenario rather than to the gains."""

SEARCH = {"assembly_s": 0.2, "blend_s": 0.2,
          "pos_k": 0.4, "pos_k0": 0.8, "vel_k": 0.4, "vel_k0": 0.8, "vd_filter_radps": 0.5,
          "leader_vd_filter_radps": 0.5, "att_k": 0.4, "rate_k": 0.3, "rate_max_radps": 0.5,
          "sin_filter_radps": 0.4, "accel_max_mps2": 0.4,
          "ground_clearance_m": 0.4, "ground_ramp": 0.5, "windup_error_m": 0.5}
SPREAD = tuple(itertools.product((1.0, 0.9, 1.1), (1.0, 0.8, 1.2)))
"""(mass and inertia factor, wind factor) corners each candidate flies, nominal first: the tuned set
must be robust (`benchmarks/robustness.py` measures the same corners)."""
RATIO_MARGIN = 0.15
"""Penalised distance of a corner's RMS from its frame's nominal run (the requirement: 0.2)."""


def with_gains(s: Scenario, g: Gains, x: dict[str, float] | None = None) -> Scenario:
    x = x or {}
    s = replace(s, vehicles=tuple(replace(v, gains=g) for v in s.vehicles))
    if "assembly_s" in x:
        s = replace(s, assembly_s=x["assembly_s"])
    if "blend_s" in x:
        tr = s.trajectory
        s = replace(s, trajectory=WaypointTrajectory(tr.times_s, tr.points, x["blend_s"]))
    return s


def apply(g: Gains, x: dict[str, float]) -> Gains:
    changes: dict[str, object] = {}
    for name, value in x.items():
        if name in SCENARIO_KEYS:
            continue
        cur = getattr(g, name)
        if isinstance(cur, tuple):
            # Scale the translational axes (or roll/pitch) together, keep yaw as it is.
            changes[name] = (value, value, cur[2] if name.startswith(("att", "rate")) else value)
        else:
            changes[name] = value
    return replace(g, **changes)


def score(args: tuple[Scenario, dict[str, float]]) -> tuple[float, dict]:
    base, x = args
    g = apply(base.vehicles[0].gains, x)
    rms_all, penalties, detail = [], 0.0, {}
    for frame in ("full", "yaw"):
        nominal = None
        for mass, wind in SPREAD:
            s = with_gains(base, g, x).with_frame(frame).varied(mass, wind)
            summary = summarize(simulate(s)[0], s.name, 0.0, s.metrics_from_s)
            lead, *fol = summary["vehicles"]
            rms = max(max(v["rms_error_m"]) for v in fol)
            peak = max(max(v["max_error_m"]) for v in fol)
            nominal = rms if nominal is None else nominal  # SPREAD starts with the nominal corner
            ratio = rms / nominal if nominal > 0 else math.inf
            penalty = 10.0 * max(peak - 0.10, 0.0) + 10.0 * max(max(lead["rms_error_m"]) - 0.01, 0.0)
            penalty += 0.05 * sum(v["saturated"] for v in summary["vehicles"])
            penalty += 0.05 * max(abs(ratio - 1.0) - RATIO_MARGIN, 0.0)
            if not all(math.isfinite(r) for v in summary["vehicles"] for r in v["rms_error_m"]):
                penalty += 1e3
            rms_all.append(rms)
            penalties += penalty
            detail[f"{frame} mass x{mass:g} wind x{wind:g}"] = {
                "follower_rms_m": rms, "follower_max_m": peak, "leader_rms_m": max(lead["rms_error_m"]),
                "ratio_to_nominal": ratio, "saturated": [v["saturated"] for v in summary["vehicles"]]}
    return float(np.mean(rms_all)) + penalties, detail


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenario", default="paper-tuned")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    base = load_scenario(args.scenario)
    g0 = base.vehicles[0].gains
    x0 = {k: (getattr(g0, k)[0] if isinstance(getattr(g0, k), tuple) else getattr(g0, k))
          for k in SEARCH if k not in SCENARIO_KEYS}
    x0["assembly_s"], x0["blend_s"] = base.assembly_s, base.trajectory.blend_s
    rng = np.random.default_rng(args.seed)
    candidates = [x0] + [{k: v * math.exp(rng.normal(0.0, SEARCH[k])) for k, v in x0.items()}
                         for _ in range(args.iterations - 1)]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(score, [(base, c) for c in candidates]))
        best_i = int(np.argmin([r[0] for r in results]))
        best_x, (best_score, best_detail) = candidates[best_i], results[best_i]
        # Coordinate refinement: each gain by 0.8x and 1.25x, keep what helps.
        for name in SEARCH:
            trials = [dict(best_x, **{name: best_x[name] * f}) for f in (0.8, 1.25)]
            for trial, (sc, det) in zip(trials, pool.map(score, [(base, t) for t in trials]), strict=True):
                if sc < best_score:
                    best_x, best_score, best_detail = trial, sc, det
    g = apply(g0, best_x)
    found = {k: (best_x[k] if k in SCENARIO_KEYS else getattr(g, k)) for k in SEARCH}
    out = {"score": best_score, "detail": best_detail, "found": found,
           "evaluated": len(candidates) + 2 * len(SEARCH), "seed": args.seed}
    if args.json:
        print(json.dumps(out))
        return
    print(f"best score {best_score:.5f} m after {out['evaluated']} candidates (seed {args.seed})")
    print(json.dumps(best_detail, indent=1))
    print("\n".join(f"{k} = {round(found[k], 3)}" for k in SCENARIO_KEYS))
    print("[gains]")
    for k in SEARCH:
        if k not in SCENARIO_KEYS:
            v = getattr(g, k)
            print(f"{k} = {[round(x, 3) for x in v] if isinstance(v, tuple) else round(v, 3)}")


if __name__ == "__main__":
    main()
