"""What a flight does beside its control loop: the vehicles' texts and state changes as events, the
landing path after the scenario, and a leader held where it is. A part of `flight.Station` (its base
class)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from gcs_formation.formation_controller import FormationController
from gcs_formation.log.record import DEBUG, ERROR, INFO, WARNING, Recorder
from gcs_formation.scenario.trajectory import WaypointTrajectory
from gcs_formation.station.links import VehicleLink
from mavlink_dialect import mavlink


class FlightEvents:
    """The event and landing helpers of `Station`."""

    links: list[VehicleLink]
    note: Callable[..., None]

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
