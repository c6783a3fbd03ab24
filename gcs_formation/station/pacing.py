"""How a flight's periods are paced: lockstep (frame k of every vehicle, one period apart) or real time
(the newest frame of every vehicle once per control period of wall time, with lost links marked).

A part of `flight.Station` (its base class): it reads the station's links and fleet I/O and yields
(k, t_s, frames, meas, rows) to its flight loop."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from gcs_formation.scenario.model import Scenario
from gcs_formation.station.fleet_io import FleetIO
from gcs_formation.station.links import (
    LOST_HEARTBEAT_S,
    LOST_LINK_S,
    REMOTE_START_S,
    RESTART_CLOCK_S,
    Frame,
    LostVehicle,
    StationError,
    VehicleLink,
)
from sitl_plant.common.spin import SpinBudget


class FramePacing:
    """The frame generators of `Station`."""

    scenario: Scenario
    links: list[VehicleLink]
    spin: SpinBudget
    rt_fresh: bool
    lost: set[int]
    _io: FleetIO
    _leader_optional: bool
    _lost_info: dict[int, LostVehicle]
    _back: list[int]
    _next_heartbeat: float
    _tick: Callable[[], None]

    def _lockstep_frames(self, timeout_s: float, t0: float):
        """Yield (k, t_s, frames, meas, rows) in lockstep: frame k of every vehicle, one period apart
        (meas: their measurements stacked; rows: their true accelerations and winds stacked, when every
        frame was its link's newest row in `FleetIO`, else None). A vehicle whose state jumps (a frame
        older than the previous period's, as from a restarted plant, or a position jump of more than
        JUMP_M in one period) ends the flight: StationError naming it."""
        h_us = round(self.scenario.control_period_s * 1e6)
        k = 0
        last_cmd_wall = time.monotonic()
        previous: np.ndarray | None = None
        """The positions of the previous period."""
        budget = self.spin
        while True:
            usec = k * h_us
            spin_from = time.monotonic()
            deadline = spin_from + timeout_s
            spin_until = spin_from + budget.spin_s()
            io, links = self._io, self.links
            while True:
                io.poll(0.0)
                # The links whose newest frame (FleetIO's rows) is this period's have it; the others, one by one.
                behind = io.behind(usec)
                missing = [lk for lk in (links[i] for i in behind) if usec not in lk.frames
                           and not (lk.remote and self._leader_optional and lk.frame is not None)]
                if not missing:
                    break
                for lk in missing:
                    # The newest frame may repeat the previous period's (a keep-alive), never go further back.
                    if lk.frame is not None and lk.frame.time_usec < usec - h_us:
                        raise StationError(f"system id {lk.sysid}: state jumped (plant restarted?): telemetry for "
                                           f"t = {lk.frame.time_usec / 1e6:.3f} s while flying t = "
                                           f"{usec / 1e6:.3f} s")
                now = time.monotonic()
                if now > deadline and not (k == 0 and all(lk.remote for lk in missing)
                                           and now < spin_from + REMOTE_START_S):
                    ids = ", ".join(str(lk.sysid) for lk in missing)
                    raise StationError(f"lost link: no telemetry for t = {usec / 1e6:.3f} s from system id {ids}")
                if now - last_cmd_wall > 0.2 and k > 0:
                    for lk in missing:
                        lk.resend_last()
                    last_cmd_wall = now
                if now > spin_until:
                    self._tick()
                    self._io.poll(0.05)
            frames_k = [lk.frames.pop(usec) if usec in lk.frames or not lk.remote else lk.frame
                        for lk in self.links]
            rows: tuple[np.ndarray, np.ndarray] | None = None
            if behind:
                meas = np.stack([f.meas for f in frames_k])
            else:  # every frame of the period is its link's newest row: the same numbers, stacked already
                meas, acc, wind = io.rows()
                rows = (acc, wind)
            io.consumed(usec)
            if previous is not None:
                self._check_continuity(previous, meas, frames_k)
            previous = meas[:, 0:3].copy()
            yield k, usec / 1e6, frames_k, meas, rows
            last_cmd_wall = time.monotonic()
            k += 1

    def _all_new(self, idx: list[int], served: list[float]) -> bool:
        """Every link of `idx` has a frame that arrived after `served` (its arrival last period)."""
        return all(self.links[i].frame_wall > served[i] for i in idx)

    def _realtime_frames(self, timeout_s: float, t0: float):
        """Yield (k, t_s, frames, meas, None): the newest frame of every vehicle once per control period of
        wall time (a lost vehicle's last frame before the loss), and their measurements stacked; marks lost
        vehicles and those whose telemetry came back."""
        h = self.scenario.control_period_s
        k = 0
        last: dict[int, tuple[Frame, float]] = {}
        """Each live vehicle's frame (and its arrival) of the previous period: a restart's clock goes back."""
        start = time.monotonic()
        served = [lk.frame_wall for lk in self.links]
        """Arrival of the frame each vehicle flew in the period before."""
        expected = start
        while True:
            # Period k flies as soon as every live vehicle has sent a new frame, within half a period of
            # when that set is due (the last set's arrival + h: the station locks on to the plants'
            # phase, so that each frame they send once a period serves exactly one period and waits
            # the least), and at the end of that window with whatever has come.
            earliest, latest = expected - 0.5 * h, expected + 0.5 * h
            live = [i for i, lk in enumerate(self.links) if lk.sysid not in self.lost]
            while True:
                now = time.monotonic()
                if now >= latest or (now >= earliest and self._all_new(live, served)):
                    break
                self._poll((earliest if now < earliest else latest) - now)
            self._io.poll(0.0)
            self.rt_fresh = self._all_new(live, served)
            """Every live vehicle's frame is new (for the deadline statistics)."""
            expected = (max(self.links[i].frame_wall for i in live) if self.rt_fresh and live else expected) + h
            served = [lk.frame_wall for lk in self.links]
            if any(lk.frame is None for lk in self.links):
                wait_s = REMOTE_START_S if all(lk.remote for lk in self.links if lk.frame is None) else timeout_s
                if time.monotonic() - start < wait_s:
                    continue  # the first frames (a shard's remote leader: shard 0 may still be arming)
                ids = ", ".join(str(lk.sysid) for lk in self.links if lk.frame is None)
                raise StationError(f"lost link: no telemetry from system id {ids}")
            now = time.monotonic()
            for lk in self.links:
                f, lost = lk.frame, self._lost_info.get(lk.sysid)
                if lost is None:
                    prev = last.get(lk.sysid)
                    if now - lk.frame_wall > LOST_LINK_S:
                        self._lose(lk.sysid, LostVehicle(f, lk.frame_wall))  # reported by `fly`, at this period
                    elif prev is not None and f.time_usec < prev[0].time_usec:
                        # Its clock went back without a silence long enough to be lost: a restarted plant.
                        self._lose(lk.sysid, LostVehicle(prev[0], prev[1], back=True, restarted=True))
                        self._back.append(lk.sysid)
                    else:
                        last[lk.sysid] = (f, lk.frame_wall)
                elif not lost.back and lk.frame_wall > lost.wall:
                    lost.back = True
                    expected_us = lost.frame.time_usec + (lk.frame_wall - lost.wall) * 1e6
                    lost.restarted = abs(f.time_usec - expected_us) > RESTART_CLOCK_S * 1e6
                    self._back.append(lk.sysid)
            if len(self.lost) == len(self.links):
                ids = ", ".join(str(lk.sysid) for lk in self.links)
                raise StationError(f"lost link: system id {ids} silent")
            if not self._lost_info:
                frames_k = [lk.frame for lk in self.links]
                yield k, k * h, frames_k, np.stack([f.meas for f in frames_k]), None
            else:
                if now >= self._next_heartbeat:  # so that a restarted plant learns where we are
                    self._next_heartbeat = now + LOST_HEARTBEAT_S
                    for lk in self.links:
                        if lk.sysid in self._lost_info and not self._lost_info[lk.sysid].back and not lk.remote:
                            lk.heartbeat()  # never to a leader another shard, or someone else, flies
                frames_k = [self._lost_info[lk.sysid].frame if lk.sysid in self._lost_info else lk.frame
                            for lk in self.links]
                yield k, k * h, frames_k, np.stack([f.meas for f in frames_k]), None
            k += 1
