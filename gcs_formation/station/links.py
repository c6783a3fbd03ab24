"""The station's link to one vehicle (`VehicleLink`): its socket, what it last heard, the frames it
decoded, and the commands it sends; the station's timing constants."""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from gcs_formation.scenario.model import VehicleSpec
from gcs_formation.station.telemetry import split_enu, telemetry_enu
from mavlink_dialect import frames, mavlink
from mavlink_dialect.signing import LinkSigning
from sitl_plant.autopilot.params import PARAMS
from sitl_plant.common.validate import is_loopback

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

MODES = {mavlink.MAV_STATE_STANDBY: "standby", mavlink.MAV_STATE_ACTIVE: "active",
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
    mode_events: list[tuple[str, int]] = field(default_factory=list)
    """("mode", HEARTBEAT custom_mode) and ("ack", DO_SET_MODE result), in arrival order, for the station's
    mode handling (`offboard`) to drain: the order tells a heartbeat sent before a mode change from one after."""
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
        # Loopback unless the vehicle is elsewhere (then the kernel's route picks the source address).
        local = ("::1" if family == socket.AF_INET6 else "127.0.0.1") if is_loopback(self.address[0]) else ""
        self.sock.bind((local, 0))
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

    def pack(self, msg: object) -> bytes:
        """A message packed for this link (signed if it signs), its sequence number taken."""
        return self._pack(msg)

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
        for m in received(self.sock, self.mav, self.sysid, self.signing is not None):
            self._handle(m)

    def _handle(self, m: object) -> None:
        kind = m.get_type()
        if kind == "HEARTBEAT":
            take_heartbeat(self, m)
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
            if m.command == mavlink.MAV_CMD_DO_SET_MODE:
                self.mode_events.append(("ack", m.result))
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

    def param_read(self, name: str) -> None:
        self.params.pop(name, None)
        self.send(mavlink.MAVLink_param_request_read_message(self.sysid, 1, name.encode(), -1))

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


def received(sock: socket.socket, mav: object, sysid: int, signed: bool = False) -> Iterator[object]:
    """Every message waiting on `sock` from system `sysid`, decoded by `mav` (only signed ones if
    `signed`: with signing on, unsigned and forged frames come back as BAD_DATA, unknown ids unverified)."""
    while True:
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # not MAVLink: dropped
            continue
        for m in msgs:
            if (not signed or m.get_signed()) and m.get_srcSystem() == sysid:
                yield m


def take_heartbeat(link: VehicleLink | object, m: object) -> None:
    """What a link keeps of a vehicle's HEARTBEAT: when, arming, state, and its mode as an event."""
    link.heartbeat_wall = time.monotonic()
    link.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    link.system_status = m.system_status
    link.mode_events.append(("mode", m.custom_mode))
    del link.mode_events[:-64]  # nobody drains them in a wrench flight


def same_param(sent: float, value: float) -> bool:
    return math.isclose(sent, value, rel_tol=1e-6, abs_tol=1e-6)


def param_table(v: VehicleSpec, seed: int) -> dict[str, float]:
    """The plant parameters that make a vehicle the scenario's: true physics, initial state, wind, and
    its sensors where it has any."""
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
        "SIM_AZW": p.area_z_wind_m2, "SIM_TURB_W20": w.turbulence_w20_mps, "SIM_TURB_ALT": w.turbulence_altitude_m,
        **sensor_params(v),
    }


WIRE_SENSORS = {d.name: d.key for d in PARAMS if d.kind == "sens"}
"""The sensor errors a SITL vehicle takes as parameters (`sitl_plant.autopilot.params`): all but the
acceleration's, which is not telemetry (the log's only)."""


def sensor_params(v: VehicleSpec) -> dict[str, float]:
    """A vehicle's sensors as SIM_SNS_* parameters: none for perfect sensors (so that any autopilot
    takes the table); a sensor error the wire does not carry is refused, not silently dropped."""
    if v.sensors.off:
        return {}
    other = [f for f in type(v.sensors).__dataclass_fields__ if f not in WIRE_SENSORS.values()
             and getattr(v.sensors, f) != 0.0]
    if other:
        raise StationError(f"system id {v.sysid}: sensors.{other[0]} is flown in-process only (simulate, study): "
                           "a SITL vehicle's telemetry has no acceleration")
    return {name: float(getattr(v.sensors, key)) for name, key in WIRE_SENSORS.items()}
