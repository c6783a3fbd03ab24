"""The recorded time series of a flight: one row per control period, every path writes the same.

`simulate`, `fly`, `run` and a log reader all produce a `FlightRecord`; the summary metrics are
computed from it by one function (`metrics.summarize`), whichever path it came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class FlightRecord:
    """Arrays indexed [k, vehicle, ...]; ENU world, FLU body, SI units."""

    sysids: list[int]
    roles: list[str]
    leader: int
    frame: str
    t_s: np.ndarray
    meas: np.ndarray
    """(K, N, 12): pos_enu, vel_enu, euler (roll, pitch, yaw), omega_flu, as the controller saw them."""
    cmd: np.ndarray
    """(K, N, 4): thrust (N) and torque (N.m, FLU) sent for the period that follows."""
    xi1: np.ndarray
    xi2: np.ndarray
    f_bar: np.ndarray
    """(K, N, 6): nominal-model accelerations the estimators used (x, y, z, roll, pitch, yaw)."""
    true_accel: np.ndarray
    """(K, N, 6): the plant's true accelerations for the same state and input (NaN if unknown)."""
    wind_enu: np.ndarray
    p_ref: np.ndarray
    """(K, 3): the leader's reference position."""
    offsets: np.ndarray
    """(K, N, 3): each follower's desired distance L_d (zeros for the leader)."""
    saturated: np.ndarray
    resting: np.ndarray
    estimation: bool = True
    meta: dict = field(default_factory=dict)

    @property
    def n_vehicles(self) -> int:
        return len(self.sysids)

    @property
    def true_delta(self) -> np.ndarray:
        """True delta: the plant's acceleration minus the nominal model's (SPEC 6)."""
        return self.true_accel - self.f_bar


class Recorder:
    """Preallocated rows; `finish()` trims to what was written."""

    def __init__(self, sysids: list[int], roles: list[str], leader: int, frame: str, capacity: int,
                 estimation: bool) -> None:
        n = len(sysids)
        self.k = 0
        self._rec = FlightRecord(
            sysids=list(sysids), roles=list(roles), leader=leader, frame=frame,
            t_s=np.zeros(capacity), meas=np.zeros((capacity, n, 12)), cmd=np.zeros((capacity, n, 4)),
            xi1=np.zeros((capacity, n, 6)), xi2=np.zeros((capacity, n, 6)), f_bar=np.zeros((capacity, n, 6)),
            true_accel=np.full((capacity, n, 6), np.nan), wind_enu=np.zeros((capacity, n, 3)),
            p_ref=np.zeros((capacity, 3)), offsets=np.zeros((capacity, n, 3)),
            saturated=np.zeros((capacity, n), bool), resting=np.zeros((capacity, n), bool),
            estimation=estimation)

    def append(self, t_s: float, meas: np.ndarray, out: np.ndarray, true_accel: np.ndarray | None,
               wind_enu: np.ndarray | None, p_ref: np.ndarray, offsets: np.ndarray) -> None:
        from gcs_formation.control.backstepping import O_FBAR, O_REST, O_SAT, O_THRUST, O_XI1, O_XI2

        r, k = self._rec, self.k
        if k >= len(r.t_s):
            self._grow()
            r = self._rec
        r.t_s[k] = t_s
        r.meas[k] = meas
        r.cmd[k] = out[:, O_THRUST:O_THRUST + 4]
        r.xi1[k] = out[:, O_XI1:O_XI1 + 6]
        r.xi2[k] = out[:, O_XI2:O_XI2 + 6]
        r.f_bar[k] = out[:, O_FBAR:O_FBAR + 6]
        if true_accel is not None:
            r.true_accel[k] = true_accel
        if wind_enu is not None:
            r.wind_enu[k] = wind_enu
        r.p_ref[k] = p_ref
        r.offsets[k] = offsets
        r.saturated[k] = out[:, O_SAT] > 0.5
        r.resting[k] = out[:, O_REST] > 0.5
        self.k += 1

    def _grow(self) -> None:
        r = self._rec
        for name in ("t_s", "meas", "cmd", "xi1", "xi2", "f_bar", "true_accel", "wind_enu", "p_ref",
                     "offsets", "saturated", "resting"):
            a = getattr(r, name)
            fill = np.nan if name == "true_accel" else 0
            setattr(r, name, np.concatenate([a, np.full_like(a, fill)]))

    def finish(self) -> FlightRecord:
        r, k = self._rec, self.k
        for name in ("t_s", "meas", "cmd", "xi1", "xi2", "f_bar", "true_accel", "wind_enu", "p_ref",
                     "offsets", "saturated", "resting"):
            setattr(r, name, getattr(r, name)[:k])
        return r
