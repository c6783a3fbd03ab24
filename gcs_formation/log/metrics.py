"""The one summary every command prints (`simulate`, `fly`, `run`, `review`), from a FlightRecord."""

from __future__ import annotations

import copy
import math

import numpy as np

from gcs_formation.log.record import FlightRecord
from mavlink_dialect.frames import rotation_body_to_world


def tracking_errors(rec: FlightRecord, lo: int = 0, hi: int | None = None, n_run: int | None = None) -> np.ndarray:
    """(K, N, 3) for rows lo:hi: the leader's tracking error P_L - P_ref (world) and each follower's
    formation error e = L - L_d in the formation frame (the leader's full attitude, or its yaw alone),
    of the state flown (`FlightRecord.flown`: the true one where sensors stood between). n_run: the
    record is a batch's, runs of n_run vehicles side by side, each with its leader at `rec.leader`
    within the run (each vehicle's errors are the ones of its run's record alone, bit for bit)."""
    meas, p_ref, offsets = rec.flown[lo:hi], rec.p_ref[lo:hi], rec.offsets[lo:hi]
    K, N = len(meas), rec.n_vehicles
    n_run = N if n_run is None else n_run
    err = np.zeros((K, N, 3))
    zero = np.zeros(K)
    for r0 in range(0, N, n_run):
        leader = r0 + rec.leader
        lead = meas[:, leader]
        err[:, leader] = lead[:, 0:3] - p_ref
        if rec.frame == "yaw":
            R = rotation_body_to_world(zero, zero, lead[:, 8])
        else:
            R = rotation_body_to_world(lead[:, 6], lead[:, 7], lead[:, 8])
        for i in range(r0, r0 + n_run):
            if i != leader:
                err[:, i] = np.einsum("kji,kj->ki", R, lead[:, 0:3] - meas[:, i, 0:3]) - offsets[:, i]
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


class Summary:
    """The summary's running sums, fed a record's rows a slice at a time (`add`), so that a long
    flight's record can be folded in as it is written and dropped (`record.Recorder`'s window): the
    station's memory then stays flat however long it flies. `summarize` is one `add` of every row."""

    def __init__(self, metrics_from_s: float = 3.0) -> None:
        self.metrics_from_s = float(metrics_from_s)
        self.rows = 0
        """Rows folded so far (all of them, in the window or not)."""
        self._n = 0
        self._sq: np.ndarray | None = None  # (N, 3) sums of squared errors over the window
        self._max: np.ndarray | None = None  # (N, 3) largest |error|
        self._est_sq: np.ndarray | None = None  # (N, 3) sums of squared estimator errors (finite rows)
        self._est_n: np.ndarray | None = None  # (N,) finite estimator rows
        self._tilt: np.ndarray | None = None  # (N,) peak tilt (deg)
        self._sat: np.ndarray | None = None  # (N,) saturated at any time in the window
        self._last_err: np.ndarray | None = None  # (N, 3) the last row's error
        self._last_t = 0.0

    def add(self, rec: FlightRecord, lo: int = 0, hi: int | None = None, n_run: int | None = None) -> None:
        """Fold rows lo:hi of `rec` in (each row once, in time order); n_run: a batch's record
        (`tracking_errors`), every run's vehicles at once, each one's sums as its run's alone."""
        hi = len(rec.t_s) if hi is None else hi
        if hi <= lo:
            return
        N = rec.n_vehicles
        if self._sq is None:
            self._sq, self._max, self._est_sq = np.zeros((N, 3)), np.zeros((N, 3)), np.zeros((N, 3))
            self._est_n, self._tilt, self._sat = np.zeros(N, int), np.full(N, -np.inf), np.zeros(N, bool)
        err = tracking_errors(rec, lo, hi, n_run)
        self.rows += hi - lo
        self._last_err, self._last_t = err[-1].copy(), float(rec.t_s[hi - 1])
        win = rec.t_s[lo:hi] >= self.metrics_from_s - 1e-9
        n = int(win.sum())
        if not n:
            return
        self._n += n
        # The window's rows, every vehicle at once: a slice where they are the last ones (time runs forward).
        first = int(np.argmax(win))
        rows = slice(lo + first, hi) if n == hi - lo - first else lo + np.flatnonzero(win)
        e = err[first:] if isinstance(rows, slice) else err[win]
        meas, saturated = rec.flown[rows], rec.saturated[rows]
        # Sums and extremes over the rows, each vehicle's in row order (the bits of one vehicle at a time).
        self._sq += np.sum(e**2, axis=0)
        self._max = np.maximum(self._max, np.max(np.abs(e), axis=0))
        tilt = np.degrees(np.arccos(np.clip(np.cos(meas[:, :, 6]) * np.cos(meas[:, :, 7]), -1, 1)))
        self._tilt = np.fmax(self._tilt, tilt.max(axis=0))  # a NaN row leaves the peak as it was
        self._sat |= saturated.any(axis=0)
        delta_err = rec.xi2[rows, :, 0:3] - rec.true_delta_xyz(rows)
        finite = np.all(np.isfinite(delta_err), axis=2)
        # Rows with a non-finite estimate add nothing (a 0 in their place leaves every partial sum as it was).
        self._est_sq += np.sum(np.where(finite[:, :, None], delta_err, 0.0) ** 2, axis=0)
        self._est_n += finite.sum(axis=0)

    def result(self, rec: FlightRecord, scenario: str, wall_time_s: float) -> dict:
        """The summary JSON object (issue 3's schema) of every row folded in; `rec` for its vehicles,
        flags and metadata."""
        nan3 = [math.nan] * 3
        full = self._n > 0  # rows in the window were folded (so the sums exist)
        vehicles = []
        for i in range(rec.n_vehicles):
            est = None
            if rec.estimation and full and self._est_n[i]:
                est = [float(x) for x in np.sqrt(self._est_sq[i] / self._est_n[i])]
            vehicles.append({
                "sysid": int(rec.sysids[i]),
                "role": rec.roles[i],
                "rms_error_m": [float(x) for x in np.sqrt(self._sq[i] / self._n)] if full else nan3,
                "max_error_m": [float(x) for x in self._max[i]] if full else nan3,
                "final_error_m": [float(x) for x in self._last_err[i]] if self._last_err is not None else nan3,
                "estimator_rms_error": est,
                "peak_tilt_deg": float(self._tilt[i]) if full else math.nan,
                "saturated": bool(self._sat[i]) if full else False,
            })
        out = {
            "scenario": scenario,
            "estimation": bool(rec.estimation),
            "sim_time_s": self._last_t if self.rows else 0.0,
            "wall_time_s": float(wall_time_s),
            "metrics_from_s": self.metrics_from_s,
            "vehicles": vehicles,
        }
        if "realtime" in rec.meta:  # a real-time SITL flight: how the station kept its periods (timing.py)
            out["realtime"] = rec.meta["realtime"]
        return out


def summarize(rec: FlightRecord, scenario: str, wall_time_s: float, metrics_from_s: float = 3.0,
              earlier: Summary | None = None) -> dict:
    """The summary JSON object (issue 3's schema), over t >= metrics_from_s: of `rec`'s rows, after
    the rows `earlier` already folded in (a windowed record), if given."""
    acc = Summary(metrics_from_s) if earlier is None else copy.deepcopy(earlier)  # `earlier` stays as it was
    if acc.metrics_from_s != float(metrics_from_s):
        raise ValueError(f"rows folded from {acc.metrics_from_s:g} s, summary asked from {metrics_from_s:g} s")
    acc.add(rec)
    return acc.result(rec, scenario, wall_time_s)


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
