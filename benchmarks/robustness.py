"""Issue 8: the tuned mode's robustness spread: true mass and inertia +-10 %, wind +-20 %.

    python benchmarks/robustness.py [--scenario paper-tuned] [--frame full|yaw] [--gain NAME=VALUE] [--json]

Runs the scenario in both formation frames (or one) for every corner of the spread (mass/inertia
factor 0.9, 1.0, 1.1 on top of the scenario's own variation; wind speed factor 0.8, 1.0, 1.2) and
prints each run's worst follower RMS and largest error (over [3, 20] s, against the scenario's L_d),
the ratio to the nominal run, and the ground: how low the scenario's slots come (the full-attitude
frame swings them down with the leader's tilt), how much height the followers' floor
(`gains.ground_floor_m`) yields there, which the scored error includes, and the lowest follower.
`--gain` changes a scalar gain of every vehicle (what-if: `--gain ground_floor_m=0` takes the floor
away).
"""

from __future__ import annotations

import argparse
import itertools
import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from gcs_formation.log.metrics import summarize
from gcs_formation.log.record import FlightRecord
from gcs_formation.scenario.model import Scenario
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate
from mavlink_dialect.frames import rotation_body_to_world

TOLERANCE = 0.2
"""Issue 8: every corner within 20 % of the nominal run."""


def slot_heights(rec: FlightRecord) -> np.ndarray:
    """(K, N): the altitude of each follower's slot P_L - R_L L_d as the scenario defines it (NaN for
    the leader), before any lift."""
    lead = rec.meas[:, rec.leader]
    zero = np.zeros(len(rec.t_s))
    R = rotation_body_to_world(*((zero, zero, lead[:, 8]) if rec.frame == "yaw" else (lead[:, 6], lead[:, 7],
                                                                                      lead[:, 8])))
    z = lead[:, None, 2] - np.einsum("kj,knj->kn", R[:, 2, :], rec.offsets)
    z[:, rec.leader] = np.nan
    return z


def with_gains(s: Scenario, gains: dict[str, float]) -> Scenario:
    return replace(s, vehicles=tuple(replace(v, gains=replace(v.gains, **gains)) for v in s.vehicles))


def one(args: tuple[str, str, float, float, dict[str, float]]) -> dict:
    name, frame, mass, wind, gains = args
    s = with_gains(load_scenario(name), gains).with_frame(frame).varied(mass, wind)
    rec = simulate(s)[0]
    summary = summarize(rec, s.name, 0.0, s.metrics_from_s)
    lead, *fol = summary["vehicles"]
    win = rec.t_s >= s.metrics_from_s - 1e-9
    fi = [i for i in range(rec.n_vehicles) if i != rec.leader]
    slot_z = slot_heights(rec)[win][:, fi]
    floor = np.array([s.vehicles[i].gains.ground_floor_m for i in fi])
    return {"frame": frame, "mass_factor": mass, "wind_factor": wind,
            "follower_rms_m": max(max(v["rms_error_m"]) for v in fol),
            "follower_max_m": max(max(v["max_error_m"]) for v in fol),
            "leader_rms_m": max(lead["rms_error_m"]),
            "leader_peak_tilt_deg": lead["peak_tilt_deg"],
            "follower_saturated": any(v["saturated"] for v in fol),
            "slot_min_alt_m": float(slot_z.min()),
            "floor_yield_max_m": float(np.max(floor - slot_z).clip(0.0)),
            "floor_yield_s": float(np.any(slot_z < floor, axis=1).sum() * s.control_period_s),
            "follower_min_alt_m": float(rec.meas[win][:, fi, 2].min())}


def spread(name: str, frames: tuple[str, ...] = ("full", "yaw"), gains: dict[str, float] | None = None,
           workers: int = 2) -> list[dict]:
    jobs = [(name, f, m, w, gains or {}) for f in frames
            for m, w in itertools.product((0.9, 1.0, 1.1), (0.8, 1.0, 1.2))]
    with ProcessPoolExecutor(workers) as pool:
        rows = list(pool.map(one, jobs))
    for r in rows:
        nominal = next(x for x in rows if x["frame"] == r["frame"] and x["mass_factor"] == 1.0
                       and x["wind_factor"] == 1.0)
        r["ratio_to_nominal"] = r["follower_rms_m"] / nominal["follower_rms_m"]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper-tuned")
    ap.add_argument("--frame", choices=("full", "yaw"), help="one frame only (default: both)")
    ap.add_argument("--gain", action="append", default=[], metavar="NAME=VALUE", help="a scalar gain, all vehicles")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    gains = {k: float(v) for k, v in (g.split("=", 1) for g in args.gain)}
    rows = spread(args.scenario, (args.frame,) if args.frame else ("full", "yaw"), gains)
    if args.json:
        print(json.dumps(rows))
        return
    print(f"{'frame':<5} {'mass':>5} {'wind':>5} {'fol rms cm':>10} {'fol max cm':>10} {'lead rms cm':>11} "
          f"{'ratio':>6} {'sat':>3} {'lead tilt':>9} {'slot min cm':>11} {'yield cm/s':>11} {'fol min cm':>10}")
    for r in rows:
        print(f"{r['frame']:<5} {r['mass_factor']:5.2f} {r['wind_factor']:5.2f} {100 * r['follower_rms_m']:10.2f} "
              f"{100 * r['follower_max_m']:10.2f} {100 * r['leader_rms_m']:11.2f} {r['ratio_to_nominal']:6.2f} "
              f"{'yes' if r['follower_saturated'] else 'no':>3} {r['leader_peak_tilt_deg']:8.1f}° "
              f"{100 * r['slot_min_alt_m']:11.1f} {100 * r['floor_yield_max_m']:5.1f}/{r['floor_yield_s']:4.1f}s "
              f"{100 * r['follower_min_alt_m']:10.1f}")
    for f in dict.fromkeys(r["frame"] for r in rows):
        dev = max(abs(r["ratio_to_nominal"] - 1.0) for r in rows if r["frame"] == f)
        print(f"{f}: worst corner {100 * dev:.0f} % from nominal ({'within' if dev <= TOLERANCE else 'OUTSIDE'} "
              f"{100 * TOLERANCE:.0f} %)")


if __name__ == "__main__":
    main()
