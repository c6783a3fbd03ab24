"""Lost links: a lockstep vehicle whose state jumps ends the flight; a real-time vehicle that falls
silent leaves the formation, and one that comes back is reported and, if its plant restarted, has its
parameters restored.

A part of `flight.Station` (its base class)."""

from __future__ import annotations

import math
import time

import numpy as np

from gcs_formation.log.record import INFO, WARNING, Recorder
from gcs_formation.scenario.model import Scenario
from gcs_formation.station.links import (
    JUMP_M,
    RESTORE_RETRY_S,
    RESTORE_TRIES,
    Frame,
    LostVehicle,
    StationError,
    VehicleLink,
    param_table,
    same_param,
)
from mavlink_dialect import mavlink
from mavlink_dialect.compiled import kernel


@kernel
def first_jump(previous: np.ndarray, meas: np.ndarray, limit_m: float) -> tuple[int, float]:
    """The first vehicle whose position (meas[:, 0:3]) is more than limit_m (or NaN) from `previous`,
    and how far; (-1, 0) if none (one compiled call: this runs every lockstep period)."""
    for i in range(previous.shape[0]):
        s = 0.0
        for j in range(3):
            d = meas[i, j] - previous[i, j]
            s += d * d
        moved = math.sqrt(s)
        if not moved <= limit_m:
            return i, moved
    return -1, 0.0


class LostLinks:
    """The lost-link handling of `Station`."""

    scenario: Scenario
    links: list[VehicleLink]
    lost: set[int]
    restarted: set[int]
    _lost_info: dict[int, LostVehicle]
    _back: list[int]


    def _lose(self, sysid: int, lost: LostVehicle) -> None:
        self.lost.add(sysid)
        self._lost_info[sysid] = lost

    def _check_continuity(self, previous: np.ndarray, meas: np.ndarray, frames_k: list[Frame]) -> None:
        """Lockstep: no vehicle moved more than JUMP_M between two consecutive periods (positions)."""
        i, moved = first_jump(previous, meas, JUMP_M)
        if i >= 0:
            raise StationError(f"system id {self.links[i].sysid}: state jumped (plant restarted?): moved "
                               f"{moved:.3g} m in one control period at t = {frames_k[i].time_usec / 1e6:.3f} s")

    def _service_lost(self, rec: Recorder) -> None:
        """Real time: report lost vehicles whose telemetry came back, and re-send a restarted plant's
        parameters until it confirms them. They stay out of the formation, as they are: a restarted
        plant is disarmed on the ground (it is never re-armed nor reset, which would reset every vehicle
        of its process), one that kept running is in its own failsafe."""
        specs = {v.sysid: v for v in self.scenario.vehicles}
        now = time.monotonic()
        while self._back:
            sysid = self._back.pop(0)
            lost = self._lost_info[sysid]
            lost.back_wall = now
            if next(lk for lk in self.links if lk.sysid == sysid).remote:  # nothing of ours to restore there
                self.note(f"link back: system id {sysid} (the leader's state, flown elsewhere); it stays out of "
                          "the formation", WARNING, rec)
            elif lost.restarted:
                self.restarted.add(sysid)
                lost.params = param_table(specs[sysid], self.scenario.seed)
                lost.restoring = True
                # Its heartbeat now, not in up to a second: the report of the restore says if it is armed.
                link = next(lk for lk in self.links if lk.sysid == sysid)
                link.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT)
                self.note(f"link back: system id {sysid} (restarted): its parameters are sent again; it stays "
                          "out of the formation", WARNING, rec)
            else:
                self.note(f"link back: system id {sysid} (not restarted: in its failsafe); it stays out of the "
                          "formation", WARNING, rec)
        for lk in self.links:
            lost = self._lost_info.get(lk.sysid)
            if lost is None or not lost.restoring:
                continue
            if lost.tries > 0:  # sent (which forgot the old plant's answers): what has it confirmed since?
                lost.params = {name: value for name, value in lost.params.items()
                               if not (name in lk.params and same_param(lk.params[name], value))}
            if not lost.params:
                if lk.heartbeat_wall > lost.back_wall:  # else its (requested) heartbeat is still to come
                    lost.restoring = False
                    state = "armed (not by this station)" if lk.armed else "disarmed"
                    self.note(f"system id {lk.sysid}: parameters restored and confirmed; it is {state}, out of "
                              "the formation", INFO, rec)
            elif now >= lost.next_try:
                if lost.tries >= RESTORE_TRIES:
                    lost.restoring = False
                    self.note(f"system id {lk.sysid}: {len(lost.params)} parameters not confirmed after the "
                              "restart; giving up", WARNING, rec)
                    continue
                for name, value in lost.params.items():
                    lk.param_set(name, value)
                lost.tries += 1
                lost.next_try = now + RESTORE_RETRY_S
