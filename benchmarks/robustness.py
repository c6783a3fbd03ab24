"""Issue 8: the tuned mode's robustness spread: true mass and inertia +-10 %, wind +-20 %.

    python benchmarks/robustness.py [--scenario paper-tuned] [--json]

Runs the scenario in both formation frames for every corner of the spread (mass/inertia factor
0.9, 1.0, 1.1 on top of the scenario's own variation; wind speed factor 0.8, 1.0, 1.2) and prints
each run's worst follower RMS and largest error, and the ratio to the nominal run.
"""

from __future__ import annotations

import argparse
import itertools
import json
from concurrent.futures import ProcessPoolExecutor

from gcs_formation.metrics import summarize
from gcs_formation.scenario import load_scenario
from gcs_formation.simulate import simulate


def one(args: tuple[str, str, float, float]) -> dict:
    name, frame, mass, wind = args
    s = load_scenario(name).with_frame(frame).varied(mass, wind)
    summary = summarize(simulate(s)[0], s.name, 0.0, s.metrics_from_s)
    lead, *fol = summary["vehicles"]
    return {"frame": frame, "mass_factor": mass, "wind_factor": wind,
            "follower_rms_m": max(max(v["rms_error_m"]) for v in fol),
            "follower_max_m": max(max(v["max_error_m"]) for v in fol),
            "leader_rms_m": max(lead["rms_error_m"]),
            "follower_saturated": any(v["saturated"] for v in fol)}


def spread(name: str, workers: int = 2) -> list[dict]:
    jobs = [(name, f, m, w) for f in ("full", "yaw") for m, w in itertools.product((0.9, 1.0, 1.1), (0.8, 1.0, 1.2))]
    with ProcessPoolExecutor(workers) as pool:
        rows = list(pool.map(one, jobs))
    for r in rows:
        nominal = next(x for x in rows if x["frame"] == r["frame"] and x["mass_factor"] == 1.0
                       and x["wind_factor"] == 1.0)
        r["ratio_to_nominal"] = r["follower_rms_m"] / nominal["follower_rms_m"]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="paper-tuned")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = spread(args.scenario)
    if args.json:
        print(json.dumps(rows))
        return
    print(f"{'frame':<5} {'mass':>5} {'wind':>5} {'fol rms cm':>10} {'fol max cm':>10} {'lead rms cm':>11} "
          f"{'ratio':>6} sat")
    for r in rows:
        print(f"{r['frame']:<5} {r['mass_factor']:5.2f} {r['wind_factor']:5.2f} {100 * r['follower_rms_m']:10.2f} "
              f"{100 * r['follower_max_m']:10.2f} {100 * r['leader_rms_m']:11.2f} {r['ratio_to_nominal']:6.2f} "
              f"{'yes' if r['follower_saturated'] else 'no'}")


if __name__ == "__main__":
    main()
