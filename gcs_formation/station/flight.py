"""The ground station: MAVLink/UDP links to N `sitl-plant` vehicles and the `fly` procedure.

    connect (heartbeats) -> configure (parameters, initial state, reset) -> arm
    -> fly the scenario (lockstep or real time) -> land -> disarm

The controller is the same `FormationController` as the in-process path; what differs is the wire:
telemetry arrives as NED/FRD float32 and is converted once, here, by `mavlink_dialect.frames`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from gcs_formation.control.outputs import O_THRUST
from gcs_formation.control.setpoints import WRENCH
from gcs_formation.formation_controller import FormationController
from gcs_formation.interrupts import whole
from gcs_formation.log.metrics import Summary, formation_errors
from gcs_formation.log.record import ERROR, INFO, WARNING, FlightRecord, Recorder, StepSink, window_rows
from gcs_formation.scenario.model import Scenario
from gcs_formation.scenario.trajectory import WaypointTrajectory
from gcs_formation.station.events import FlightEvents, at_rest, unflown
from gcs_formation.station.external import ExternalLeaderLink
from gcs_formation.station.fleet_io import FleetIO
from gcs_formation.station.links import (
    ARM_RETRY_S,
    GCS_COMPID,
    GCS_SYSID,
    JUMP_M,
    LEADER_HOLD_S,
    PROGRESS_EVERY,
    REMOTE_START_S,
    SPIN_S,
    LostVehicle,
    StationError,
    VehicleLink,
    param_table,
)
from gcs_formation.station.lost import LostLinks, first_jump
from gcs_formation.station.offboard import HOVER_PARAM, OffboardControl
from gcs_formation.station.pacing import FramePacing
from gcs_formation.station.shard import LeaderFeed, LeaderPublisher, RemoteLeaderLink
from gcs_formation.station.timing import DeadlineStats
from mavlink_dialect import mavlink
from sitl_plant.common.spin import SpinBudget

if TYPE_CHECKING:
    from gcs_formation.station.ops import Operations

RECORD_BUDGET_BYTES = 16 << 20
"""The most a flight's record holds in memory when `fly` may fold it into a running summary: the
whole paper scenario fits (3 vehicles, about 12,000 periods); 1 + 20 vehicles keep about 3.5 s."""


class Station(FramePacing, LostLinks, FlightEvents):
    """Links to every vehicle of a scenario; `fly` runs the whole procedure."""

    def __init__(self, scenario: Scenario, addresses: dict[int, tuple[str, int]],
                 log: Callable[[str], None] = lambda s: None, sink: StepSink | None = None,
                 ops: Operations | None = None, spin_s: float = SPIN_S,
                 signing_keys: dict[int, bytes] | None = None, leader_feed: LeaderFeed | None = None,
                 leader_pub: LeaderPublisher | None = None, external_leader: tuple[str, int] | None = None) -> None:
        self.scenario = scenario
        self.spin = SpinBudget(spin_s)
        """Lockstep: how long to poll without blocking before sleeping (SPIN_S; 0 when the processes
        outnumber the cores, where spinning takes the CPU from the work; none while the machine has
        more runnable tasks than cores, `SpinBudget`)."""
        self.log = log
        self.sink = sink
        """Gets every recorded period and every event (the run's log), if given."""
        self.ops = ops
        """The operator bus (status, commands, trajectory and offsets updates), if given."""
        self._rec: Recorder | None = None
        if ops is not None:
            ops.note = lambda text, level: self.note(text, level, self._rec, echo=False)
        self.t_s = 0.0
        """Simulation time of the latest frame flown (0 before the flight): the time stamp of events."""
        self.state = "connecting"
        """What the station is doing, as its status says: connecting, configuring, arming, flying,
        holding, landing, disarming, landed."""
        keys = signing_keys or {}
        self.links: list[VehicleLink] = [
            RemoteLeaderLink(v.sysid, leader_feed) if leader_feed is not None and v.role == "leader"  # type: ignore[misc]
            else ExternalLeaderLink(v.sysid, external_leader) if external_leader is not None and v.role == "leader"
            else VehicleLink(v.sysid, addresses[v.sysid], keys.get(v.sysid)) for v in scenario.vehicles]
        """One per vehicle, in the scenario's order. A shard that does not fly the leader has a
        `shard.RemoteLeaderLink` in its place, fed by shard 0 over Zenoh; a leader flown by someone else
        an `external.ExternalLeaderLink`, fed by its telemetry."""
        self.external_leader = external_leader
        self.mav_links = [lk for lk in self.links if not lk.remote]
        """The links this station talks MAVLink to (connects, configures, arms, commands)."""
        self.leader_pub = leader_pub
        """Shard 0 of several: publishes the leader's state, as flown, every control period."""
        self._leader_optional = False
        """Lockstep, landing: a remote leader's frame may be the last one (shard 0 may be done)."""
        self._io = FleetIO(self.links, GCS_SYSID, GCS_COMPID)
        """Every link's telemetry and commands, batched (signed links go through their own path)."""
        first_jump(np.zeros((1, 3)), np.zeros((1, 12)), JUMP_M)  # loaded now, not in the first period
        self.rt_fresh = False
        self.lost: set[int] = set()
        """Real-time flight: the system ids whose link was lost (no frame for LOST_LINK_S, or a clock
        that went back); out of the formation for the rest of the flight, even when they come back."""
        self.restarted: set[int] = set()
        """Real-time flight: the lost vehicles that came back from a restarted plant (reported, their
        parameters re-sent, left disarmed)."""
        self._lost_info: dict[int, LostVehicle] = {}
        self._back: list[int] = []
        """Lost vehicles whose telemetry came back, for `fly` to report."""
        self.released: set[int] = set()
        """Attitude-level flight: the system ids that refused OFFBOARD or left it (`offboard`): flown by
        someone else from then on, so sent nothing (in lockstep only the setpoints its clock needs, which
        it keeps but does not fly), and left out of the landing and the disarm."""
        self._next_heartbeat = 0.0
        self._tick: Callable[[], None] = lambda: None
        """The log's `tick` (closes its chunk on wall time), called every period and while waiting."""

    def note(self, text: str, level: int = INFO, rec: Recorder | None = None, echo: bool = True) -> None:
        """An event: to the record (which passes it on to the sink) or else the sink, and, if `echo`,
        to the operator's log too."""
        if echo:
            self.log(text)
        if rec is not None:
            rec.event(self.t_s, text, level)
        elif self.sink is not None:
            self.sink.event(self.t_s, text, level)

    def close(self) -> None:
        self._io.close()
        for link in self.links:
            link.close()

    def _poll(self, timeout_s: float) -> None:
        self._io.poll(timeout_s)

    def _wait(self, done: Callable[[VehicleLink], bool], timeout_s: float, what: str,
              retry: Callable[[VehicleLink], None] | None = None, retry_s: float = 0.25,
              links: list[VehicleLink] | None = None) -> None:
        links = self.mav_links if links is None else links
        deadline = time.monotonic() + timeout_s
        next_retry = 0.0
        while True:
            if self.ops is not None:
                self.ops.idle(self.state)
                if self.ops.status_due():
                    self.ops.publish(self.status())
            pending = [lk for lk in links if not done(lk)]
            if not pending:
                return
            now = time.monotonic()
            if now > deadline:
                ids = ", ".join(str(lk.sysid) for lk in pending)
                raise StationError(f"{what}: no answer from system id {ids} within {timeout_s:g} s")
            if retry is not None and now >= next_retry:
                for lk in pending:
                    retry(lk)
                next_retry = now + retry_s
            self._poll(0.02)

    def connect(self, timeout_s: float = 5.0) -> None:
        self.state = "connecting"
        def hello(lk: VehicleLink) -> None:
            lk.heartbeat()
            # Ask for its heartbeat now rather than wait up to a second for its 1 Hz one.
            lk.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT)

        booting: set[int] = set()

        def up(lk: VehicleLink) -> bool:
            """Heard, and not booting (a plant compiling its kernels says MAV_STATE_BOOT meanwhile)."""
            if lk.heartbeat_wall > 0.0 and lk.system_status == mavlink.MAV_STATE_BOOT:
                if lk.sysid not in booting:
                    booting.add(lk.sysid)
                    self.note(f"system id {lk.sysid} is booting: waiting for it")
                return False
            return lk.heartbeat_wall > 0.0

        try:
            self._wait(up, timeout_s, "waiting for heartbeats", retry=hello, retry_s=0.5)
        except StationError as exc:
            still = [lk.sysid for lk in self.mav_links if lk.system_status == mavlink.MAV_STATE_BOOT]
            if still:
                raise StationError(f"{exc}: system id {', '.join(map(str, still))} still booting (a first start "
                                   "compiles its kernels: give a longer --connect-timeout)") from None
            raise
        self.note(f"connected to system ids {', '.join(str(lk.sysid) for lk in self.links)}")

    def configure(self, timeout_s: float = 5.0) -> None:
        self.state = "configuring"
        tables = {v.sysid: param_table(v, self.scenario.seed) for v in self.scenario.vehicles}
        for link in self.mav_links:
            for name, value in tables[link.sysid].items():
                link.param_set(name, value)

        def confirmed(lk: VehicleLink) -> bool:
            return all(name in lk.params and math.isclose(lk.params[name], value, rel_tol=1e-6, abs_tol=1e-6)
                       for name, value in tables[lk.sysid].items())

        def resend(lk: VehicleLink) -> None:
            for name, value in tables[lk.sysid].items():
                if name not in lk.params:
                    lk.param_set(name, value)

        self._wait(confirmed, timeout_s, "setting parameters", retry=resend, retry_s=0.5)
        if self.scenario.command != WRENCH:  # the normalised thrust that hovers, as the vehicle reads it
            for link in self.mav_links:
                link.param_read(HOVER_PARAM)
            self._wait(lambda lk: HOVER_PARAM in lk.params, timeout_s, f"reading {HOVER_PARAM}",
                       retry=lambda lk: lk.param_read(HOVER_PARAM), retry_s=0.5)
        self._command_all(mavlink.MAV_CMD_SKEIN_SIM_RESET, timeout_s, "resetting the simulation",
                          float(self.scenario.seed))
        # A plant acknowledges a reset before it executes it, and a process hosting several vehicles
        # resets all of them on each one's request: an ARM sent on the last ACK could be read before
        # that last reset and be undone by it. A plant sends no frame between an ACK and its reset,
        # and the ACK cleared the older frames: once every vehicle has sent one, every reset is done.
        self._wait(lambda lk: bool(lk.frames), timeout_s, "waiting for the first frames after the reset")
        self.note(f"parameters set and confirmed; simulation reset (seed {self.scenario.seed})", echo=False)

    def _command_all(self, command: int, timeout_s: float, what: str, *params: float,
                     links: list[VehicleLink] | None = None, retry_s: float = 0.5) -> None:
        links = self.mav_links if links is None else links
        for link in links:
            link.command_long(command, *params)
        attempts = dict.fromkeys((lk.sysid for lk in links), 0)

        def retry(lk: VehicleLink) -> None:
            if attempts[lk.sysid] > 0:  # the first call of _wait's retry comes at once: not a retransmission
                lk.command_long(command, *params, confirmation=attempts[lk.sysid])
            attempts[lk.sysid] += 1

        self._wait(lambda lk: command in lk.acks, timeout_s, what, retry=retry, retry_s=retry_s, links=links)
        refused = [lk.sysid for lk in links if lk.acks[command] != mavlink.MAV_RESULT_ACCEPTED]
        if refused:
            raise StationError(f"{what}: refused by system id {', '.join(map(str, refused))}")

    def wait_for_leader(self, timeout_s: float = REMOTE_START_S) -> None:
        """A shard that does not fly the leader, or a leader flown by someone else: wait for its first
        state, from shard 0 or its telemetry (arm only then: an armed vehicle left without commands
        would go into its failsafe)."""
        self.state = "waiting for the leader"
        self._wait(lambda lk: lk.frame is not None, timeout_s, "waiting for the leader's state from "
                   + ("its telemetry" if self.external_leader is not None else "shard 0"),
                   links=[lk for lk in self.links if lk.remote])

    def arm(self, arm: bool = True, timeout_s: float = 5.0) -> None:
        """Arm or disarm every vehicle whose link is not lost."""
        self.state = "arming" if arm else "disarming"
        live = [lk for lk in self.mav_links if lk.sysid not in self.lost | self.released]
        self._command_all(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, timeout_s, "arming" if arm else "disarming",
                          1.0 if arm else 0.0, links=live, retry_s=ARM_RETRY_S if arm else 0.5)
        for lk in live:  # accepted by every vehicle: known now, before their next heartbeat says so
            lk.armed = arm
        self.note("armed" if arm else "disarmed", echo=False)

    # Flight.
    def fly(self, controller: FormationController, lockstep: bool, duration_s: float,
            progress: Callable[[dict[str, Any]], None] | None = None, frame_timeout_s: float = 3.0,
            summary: Summary | None = None) -> FlightRecord:
        """Fly the scenario, then land every vehicle and disarm. Returns the record of the scenario part
        (up to the operator's `land` when it comes first). `progress` gets {t_s, state, worst_error_m}
        every PROGRESS_EVERY periods.

        With `summary`, a flight whose record outgrows RECORD_BUDGET_BYTES keeps a window of it: the
        rows it drops are folded into `summary` (their log has them all), so that memory stays flat
        over a long flight; `metrics.summarize(rec, ..., earlier=summary)` then sums up the whole.

        In real time a vehicle silent for LOST_LINK_S is lost: reported once ("lost link: system id N"),
        sent nothing more, kept in the controller with its last measurement, left out of the landing and
        the disarm. If it is the leader, its last position (at rest, level) becomes the formation's
        reference: the followers hold formation on it for LEADER_HOLD_S, then land under it. Only when
        every vehicle is lost does the flight fail. A lost vehicle gets a heartbeat a second; if its
        telemetry comes back it is reported ("link back: system id N (restarted)" when its clock jumped)
        and stays out of the formation: a restarted plant gets its parameters again and stays disarmed
        on the ground; one that kept running is in its own failsafe.

        In lockstep a silent vehicle still ends the flight, and so does one whose state jumped (a frame
        older than the flight, or a position jump no flight makes in one period): StationError
        "system id N: state jumped (plant restarted?)".

        With an attitude or rate command (`offboard`), a vehicle that refuses OFFBOARD or leaves it is
        named and released, and the scenario ends there; with an external leader (real time only), its
        landing ends it."""
        sc = self.scenario
        if lockstep and self.external_leader is not None:
            raise StationError("a leader flown by someone else flies in real time only (not --lockstep)")
        n_ctrl = round(duration_s / sc.control_period_s)
        end_k = n_ctrl
        """The last recorded period: the scenario's end, or the period of the operator's land."""
        rows, fold = n_ctrl + 1, None
        if summary is not None and rows > (window := window_rows(len(self.links), RECORD_BUDGET_BYTES)):
            rows, fold = window, summary.add
        rec = Recorder([lk.sysid for lk in self.links], [v.role for v in sc.vehicles], controller.leader,
                       sc.frame, rows, controller.estimation, self.sink, fold=fold)
        status = {lk.sysid: lk.system_status for lk in self.links}
        stopped: set[int] = set()
        step = self._lockstep_frames if lockstep else self._realtime_frames
        t0 = time.monotonic()
        landing: WaypointTrajectory | None = None
        rec_wall: float | None = None
        land_s = round(30.0 / sc.control_period_s)
        self.state = "flying"
        self.lost = set()
        self._leader_optional = False
        self._io.keep_frames = lockstep
        for lk in self.links:
            if lk.remote:
                lk.keep = 1 << 20 if lockstep else 64
        self.restarted = set()
        self._lost_info, self._back = {}, []
        self.released = set()
        offboard = None if sc.command == WRENCH else OffboardControl(sc, self.links)
        self._tick = getattr(self.sink, "tick", None) or (lambda: None)
        reported: set[int] = set()
        lead_sysid = self.links[controller.leader].sysid
        remote_lead = next((lk for lk in self.links if lk.remote), None)
        """Shards 1..N-1: the leader's stand-in, whose states also say when shard 0 lands."""
        lead_up = False
        """An external leader has been in the air."""
        frozen_lead: np.ndarray | None = None
        """The leader lost: its last measured state, at rest, is the followers' formation reference."""
        self._rec = rec
        ops = self.ops
        deadlines = DeadlineStats()
        if self.external_leader is not None:
            host, port = self.external_leader
            self.note(f"leader (system id {lead_sysid}) flown by someone else: its state from its telemetry on "
                      f"{host}:{port}", INFO, rec)
        frames_it = step(frame_timeout_s, t0)
        every = list(range(len(self.links)))
        remote_any = any(lk.remote for lk in self.links)
        update = whole(controller.update)  # compiled calls: an interrupt comes after them, never inside
        while True:
            try:
                k, t_s, frames_k, meas, rows = next(frames_it)
            except StopIteration:
                break
            except StationError as exc:  # a lost link: in the log before it ends the flight
                self.note(str(exc), ERROR, rec, echo=False)  # the command line prints it
                raise
            self.t_s = t_s
            left = offboard.problems() if offboard is not None else []  # before the vehicles' texts are taken
            self._vehicle_events(rec, status)
            for sysid in sorted(self.lost - reported):
                reported.add(sysid)
                self.note(f"lost link: system id {sysid}", ERROR, rec)
                if sysid == lead_sysid:
                    frozen_lead = at_rest(meas[controller.leader])
                    end_k = min(end_k, k + round(LEADER_HOLD_S / sc.control_period_s))
                    self.note(f"leader lost: followers hold formation for {LEADER_HOLD_S:g} s, then land",
                              WARNING, rec)
            for sysid, why in left:
                # Flown by someone else from now on: the others land (the leader's last state, at rest, leads them).
                self.released.add(sysid)
                self.note(f"system id {sysid}: {why}; stopping: the others land", ERROR, rec)
                end_k = min(end_k, k)
                if sysid == lead_sysid and frozen_lead is None:
                    frozen_lead = at_rest(meas[controller.leader])
            if self._lost_info:
                self._service_lost(rec)
            if self.external_leader is not None and k == end_k + 1 and frozen_lead is None:
                frozen_lead = at_rest(meas[controller.leader])  # the followers land under where it is now
            if frozen_lead is not None:
                meas[controller.leader] = frozen_lead
                if landing is not None:  # a virtual leader on the landing path leads the followers down
                    p, v, _ = landing.sample_acc(t_s)
                    meas[controller.leader, 0:3], meas[controller.leader, 3:6] = p, v
            if ops is not None:
                ops.service(controller, t_s, landing is not None)
                if ops.land_requested and landing is None and end_k > k:
                    end_k = k  # this period is the last one recorded; the landing starts with the next
                if landing is None:
                    self.state = ops.state
            if remote_lead is not None and landing is None and 0 <= remote_lead.end_k < end_k:
                end_k = max(remote_lead.end_k, k - 1)  # shard 0 lands (an operator's land): so does this one
            if self.external_leader is not None and landing is None:  # its landing ends the formation's flight
                lead_link = self.links[controller.leader]
                lead_up = lead_up or not frames_k[controller.leader].on_ground
                if lead_up and (frames_k[controller.leader].on_ground or lead_link.landing) and end_k > k:
                    end_k = k
                    self.note(f"the leader (system id {lead_sysid}) is landing: the followers land", INFO, rec)
            if self.leader_pub is not None:  # the other shards fly on the leader as flown here, and land with it
                self.leader_pub.put(k, t_s, meas[controller.leader], end_k)
            if k == end_k + 1 and landing is None:
                landing = self._landing_path(controller, meas, t_s, rec)
                self._leader_optional = True
                self.state = "landing"
            out = update(t_s, meas)
            if k > end_k + 1 and (all(f.on_ground for lk, f in zip(self.links, frames_k, strict=True)
                                      if lk.sysid not in self.lost | self.released) or k > end_k + land_s):
                break
            if k == end_k + 1:
                rec_wall = time.monotonic() - t0
            wrench = out[:, O_THRUST:O_THRUST + 4].copy()
            down: set[int] = set()
            if offboard is None and landing is None and not (remote_any or self.lost or self.released):
                # The common period: a command to every vehicle, each stamped with its frame.
                to, stamps = every, [f.time_usec for f in frames_k]
                self._io.send_wrenches(to, stamps, wrench)
            else:
                to, stamps = [], []
                for i, (link, f) in enumerate(zip(self.links, frames_k, strict=True)):
                    if link.sysid in self.lost or link.remote or (link.sysid in self.released and not lockstep):
                        continue  # nothing to a lost vehicle (its own failsafe has it), nor to another shard's
                    if landing is not None and f.meas[2] < 0.05:
                        wrench[i] = 0.0  # touch-down: stop the rotors
                        down.add(i)
                        if link.sysid not in stopped:
                            stopped.add(link.sysid)
                            self.note(f"system id {link.sysid}: landed, rotors stopped", INFO, rec, echo=False)
                    to.append(i)
                    stamps.append(f.time_usec)
                if offboard is None:
                    self._io.send_wrenches(to, stamps, wrench[to])
                else:
                    offboard.send(self._io, to, stamps, out, meas, down)
            if not lockstep:
                deadlines.add(self._io.sent_at, self._io.frame_rx[to], self.rt_fresh, sc.control_period_s)
            # The rest comes after the commands are out: in lockstep the plants step meanwhile (the
            # record and its log are a fifth of the station's work per period).
            if k <= end_k:
                # An external leader has no reference: its own position stands in (its error reads 0).
                p_ref = controller.p_ref if self.external_leader is None else meas[controller.leader, 0:3]
                acc, wind = rows if rows is not None else (np.stack([f.true_accel for f in frames_k]),
                                                           np.stack([f.wind_enu for f in frames_k]))
                rec.append(t_s, meas, out if self.external_leader is None else unflown(out, controller.leader),
                           acc, wind, p_ref, controller.L_d)
            if progress is not None and k % PROGRESS_EVERY == 0:
                err = formation_errors(meas, controller.leader, controller.L_d, controller.yaw_only)
                worst = float(np.nanmax(err)) if np.isfinite(err).any() else math.nan
                progress({"t_s": t_s, "state": self.state, "worst_error_m": worst if math.isfinite(worst) else None})
            if ops is not None and ops.status_due():
                ops.publish(self.status(meas, controller))
            self._tick()
        self._rec = None  # the events after the flight go to the log alone
        self._io.keep_frames = True
        self.arm(False)
        self.state = "landed"
        if ops is not None:
            ops.publish(self.status())
        out_rec = rec.finish()
        out_rec.meta["flight_wall_s"] = rec_wall if rec_wall is not None else time.monotonic() - t0
        if not lockstep:
            out_rec.meta["realtime"] = deadlines.summary()
        out_rec.meta["lost"] = sorted(self.lost)
        if self.external_leader is not None:
            out_rec.meta["external_leader"] = lead_sysid
        return out_rec
