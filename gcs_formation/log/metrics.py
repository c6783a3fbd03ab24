"""The one summary every command prints (`simulate`, `fly`, `run`, `review`), from a FlightRecord."""

from __future__ import annotations

import math

import numpy as np

from gcs_formation.log.record import FlightRecord
from mavlink_dialect.frames import rotation_body_to_world


def tracking_errors(rec: FlightRecord) -> np.ndarray:
    """(K, N, 3): the leader's tracking error P_L - P_ref (world) and each follower's formation
    error e = L - L_d in the formation frame (the leader's full attitude, or its yaw alone)."""
    K, N = len(rec.t_s), rec.n_vehicles
    err = np.zeros((K, N, 3))
    lead = rec.meas[:, rec.leader]
    err[:, rec.leader] = lead[:, 0:3] - rec.p_ref
    zero = np.zeros(K)
    if rec.frame == "yaw":
        R = rotation_body_to_world(zero, zero, lead[:, 8])
    else:
        R = rotation_body_to_world(lead[:, 6], lead[:, 7], lead[:, 8])
    for i in range(N):
        if i != rec.leader:
            err[:, i] = np.einsum("kji,kj->ki", R, lead[:, 0:3] - rec.meas[:, i, 0:3]) - rec.offsets[:, i]
    return err


def formation_errors(meas: np.ndarray, leader: int, L_d: np.ndarray, yaw_only: bool) -> np.ndarray:
    """(N,): each follower's |L - L_d| at one instant, in the formation frame (as `tracking_errors`);
    NaN for the leader. What the station's status and progress show."""
    lead = meas[leader]
    R = rotation_body_to_world(*((0.0, 0.0, lead[8]) if yaw_only else lead[6:9]))
    L = (lead[0:3] - meas[:, 0:3]) @ R  # rows: R^T (P_L - P_F)
    err = np.linalg.norm(L - L_d, axis=1)
    err[leader] = np.nan
    return err


def _rms(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.sqrt(np.mean(a**2, axis=0))] if len(a) else [math.nan] * a.shape[1]


def summarize(rec: FlightRecord, scenario: str, wall_time_s: float, metrics_from_s: float = 3.0) -> dict:
    """The summary JSON object (issue 3's schema), over t >= metrics_from_s."""
    err = tracking_errors(rec)
    win = rec.t_s >= metrics_from_s - 1e-9
    delta_err = rec.xi2[:, :, 0:3] - rec.true_delta[:, :, 0:3]
    vehicles = []
    for i in range(rec.n_vehicles):
        e = err[win, i]
        tilt = np.degrees(np.arccos(np.clip(np.cos(rec.meas[win, i, 6]) * np.cos(rec.meas[win, i, 7]), -1, 1)))
        est = None
        if rec.estimation:
            de = delta_err[win, i]
            de = de[np.all(np.isfinite(de), axis=1)]
            est = _rms(de) if len(de) else None
        vehicles.append({
            "sysid": int(rec.sysids[i]),
            "role": rec.roles[i],
            "rms_error_m": _rms(e),
            "max_error_m": [float(x) for x in np.max(np.abs(e), axis=0)] if len(e) else [math.nan] * 3,
            "final_error_m": [float(x) for x in err[-1, i]] if len(err) else [math.nan] * 3,
            "estimator_rms_error": est,
            "peak_tilt_deg": float(tilt.max()) if len(tilt) else math.nan,
            "saturated": bool(rec.saturated[win, i].any()),
        })
    out = {
        "scenario": scenario,
        "estimation": bool(rec.estimation),
        "sim_time_s": float(rec.t_s[-1]) if len(rec.t_s) else 0.0,
        "wall_time_s": float(wall_time_s),
        "metrics_from_s": float(metrics_from_s),
        "vehicles": vehicles,
    }
    if "realtime" in rec.meta:  # a real-time SITL flight: how the station kept its periods (timing.py)
        out["realtime"] = rec.meta["realtime"]
    return out


def format_summary(summary: dict) -> str:
    """A human table of the summary."""
    lines = [f"scenario {summary['scenario']}  estimation {'on' if summary['estimation'] else 'off'}  "
             f"sim {summary['sim_time_s']:.2f} s  wall {summary['wall_time_s']:.2f} s  "
             f"(metrics from {summary['metrics_from_s']:g} s)",
             f"{'sysid':>5} {'role':<8} {'rms x/y/z (cm)':<22} {'max x/y/z (cm)':<22} "
             f"{'final x/y/z (cm)':<22} {'est rms (m/s^2)':<20} {'tilt':>6} sat"]
    rt = summary.get("realtime")
    if rt is not None:
        lines.insert(1, f"real time: {100 * rt['deadlines_met']:.2f} % of {rt['periods']} control periods met; "
                        f"telemetry-to-command latency p50 {rt['p50_latency_ms']:.2f} ms, "
                        f"p99 {rt['p99_latency_ms']:.2f} ms, max {rt['max_latency_ms']:.2f} ms")
    for v in summary["vehicles"]:
        def cm(xs: list[float]) -> str:
            return " ".join(f"{100 * x:6.2f}" for x in xs)
        est = " ".join(f"{x:5.3f}" for x in v["estimator_rms_error"]) if v["estimator_rms_error"] else "-"
        lines.append(f"{v['sysid']:>5} {v['role']:<8} {cm(v['rms_error_m']):<22} {cm(v['max_error_m']):<22} "
                     f"{cm(v['final_error_m']):<22} {est:<20} {v['peak_tilt_deg']:6.1f} "
                     f"{'yes' if v['saturated'] else 'no'}")
    return "\n".join(lines)
