"""The ground station: MAVLink/UDP links to N `sitl-plant` vehicles and the `fly` procedure.

    connect (heartbeats) -> configure (parameters, initial state, reset) -> arm
    -> fly the scenario (lockstep or real time) -> land -> disarm

The controller is the same `FormationController` as the in-process path; what differs is the wire:
telemetry arrives as NED/FRD float32 and is converted once, here, by `mavlink_dialect.frames`.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numba import njit

from gcs_formation.control.backstepping import O_THRUST
from gcs_formation.control.formation_controller import FormationController
from gcs_formation.log.metrics import formation_errors
from gcs_formation.log.record import DEBUG, ERROR, INFO, WARNING, FlightRecord, Recorder, StepSink
from gcs_formation.scenario.model import Scenario, VehicleSpec
from gcs_formation.scenario.trajectory import WaypointTrajectory
from gcs_formation.station.fleet_io import FleetIO, split_enu, telemetry_enu
from gcs_formation.station.shard import LeaderFeed, LeaderPublisher, RemoteLeaderLink
from gcs_formation.station.timing import DeadlineStats
from mavlink_dialect import frames, mavlink
from mavlink_dialect.signing import LinkSigning

if TYPE_CHECKING:
    from gcs_formation.station.ops import Operations

SPIN_S = 0.0005
"""Lockstep: poll without blocking this long before sleeping in select. A blocked process takes tens
of microseconds to wake on a datagram, which, twice per period, would dominate the handshake."""

LINK_TIMEOUT_S = 3.0
"""A vehicle whose last heartbeat is older than this (wall) is shown with its link down."""
LOST_LINK_S = 1.0
"""Real time: a vehicle with no telemetry frame for longer than this (wall) has lost its link. It is
reported once, is sent nothing but a heartbeat a second, and the rest of the formation flies on (see
`Station.fly`)."""
LOST_HEARTBEAT_S = 1.0
"""Real time: how often a lost vehicle gets a heartbeat, so that a restarted plant (which answers whoever
sends to its port) learns where the station is and its telemetry comes back."""
RESTART_CLOCK_S = 0.5
"""Real time: telemetry that comes back with a clock this far (s) from the vehicle's old one (its last
frame time plus the wall time since) is from a restarted plant; closer, the plant kept running."""
RESTORE_RETRY_S = 0.5
RESTORE_TRIES = 10
"""A restarted plant's parameters are re-sent every RESTORE_RETRY_S until confirmed, this many times."""
JUMP_M = 1.0
"""Lockstep: a position change larger than this (m) from one control period to the next is no flight
(500 m/s at 500 Hz): the plant's state jumped under us (restarted or reset by someone else)."""
REMOTE_START_S = 120.0
"""A shard waits this long for the leader's first state from shard 0 (which may still be connecting
and configuring a hundred vehicles)."""
ARM_RETRY_S = 0.1
"""Arming re-sends an unanswered ARM this often: the vehicles armed first must get their first command
within their real-time failsafe's 0.5 s, while a lost ARM or ACK (10 % loss each way) is retried."""
KEEP_FRAMES = 32
"""Frames kept per link for the lockstep handshake (only the newest periods matter)."""
LEADER_HOLD_S = 2.0
"""Real time, the leader lost: the followers hold formation on its last position this long, then land."""
PROGRESS_EVERY = 50
"""Control periods between two progress reports (0.1 s of simulated time at 500 Hz)."""
_MODES = {mavlink.MAV_STATE_STANDBY: "standby", mavlink.MAV_STATE_ACTIVE: "active",
          mavlink.MAV_STATE_CRITICAL: "failsafe", mavlink.MAV_STATE_EMERGENCY: "emergency"}

GCS_SYSID = 255
GCS_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER


class StationError(RuntimeError):
    """A flight that cannot go on, with the vehicles at fault named by system id."""


@dataclass(slots=True)
class Frame:
    """One vehicle's telemetry for one control period, converted to ENU/FLU."""

    time_usec: int
    meas: np.ndarray
    """pos_enu, vel_enu, euler (roll, pitch, yaw), omega_flu."""
    true_accel: np.ndarray
    """accel_enu (3), Euler accelerations (3)."""
    wind_enu: np.ndarray
    on_ground: bool


@njit(cache=True)
def _first_jump(previous: np.ndarray, meas: np.ndarray, limit_m: float) -> tuple[int, float]:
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


@dataclass
class LostVehicle:
    """A vehicle lost in a real-time flight: what the controller keeps of it, and what became of it."""

    frame: Frame
    """Its last frame before the loss: the controller keeps this measurement, whatever comes later."""
    wall: float
    """When that frame arrived (monotonic)."""
    back: bool = False
    """Its telemetry came back (reported once)."""
    restarted: bool = False
    """It came back from a restarted plant (its clock jumped): disarmed, its parameters lost."""
    back_wall: float = 0.0
    """When its telemetry came back (monotonic)."""
    restoring: bool = False
    """After a restart: its parameters are being sent again (until confirmed, or RESTORE_TRIES)."""
    params: dict[str, float] = field(default_factory=dict)
    """The parameters sent again and not yet confirmed."""
    next_try: float = 0.0
    tries: int = 0


@dataclass
class VehicleLink:
    """One vehicle's MAVLink endpoint, seen from the ground."""

    remote: ClassVar[bool] = False
    """False: a MAVLink link (see `shard.RemoteLeaderLink` for the other kind)."""

    sysid: int
    address: tuple[str, int]
    signing_key: bytes | None = field(default=None, repr=False)
    """The vehicle's MAVLink 2 signing key, if it signs: then all we send is signed and only telemetry
    signed with this key is taken."""
    sock: socket.socket = field(init=False)
    signing: LinkSigning | None = field(default=None, init=False, repr=False)
    mav: object = field(init=False)
    frame: Frame | None = None
    frames: dict[int, Frame] = field(default_factory=dict)
    heartbeat_wall: float = 0.0
    frame_wall: float = 0.0
    """Wall (monotonic) time of the last complete telemetry frame."""
    armed: bool = False
    system_status: int = 0
    params: dict[str, float] = field(default_factory=dict)
    acks: dict[int, int] = field(default_factory=dict)
    statustext: list[tuple[int, str]] = field(default_factory=list)
    """(MAV_SEVERITY, text) of each STATUSTEXT not yet taken by the station."""
    _att: object = None
    _lpn: object = None
    _last_cmd: bytes | None = None
    _shared: bool = False
    """The socket is the station's one socket for all its unsigned links (`fleet_io`): send with
    sendto; the reading is done there."""

    def __post_init__(self) -> None:
        family = socket.AF_INET6 if ":" in self.address[0] else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind(("::1" if family == socket.AF_INET6 else "127.0.0.1", 0))
        self.sock.connect(self.address)
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.mav.robust_parsing = True
        if self.signing_key is not None:
            self.signing = LinkSigning(self.signing_key)
            self.signing.attach(self.mav)

    def close(self) -> None:
        if not self._shared:
            self.sock.close()

    def share(self, sock: socket.socket) -> None:
        """Use the station's shared socket instead of a socket of its own."""
        self.sock.close()
        self.sock, self._shared = sock, True

    def send(self, msg: object) -> None:
        self._send_bytes(self._pack(msg))

    def _pack(self, msg: object) -> bytes:
        """Pack with the next sequence number (pymavlink's `pack` alone leaves it where it is)."""
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return data

    def _send_bytes(self, data: bytes) -> None:
        # Nobody listening yet (ICMP port unreachable) or a full buffer: UDP semantics, not an error.
        try:
            if self._shared:
                self.sock.sendto(data, self.address)
            else:
                self.sock.send(data)
        except (ConnectionRefusedError, BlockingIOError):
            pass

    def poll(self) -> None:
        """Read and handle everything that has arrived."""
        while True:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, ConnectionRefusedError):
                return
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:
                continue
            for m in msgs:
                # Signing on: unsigned and forged frames come back as BAD_DATA, unknown ids unverified.
                if self.signing is not None and not m.get_signed():
                    continue
                if m.get_srcSystem() == self.sysid:
                    self._handle(m)

    def _handle(self, m: object) -> None:
        kind = m.get_type()
        if kind == "HEARTBEAT":
            self.heartbeat_wall = time.monotonic()
            self.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.system_status = m.system_status
        elif kind == "ATTITUDE":
            self._att = m
        elif kind == "LOCAL_POSITION_NED":
            self._lpn = m
        elif kind == "SKEIN_GROUND_TRUTH":
            if self._att is not None and self._lpn is not None:
                self._complete(m)
        elif kind == "PARAM_VALUE":
            self.params[m.param_id] = m.param_value
        elif kind == "COMMAND_ACK":
            self.acks[m.command] = m.result
            if m.command == mavlink.MAV_CMD_SKEIN_SIM_RESET:
                # The plant acknowledges before it resets: every frame before this is from the old run.
                self.frames.clear()
                self.frame = None
        elif kind == "STATUSTEXT":
            self.statustext.append((m.severity, m.text))

    def _complete(self, gt: object) -> None:
        att, lpn = self._att, self._lpn
        raw = np.array([[lpn.x, lpn.y, lpn.z, lpn.vx, lpn.vy, lpn.vz, att.roll, att.pitch, att.yaw,
                         att.rollspeed, att.pitchspeed, att.yawspeed, *gt.wind_ned, *gt.accel_ned, *gt.euler_accel]])
        meas, acc, wind = split_enu(telemetry_enu(raw))
        self.take(Frame(gt.time_usec, meas[0], acc[0], wind[0], bool(gt.on_ground)), time.monotonic())

    def take(self, f: Frame, wall: float, keep: bool = True) -> None:
        """The newest frame (received at `wall`, monotonic), also kept by time if `keep`."""
        self.frame = f
        self.frame_wall = wall
        if keep:
            self.frames[f.time_usec] = f
            if len(self.frames) > 2 * KEEP_FRAMES:
                for key in sorted(self.frames)[:-KEEP_FRAMES]:
                    del self.frames[key]

    # Commands.
    def heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                    mavlink.MAV_STATE_ACTIVE, 3))

    def command_long(self, command: int, *params: float, confirmation: int = 0) -> None:
        """Send a COMMAND_LONG; retransmissions carry confirmation 1, 2, ... (MAVLink's command
        protocol), so that the vehicle can tell a lost ACK from a new command."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if confirmation == 0:
            self.acks.pop(command, None)
        self.send(mavlink.MAVLink_command_long_message(self.sysid, 1, command, min(confirmation, 255), *p))

    def param_set(self, name: str, value: float) -> None:
        self.params.pop(name, None)
        self.send(mavlink.MAVLink_param_set_message(self.sysid, 1, name.encode(), float(value),
                                                    mavlink.MAV_PARAM_TYPE_REAL32))

    def wrench(self, time_usec: int, thrust_n: float, torque_flu: np.ndarray) -> None:
        tau = frames.flu_to_frd(torque_flu)
        msg = mavlink.MAVLink_thrust_torque_target_message(int(time_usec), self.sysid, 1, float(thrust_n),
                                                           [float(x) for x in tau])
        self._last_cmd = self._pack(msg)
        self.resend_last()

    def resend_last(self) -> None:
        """Send the last command again: in lockstep, a duplicate asks the plant to repeat its frame."""
        if self._last_cmd is not None:
            self._send_bytes(self._last_cmd)


def _same_param(sent: float, value: float) -> bool:
    return math.isclose(sent, value, rel_tol=1e-6, abs_tol=1e-6)


def param_table(v: VehicleSpec, seed: int) -> dict[str, float]:
    """The plant parameters that make a vehicle the scenario's: true physics, initial state, wind."""
    p, w, init = v.true_params, v.wind, v.initial
    ned = frames.enu_to_ned(init.pos_enu_m)
    return {
        "SIM_MASS": p.mass_kg, "SIM_IXX": p.ixx_kgm2, "SIM_IYY": p.iyy_kgm2, "SIM_IZZ": p.izz_kgm2,
        "SIM_CT": p.c_thrust, "SIM_CD": p.c_rotor_drag, "SIM_ARM": p.arm_m, "SIM_IR": p.rotor_inertia_kgm2,
        "SIM_WMAX": p.rotor_speed_max, "SIM_RHO": p.air_density_kgm3, "SIM_CDRAG": p.drag_coeff,
        "SIM_AX": p.area_x_m2, "SIM_AY": p.area_y_m2, "SIM_AZ": p.area_z_m2,
        "SIM_RCX": p.aero_centre_flu_m[0], "SIM_RCY": p.aero_centre_flu_m[1], "SIM_RCZ": p.aero_centre_flu_m[2],
        "SIM_TAU_M": p.motor_time_constant_s,
        "SIM_INIT_N": float(ned[0]), "SIM_INIT_E": float(ned[1]), "SIM_INIT_D": float(ned[2]),
        "SIM_INIT_YAW": float(frames.wrap_pi(math.pi / 2 - init.yaw_rad)),
        "SIM_WIND_SPD": w.speed_mps, "SIM_WIND_DIR": w.direction_rad, "SIM_WIND_OMG": w.omega_radps,
        "SIM_WIND_VZ": w.vertical_mps, "SIM_WIND_NOISE": w.noise_mps, "SIM_WIND_SEED": float(seed),
    }


class Station:
    """Links to every vehicle of a scenario; `fly` runs the whole procedure."""

    def __init__(self, scenario: Scenario, addresses: dict[int, tuple[str, int]],
                 log: Callable[[str], None] = lambda s: None, sink: StepSink | None = None,
                 ops: Operations | None = None, spin_s: float = SPIN_S,
                 signing_keys: dict[int, bytes] | None = None, leader_feed: LeaderFeed | None = None,
                 leader_pub: LeaderPublisher | None = None) -> None:
        self.scenario = scenario
        self.spin_s = spin_s
        """Lockstep: how long to poll without blocking before sleeping (SPIN_S; 0 when the processes
        outnumber the cores, where spinning takes the CPU from the work)."""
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
            else VehicleLink(v.sysid, addresses[v.sysid], keys.get(v.sysid)) for v in scenario.vehicles]
        """One per vehicle, in the scenario's order. A shard that does not fly the leader has a
        `shard.RemoteLeaderLink` in its place, fed by shard 0 over Zenoh."""
        self.mav_links = [lk for lk in self.links if not lk.remote]
        """The links this station talks MAVLink to (connects, configures, arms, commands)."""
        self.leader_pub = leader_pub
        """Shard 0 of several: publishes the leader's state, as flown, every control period."""
        self._leader_optional = False
        """Lockstep, landing: a remote leader's frame may be the last one (shard 0 may be done)."""
        self._io = FleetIO(self.links, GCS_SYSID, GCS_COMPID)
        """Every link's telemetry and commands, batched (signed links go through their own path)."""
        _first_jump(np.zeros((1, 3)), np.zeros((1, 12)), JUMP_M)  # loaded now, not in the first period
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

        self._wait(lambda lk: lk.heartbeat_wall > 0.0, timeout_s, "waiting for heartbeats", retry=hello, retry_s=0.5)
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
        """A shard that does not fly the leader: wait for its first state from shard 0 (arm only then:
        an armed vehicle left without commands would go into its failsafe)."""
        self.state = "waiting for the leader"
        self._wait(lambda lk: lk.frame is not None, timeout_s, "waiting for the leader's state from shard 0",
                   links=[lk for lk in self.links if lk.remote])

    def arm(self, arm: bool = True, timeout_s: float = 5.0) -> None:
        """Arm or disarm every vehicle whose link is not lost."""
        self.state = "arming" if arm else "disarming"
        live = [lk for lk in self.mav_links if lk.sysid not in self.lost]
        self._command_all(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, timeout_s, "arming" if arm else "disarming",
                          1.0 if arm else 0.0, links=live, retry_s=ARM_RETRY_S if arm else 0.5)
        for lk in live:  # accepted by every vehicle: known now, before their next heartbeat says so
            lk.armed = arm
        self.note("armed" if arm else "disarmed", echo=False)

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
                             "armed": lk.armed, "mode": _MODES.get(lk.system_status, f"state {lk.system_status}"),
                             "pos_enu_m": [float(x) for x in pos], "formation_error_m": e})
        return {"t_s": float(self.t_s), "state": self.state, "vehicles": vehicles}

    # Flight.
    def fly(self, controller: FormationController, lockstep: bool, duration_s: float,
            progress: Callable[[dict[str, Any]], None] | None = None, frame_timeout_s: float = 3.0) -> FlightRecord:
        """Fly the scenario, then land every vehicle and disarm. Returns the record of the scenario part
        (up to the operator's `land` when it comes first). `progress` gets {t_s, state, worst_error_m}
        every PROGRESS_EVERY periods.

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
        "system id N: state jumped (plant restarted?)"."""
        sc = self.scenario
        n_ctrl = round(duration_s / sc.control_period_s)
        end_k = n_ctrl
        """The last recorded period: the scenario's end, or the period of the operator's land."""
        rec = Recorder([lk.sysid for lk in self.links], [v.role for v in sc.vehicles], controller.leader,
                       sc.frame, n_ctrl + 1, controller.estimation, self.sink)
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
        self._tick = getattr(self.sink, "tick", None) or (lambda: None)
        reported: set[int] = set()
        lead_sysid = self.links[controller.leader].sysid
        remote_lead = next((lk for lk in self.links if lk.remote), None)
        """Shards 1..N-1: the leader's stand-in, whose states also say when shard 0 lands."""
        frozen_lead: np.ndarray | None = None
        """The leader lost: its last measured state, at rest, is the followers' formation reference."""
        self._rec = rec
        ops = self.ops
        deadlines = DeadlineStats()
        frames_it = step(frame_timeout_s, t0)
        while True:
            try:
                k, t_s, frames_k, meas = next(frames_it)
            except StopIteration:
                break
            except StationError as exc:  # a lost link: in the log before it ends the flight
                self.note(str(exc), ERROR, rec, echo=False)  # the command line prints it
                raise
            self.t_s = t_s
            self._vehicle_events(rec, status)
            for sysid in sorted(self.lost - reported):
                reported.add(sysid)
                self.note(f"lost link: system id {sysid}", ERROR, rec)
                if sysid == lead_sysid:
                    frozen_lead = meas[controller.leader].copy()
                    frozen_lead[3:6] = 0.0  # at rest, level, on its last position and yaw
                    frozen_lead[6:8] = 0.0
                    frozen_lead[9:12] = 0.0
                    hold_k = k + round(LEADER_HOLD_S / sc.control_period_s)
                    if hold_k < end_k:
                        end_k = hold_k
                    self.note(f"leader lost: followers hold formation for {LEADER_HOLD_S:g} s, then land",
                              WARNING, rec)
            if self._lost_info:
                self._service_lost(rec)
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
            if self.leader_pub is not None:  # the other shards fly on the leader as flown here, and land with it
                self.leader_pub.put(k, t_s, meas[controller.leader], end_k)
            if k == end_k + 1 and landing is None:
                landing = self._landing_path(controller, meas, t_s, rec)
                self._leader_optional = True
                self.state = "landing"
            out = controller.update(t_s, meas)
            if k > end_k + 1 and (all(f.on_ground for lk, f in zip(self.links, frames_k, strict=True)
                                      if lk.sysid not in self.lost) or k > end_k + land_s):
                break
            if k == end_k + 1:
                rec_wall = time.monotonic() - t0
            wrench = out[:, O_THRUST:O_THRUST + 4].copy()
            to, stamps = [], []
            for i, (link, f) in enumerate(zip(self.links, frames_k, strict=True)):
                if link.sysid in self.lost or link.remote:
                    continue  # nothing to a lost vehicle (its own failsafe has it), nor to another shard's
                if landing is not None and f.meas[2] < 0.05:
                    wrench[i] = 0.0  # touch-down: stop the rotors
                    if link.sysid not in stopped:
                        stopped.add(link.sysid)
                        self.note(f"system id {link.sysid}: landed, rotors stopped", INFO, rec, echo=False)
                to.append(i)
                stamps.append(f.time_usec)
            self._io.send_wrenches(to, stamps, wrench[to])
            if not lockstep:
                deadlines.add(self._io.sent_at, self._io.frame_rx[to], self.rt_fresh, sc.control_period_s)
            # The rest comes after the commands are out: in lockstep the plants step meanwhile (the
            # record and its log are a fifth of the station's work per period).
            if k <= end_k:
                rec.append(t_s, meas, out, np.stack([f.true_accel for f in frames_k]),
                           np.stack([f.wind_enu for f in frames_k]), controller.p_ref, controller.L_d)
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
        return out_rec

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

    def _lockstep_frames(self, timeout_s: float, t0: float):
        """Yield (k, t_s, frames, meas) in lockstep: frame k of every vehicle, one period apart (meas:
        their measurements stacked). A vehicle whose state jumps (a frame older than the previous
        period's, as from a restarted plant, or a position jump of more than JUMP_M in one period) ends
        the flight: StationError naming it."""
        h_us = round(self.scenario.control_period_s * 1e6)
        k = 0
        last_cmd_wall = time.monotonic()
        previous: np.ndarray | None = None
        """The positions of the previous period."""
        while True:
            usec = k * h_us
            spin_from = time.monotonic()
            deadline = spin_from + timeout_s
            while True:
                self._io.poll(0.0)
                missing = [lk for lk in self.links if usec not in lk.frames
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
                if now - spin_from > self.spin_s:
                    self._tick()
                    self._io.poll(0.05)
            frames_k = [lk.frames.pop(usec) if usec in lk.frames or not lk.remote else lk.frame
                        for lk in self.links]
            meas = np.stack([f.meas for f in frames_k])
            if previous is not None:
                self._check_continuity(previous, meas, frames_k)
            previous = meas[:, 0:3].copy()
            yield k, usec / 1e6, frames_k, meas
            last_cmd_wall = time.monotonic()
            k += 1

    def _all_new(self, idx: list[int], served: list[float]) -> bool:
        """Every link of `idx` has a frame that arrived after `served` (its arrival last period)."""
        return all(self.links[i].frame_wall > served[i] for i in idx)

    def _realtime_frames(self, timeout_s: float, t0: float):
        """Yield (k, t_s, frames, meas): the newest frame of every vehicle once per control period of wall
        time (a lost vehicle's last frame before the loss), and their measurements stacked; marks lost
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
                yield k, k * h, frames_k, np.stack([f.meas for f in frames_k])
            else:
                if now >= self._next_heartbeat:  # so that a restarted plant learns where we are
                    self._next_heartbeat = now + LOST_HEARTBEAT_S
                    for lk in self.links:
                        if lk.sysid in self._lost_info and not self._lost_info[lk.sysid].back:
                            lk.heartbeat()
                frames_k = [self._lost_info[lk.sysid].frame if lk.sysid in self._lost_info else lk.frame
                            for lk in self.links]
                yield k, k * h, frames_k, np.stack([f.meas for f in frames_k])
            k += 1

    def _lose(self, sysid: int, lost: LostVehicle) -> None:
        self.lost.add(sysid)
        self._lost_info[sysid] = lost

    def _check_continuity(self, previous: np.ndarray, meas: np.ndarray, frames_k: list[Frame]) -> None:
        """Lockstep: no vehicle moved more than JUMP_M between two consecutive periods (positions)."""
        i, moved = _first_jump(previous, meas, JUMP_M)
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
            if lost.restarted:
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
                               if not (name in lk.params and _same_param(lk.params[name], value))}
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
