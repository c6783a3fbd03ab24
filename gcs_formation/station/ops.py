"""The ground station's operator side: the Zenoh bus inside the flight loop.

The station calls `Operations.service` once per control period, before the controller's update. It
applies the trajectory and offsets updates that arrived (broadcasts and commands), answers the
operator's commands, and publishes the status at about 5 Hz of wall time. When nothing arrives it
changes nothing, so a lockstep flight with the bus open is the same as one without.

    hold        the leader's reference freezes at its current point P_ref(t_hold), and every
                follower's L_d at its current value: the formation holds where it is meant to be now.
    resume      what was held continues *time-shifted* by the length of the hold:
                P_ref(t) = P_old(t - (t_resume - t_hold)), so the reference picks up exactly where
                it stopped (no jump) and flies the rest of its path. The scenario's duration is not
                extended: a path that the hold delays past the end is cut by the landing.
    land        the station's landing (the leader descends at 0.5 m/s where it is, the followers
                keep formation), then disarm; `fly` then exits. The recorded flight ends here.
    trajectory  a new leader path (its times on the simulated clock, or relative to the moment it is
    offsets     applied); during a hold it applies at once and is not held (the hold keeps the rest).

A command that cannot be carried out (resume without a hold, anything but land while landing, an
offset for a vehicle that is not a follower, ...) is answered with the reason. Unacknowledged
broadcasts that cannot be applied are noted in the log instead.
"""

from __future__ import annotations

import json
import queue
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from gcs_formation.bus.payloads import Command, OffsetsUpdate, TrajectoryUpdate, apply_update
from gcs_formation.bus.station import StationBus
from gcs_formation.log.record import INFO, WARNING
from gcs_formation.scenario.trajectory import WaypointTrajectory
from sitl_plant.bus.envelope import PayloadError
from sitl_plant.bus.wind import WindModel, wind_body

if TYPE_CHECKING:
    from gcs_formation.formation_controller import FormationController

STATUS_PERIOD_S = 0.2
"""Wall time between two status payloads (about 5 Hz)."""


def shifted(traj: WaypointTrajectory, dt_s: float) -> WaypointTrajectory:
    return WaypointTrajectory([t + dt_s for t in traj.times_s], traj.points, traj.blend_s)


@dataclass
class Hold:
    """What a hold froze, to be resumed time-shifted."""

    t_s: float
    trajectory: WaypointTrajectory | None
    """The leader's path before the hold; None once a new one was applied during the hold."""
    offsets: dict[int, WaypointTrajectory]
    """Vehicle index -> the follower's offsets before the hold (those not replaced since)."""


def _no_note(text: str, level: int) -> None:
    pass


@dataclass
class Operations:
    """The operator bus of one flight. `note(text, level)` records an event: the station binds it to
    its log (`Station(ops=...)`)."""

    bus: StationBus
    note: Callable[[str, int], None] = _no_note
    status_period_s: float = STATUS_PERIOD_S
    hold: Hold | None = None
    land_requested: bool = False
    _pending: list[Any] = field(default_factory=list)
    """Updates and commands that came before the flight: applied when it starts."""
    _next_status: float = 0.0
    _reports: queue.SimpleQueue[str] = field(default_factory=queue.SimpleQueue)
    _status_failed: bool = False

    @classmethod
    def open(cls, config: zenoh.Config, run_id: str, wind_sysids: Sequence[int] = ()) -> Operations:
        """With a StationBus (and a Zenoh session) of its own; `close` closes them."""
        reports: queue.SimpleQueue[str] = queue.SimpleQueue()
        # The bus reports from Zenoh's threads: queued here, noted by the control loop (`_drain_reports`).
        return cls(StationBus.open(config, run_id, report=reports.put, wind_sysids=wind_sysids), _reports=reports)

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> Operations:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _drain_reports(self) -> None:
        while not self._reports.empty():
            self.note(self._reports.get_nowait(), WARNING)

    # --- before and after the flight ------------------------------------------------------------------

    def idle(self, state: str) -> None:
        """Outside the flight loop (connecting, configuring, arming; disarming after it): commands that
        need a flight are refused; before it, updates wait for it, after it they are refused too."""
        self._drain_reports()
        over = state in ("disarming", "landed")
        for u in self.bus.poll():
            if isinstance(u, WindModel):
                self._note_wind(u)
            elif isinstance(u, Command) and (u.update is None or over):
                self.bus.reply(u, False, f"not flying ({state})")
            elif over:
                self.note(f"bus: {u.KIND} broadcast not applied: the flight is over", WARNING)
            else:
                self._pending.append(u)

    def status_due(self) -> bool:
        now = time.monotonic()
        if now < self._next_status:
            return False
        self._next_status = now + self.status_period_s
        return True

    def publish(self, status: dict[str, Any]) -> None:
        try:
            self.bus.publish_status(status)
        except PayloadError as exc:  # e.g. a vehicle whose state went non-finite: say so once
            if not self._status_failed:
                self._status_failed = True
                self.note(f"bus: status not published: {exc}", WARNING)

    # --- in flight -------------------------------------------------------------------------------------

    @property
    def state(self) -> str:
        return "holding" if self.hold is not None else "flying"

    def service(self, ctrl: FormationController, t_s: float, landing: bool) -> None:
        """One control period, before the controller's update at t_s. Sets `land_requested`."""
        self._drain_reports()
        items = self.bus.poll()
        if self._pending:
            items, self._pending = [*self._pending, *items], []
        for u in items:
            if isinstance(u, WindModel):
                self._note_wind(u)
            elif isinstance(u, Command):
                ok, reason = self._command(u, ctrl, t_s, landing)
                self.bus.reply(u, ok, reason)
                self.note(f"operator: {u.command}: {'ok' if ok else 'refused'}{': ' + reason if reason else ''}",
                          INFO if ok else WARNING)
            else:
                try:
                    why = self._update(u, ctrl, t_s, landing, "broadcast")
                except ValueError as exc:
                    self.note(f"bus: {u.KIND} broadcast not applied: {exc}", WARNING)
                else:
                    self.note(f"bus: {u.KIND} broadcast applied{': ' + why if why else ''}", INFO)

    def _command(self, c: Command, ctrl: FormationController, t_s: float, landing: bool) -> tuple[bool, str]:
        if c.command == "land":
            if landing or self.land_requested:
                return True, "already landing"
            self.land_requested = True
            return True, f"landing from t = {t_s:.3f} s"
        if landing:
            return False, "landing: only land is taken now"
        if c.command == "hold":
            if self.hold is not None:
                return True, f"already holding since t = {self.hold.t_s:.3f} s"
            self._hold(ctrl, t_s)
            return True, f"holding at t = {t_s:.3f} s, leader reference at {_fmt(ctrl.trajectory.points[0])}"
        if c.command == "resume":
            if self.hold is None:
                return False, "not holding"
            dt = self._resume(ctrl, t_s)
            return True, f"resumed at t = {t_s:.3f} s, references shifted by {dt:.3f} s"
        assert c.update is not None  # offsets and trajectory carry their payload (parse_command)
        try:
            return True, self._update(c.update, ctrl, t_s, landing, "command")
        except ValueError as exc:
            return False, str(exc)

    def _update(self, u: TrajectoryUpdate | OffsetsUpdate, ctrl: FormationController, t_s: float, landing: bool,
                source: str) -> str:
        """Apply a trajectory or offsets update (ValueError: nothing applied); returns a remark."""
        if landing:
            raise ValueError("landing: the path and the formation are no longer changed")
        apply_update(ctrl, u, t_s)
        self.note(f"bus: {u.KIND} ({source}, applied at t = {t_s:.6f} s): "
                  f"{json.dumps(u.body(), separators=(',', ':'))}", INFO)
        if self.hold is None:
            return ""
        if isinstance(u, TrajectoryUpdate):
            self.hold.trajectory = None
            return "the leader follows it now (no longer held)"
        index = {v.sysid: i for i, v in enumerate(ctrl.scenario.vehicles)}
        for sysid in u.offsets:
            self.hold.offsets.pop(index[sysid], None)
        return "applies now (not held)"

    def _hold(self, ctrl: FormationController, t_s: float) -> None:
        p_ref, _ = ctrl.trajectory.sample(t_s)
        offsets = {i: off for i, off in enumerate(ctrl.offsets) if off is not None}
        self.hold = Hold(t_s, ctrl.trajectory, offsets)
        ctrl.set_trajectory(WaypointTrajectory.constant(p_ref))
        for i, off in offsets.items():
            ctrl.set_offsets(i, WaypointTrajectory.constant(off.sample(t_s)[0]))

    def _resume(self, ctrl: FormationController, t_s: float) -> float:
        hold, self.hold = self.hold, None
        assert hold is not None
        dt = t_s - hold.t_s
        if hold.trajectory is not None:
            ctrl.set_trajectory(shifted(hold.trajectory, dt))
        for i, off in hold.offsets.items():
            ctrl.set_offsets(i, shifted(off, dt))
        return dt

    def _note_wind(self, m: WindModel) -> None:
        self.note(f"bus: wind broadcast for system id {m.sysid}: {json.dumps(wind_body(m), separators=(',', ':'))}",
                  INFO)


def _fmt(p: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.3f}" for x in p) + "]"
