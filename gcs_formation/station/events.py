"""What a flight does beside its control loop: the station's status, the vehicles' texts and state
changes as events, the landing path after the scenario, and a leader held where it is or not flown
here. A part of `flight.Station` (its base class)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from gcs_formation.formation_controller import FormationController
from gcs_formation.log.metrics import formation_errors
from gcs_formation.log.record import DEBUG, ERROR, INFO, WARNING, Recorder
from gcs_formation.scenario.model import Scenario
from gcs_formation.scenario.trajectory import WaypointTrajectory
from gcs_formation.station.links import LINK_TIMEOUT_S, MODES, VehicleLink
from mavlink_dialect import mavlink


class FlightEvents:
    """The status, event and landing helpers of `Station`."""

    links: list[VehicleLink]
    note: Callable[..., None]
    scenario: Scenario
    state: str
    t_s: float

    # Status.
    def status(self, meas: np.ndarray | None = None, controller: FormationController | None = None
               ) -> dict[str, Any]:
        """The `skein.status` body: the station's state and each vehicle's link, arming, mode, position
        and formation error (followers, in flight)."""
        now = time.monotonic()
        err = None
        if meas is not None and controller is not None:
            err = formation_errors(meas, controller.leader, controller.L_d, controller.yaw_only)
        vehicles = []
        for i, (lk, v) in enumerate(zip(self.links, self.scenario.vehicles, strict=True)):
            if meas is not None:
                pos = meas[i, 0:3]
            elif lk.frame is not None:
                pos = lk.frame.meas[0:3]
            else:
                pos = np.asarray(v.initial.pos_enu_m, dtype=np.float64)
            e = None if err is None or v.role == "leader" or not math.isfinite(err[i]) else float(err[i])
            vehicles.append({"sysid": lk.sysid, "role": v.role,
                             "link_ok": lk.heartbeat_wall > 0.0 and now - lk.heartbeat_wall < LINK_TIMEOUT_S,
                             "armed": lk.armed, "mode": MODES.get(lk.system_status, f"state {lk.system_status}"),
                             "pos_enu_m": [float(x) for x in pos], "formation_error_m": e})
        return {"t_s": float(self.t_s), "state": self.state, "vehicles": vehicles}

    def _vehicle_events(self, rec: Recorder, status: dict[int, int]) -> None:
        """What the vehicles said since the last frame: STATUSTEXT (failsafes, refusals) and state changes."""
        for lk in self.links:
            while lk.statustext:
                severity, text = lk.statustext.pop(0)
                # MAV_SEVERITY: 0-3 emergency..error, 4 warning, 5-6 notice/info, 7 debug.
                level = ERROR if severity <= 3 else WARNING if severity == 4 else INFO if severity <= 6 else DEBUG
                self.note(f"system id {lk.sysid}: {text}", level, rec, echo=False)
            if lk.system_status != status[lk.sysid]:
                status[lk.sysid] = lk.system_status
                entry = mavlink.enums["MAV_STATE"].get(lk.system_status)
                name = entry.name.removeprefix("MAV_STATE_") if entry is not None else str(lk.system_status)
                level = WARNING if lk.system_status >= mavlink.MAV_STATE_CRITICAL else INFO
                self.note(f"system id {lk.sysid}: state {name}", level, rec, echo=False)

    def _landing_path(self, controller: FormationController, meas: np.ndarray, t_s: float,
                      rec: Recorder | None = None) -> WaypointTrajectory:
        """After the scenario: the leader descends at 0.5 m/s where it is; followers keep formation,
        their targets lifted to the ground as they come down."""
        p = meas[controller.leader, 0:3].copy()
        ground = p.copy()
        ground[2] = -0.3  # aim below the ground so that touch-down is firm
        path = WaypointTrajectory([t_s, t_s + max(p[2] + 0.3, 0.1) / 0.5], [p, ground])
        controller.set_trajectory(path)
        self.note("scenario done: landing", INFO, rec)
        return path


def at_rest(state: np.ndarray) -> np.ndarray:
    """A vehicle's state held where it is: at rest, level, on its position and yaw (a lost or released
    leader, as the followers' formation reference)."""
    out = state.copy()
    out[3:6] = 0.0
    out[6:8] = 0.0
    out[9:12] = 0.0
    return out


def unflown(out: np.ndarray, leader: int) -> np.ndarray:
    """The controller's output rows as recorded when the leader is flown by someone else: its row is
    none of ours (nothing was sent to it), so NaN."""
    rec = out.copy()
    rec[leader] = np.nan
    return rec
