"""Issue 14: the paper scenario flown by the wrench, by attitude targets and by body-rate targets (the
vehicle's own inner loop, `simulate.OnboardAttitude`), and what the difference comes from: the thrust
normalisation (the vehicle scales by its true hover thrust) and the onboard loop's speed.

    python benchmarks/attitude_command.py [--json]

Prints per vehicle the RMS error x / y / z (cm) over [3, 20] s and the estimator's RMS error x / y / z
(m/s^2); `gcs-formation run --scenario paper --command attitude` gives the attitude row's numbers.
"""

from __future__ import annotations

import argparse
import json

from gcs_formation.log.metrics import summarize
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import OnboardAttitude, simulate
from sitl_plant.autopilot.attitude import AttitudeGains

FAST = AttitudeGains(k_att=(12.0, 12.0, 6.0), k_rate=(40.0, 40.0, 16.0))
"""The onboard controller at twice its attitude and rate gains."""


def cases() -> list[tuple[str, str, bool, dict]]:
    paper = load_scenario("paper")
    return [("wrench (the paper's cascade on the ground)", "wrench", True, {}),
            ("attitude", "attitude", True, {}),
            ("rates", "rates", True, {}),
            ("wrench, no estimation", "wrench", False, {}),
            ("attitude, no estimation", "attitude", False, {}),
            ("attitude, thrust exact (no hover scaling)", "attitude", True,
             {"onboard": OnboardAttitude(paper, "attitude", exact_thrust=True)}),
            ("attitude, onboard gains x2", "attitude", True, {"onboard": OnboardAttitude(paper, "attitude", FAST)}),
            ("rates, onboard gains x2", "rates", True, {"onboard": OnboardAttitude(paper, "rates", FAST)})]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    paper = load_scenario("paper")
    rows = []
    for name, command, estimation, kw in cases():
        sc = paper.with_command(command)
        rec, wall = simulate(sc, estimation=estimation, **kw)
        s = summarize(rec, sc.name, wall, sc.metrics_from_s)
        rows.append({"case": name, "wall_s": wall, "vehicles": [
            {"sysid": v["sysid"], "rms_cm": [100 * x for x in v["rms_error_m"]], "estimator": v["estimator_rms_error"],
             "peak_tilt_deg": v["peak_tilt_deg"]} for v in s["vehicles"]]})
    if args.json:
        print(json.dumps(rows))
        return
    print("| case | leader RMS x/y/z (cm) | follower 1 | follower 2 | estimator RMS, leader (m/s^2) | wall (s) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        cells = [" / ".join(f"{x:.2f}" for x in v["rms_cm"]) for v in r["vehicles"]]
        est = r["vehicles"][0]["estimator"]
        print(f"| {r['case']} | {' | '.join(cells)} | {' / '.join(f'{x:.4f}' for x in est) if est else '-'} "
              f"| {r['wall_s']:.2f} |")


if __name__ == "__main__":
    main()
