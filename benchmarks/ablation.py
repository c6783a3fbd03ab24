"""Issue 8: what each change of the tuned mode buys, from `paper` to `paper-tuned`, one at a time.

    python benchmarks/ablation.py [--frame full|yaw] [--json]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

from gcs_formation.log.metrics import summarize
from gcs_formation.scenario.model import Scenario
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.scenario.trajectory import WaypointTrajectory
from gcs_formation.simulate import simulate


def steps(frame: str) -> list[tuple[str, Scenario]]:
    paper = load_scenario("paper").with_frame(frame)
    tuned = load_scenario("paper-tuned").with_frame(frame)
    tr = paper.trajectory
    blended = replace(paper, trajectory=WaypointTrajectory(tr.times_s, tr.points, tuned.trajectory.blend_s))
    fed = replace(blended, feedforward=True)
    tuned_gains = tuned.vehicles[0].gains
    gains = replace(fed, vehicles=tuple(replace(v, gains=tuned_gains) for v in fed.vehicles))
    return [("paper", paper), ("+ corner blends", blended), ("+ feed-forward", fed),
            ("+ tuned gains, clearance, ground ramp, floor", gains), ("+ assembly = paper-tuned", tuned)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frame", choices=("full", "yaw"), default="full")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for name, s in steps(args.frame):
        summary = summarize(simulate(s)[0], s.name, 0.0, s.metrics_from_s)
        lead, *fol = summary["vehicles"]
        rows.append({"step": name, "leader_rms_m": max(lead["rms_error_m"]),
                     "follower_rms_m": max(max(v["rms_error_m"]) for v in fol),
                     "follower_max_m": max(max(v["max_error_m"]) for v in fol),
                     "follower_saturated": any(v["saturated"] for v in fol)})
    if args.json:
        print(json.dumps(rows))
        return
    print(f"frame {args.frame}: worst axis over [3, 20] s")
    print(f"{'step':<44} {'leader rms cm':>13} {'follower rms cm':>15} {'follower max cm':>15} sat")
    for r in rows:
        print(f"{r['step']:<44} {100 * r['leader_rms_m']:13.2f} {100 * r['follower_rms_m']:15.2f} "
              f"{100 * r['follower_max_m']:15.1f} {'yes' if r['follower_saturated'] else 'no'}")


if __name__ == "__main__":
    main()
