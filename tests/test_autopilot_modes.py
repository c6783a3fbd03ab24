"""The modes a stock client flies, without processes or sockets: an `Autopilot` on a `Plant`, stepped
in simulated time (offboard velocity and position setpoints, offboard loss -> LOITER, RTL, STABILIZED
sticks), and the link's services through `Orders` and a recording face (SET_MESSAGE_INTERVAL,
TIMESYNC, the HEARTBEAT at once on a failsafe disarm)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from mavlink_dialect import mavlink
from sitl_plant.autopilot.modes import FlightMode
from sitl_plant.autopilot.navigator import Sticks
from sitl_plant.autopilot.position import PositionTarget
from sitl_plant.autopilot.status import VehicleStatus
from sitl_plant.autopilot.vehicle import Autopilot
from sitl_plant.config import GpsConfig, VehicleConfig
from sitl_plant.physics.dynamics import EUL, OMG, POS, VEL
from sitl_plant.physics.params import InitialState, VehicleParams
from sitl_plant.physics.plant import Plant
from sitl_plant.wire import services
from sitl_plant.wire.endpoint import VehicleEndpoint
from sitl_plant.wire.orders import Orders
from sitl_plant.wire.reports import LinkStats
from sitl_plant.wire.values import Message
from tests.autopilot_helpers import Env

DT = 0.004
"""Control period (s) of these flights: 4 physics steps each."""
NAN3 = (math.nan, math.nan, math.nan)


class Sim:
    """One vehicle flown in simulated time, its wall clock the simulated one (real-time rules on)."""

    def __init__(self, cfg: VehicleConfig | None = None) -> None:
        self.cfg = cfg or VehicleConfig()
        self.plant = Plant([self.cfg.params], [self.cfg.initial], physics_dt_s=0.001)
        self.ap = Autopilot(self.plant, 0, self.cfg, Env(), DT)
        self.now = 0.0

    @property
    def x(self) -> np.ndarray:
        return self.plant.state[0]

    def fly(self, seconds: float, each: Callable[[float], object] | None = None,
            until: Callable[[], bool] | None = None) -> bool:
        """Control periods for `seconds` (`each(now)` before every one); True when `until` came true."""
        for _ in range(round(seconds / DT)):
            if each is not None:
                each(self.now)
            self.ap.control(self.now, realtime=True)
            self.plant.step(round(DT / 0.001))
            self.ap.after_step()
            self.now += DT
            if until is not None and until():
                return True
        return until is None

    def take_off(self) -> None:
        assert self.ap.arm(self.now) is None
        assert self.ap.set_mode(FlightMode.TAKEOFF, self.now) is None
        assert self.fly(15.0, until=lambda: self.ap.mode is FlightMode.LOITER)
        assert self.x[POS + 2] == pytest.approx(2.5, abs=0.1)


@pytest.mark.parametrize("speed_mps", [0.5, 1.5])
def test_takeoff_climbs_at_mpc_tko_speed(speed_mps: float) -> None:
    """MPC_TKO_SPEED caps the climb's velocity setpoint on the way to MIS_TAKEOFF_ALT, as on PX4 (the
    position loop alone would ask 3 m/s at once: 1.2/s of 2.5 m); the velocity loop overshoots it by
    under a tenth."""
    s = Sim()
    s.ap.nav.p = replace(s.ap.nav.p, takeoff_speed_mps=speed_mps)
    climb: list[float] = []
    assert s.ap.arm(s.now) is None
    assert s.ap.set_mode(FlightMode.TAKEOFF, s.now) is None
    assert s.fly(15.0, lambda now: climb.append(float(s.x[VEL + 2])), until=lambda: s.ap.mode is FlightMode.LOITER)
    assert s.x[POS + 2] == pytest.approx(2.5, abs=0.1)
    assert 0.9 * speed_mps < max(climb) < 1.1 * speed_mps, max(climb)
    assert s.now > 2.5 / speed_mps  # most of the climb at the cap


def test_offboard_velocity_setpoints_are_flown() -> None:
    s = Sim()
    s.take_off()
    want = (1.0, -0.5, 0.3)  # ENU m/s
    target = PositionTarget(pos_enu_m=NAN3, vel_enu_mps=want)
    stream = lambda now: s.ap.command_position(target, now)  # noqa: E731
    stream(s.now)
    assert s.ap.set_mode(FlightMode.OFFBOARD, s.now) is None
    s.fly(4.0, stream)
    assert s.ap.mode is FlightMode.OFFBOARD
    assert s.x[VEL:VEL + 3] == pytest.approx(want, abs=0.1)


def test_offboard_position_setpoint_and_yaw_are_flown() -> None:
    s = Sim()
    s.take_off()
    target = PositionTarget(pos_enu_m=(3.0, 2.0, 4.0), yaw_enu_rad=1.0)
    stream = lambda now: s.ap.command_position(target, now)  # noqa: E731
    stream(s.now)
    assert s.ap.set_mode(FlightMode.OFFBOARD, s.now) is None
    s.fly(10.0, stream)
    assert s.x[POS:POS + 3] == pytest.approx((3.0, 2.0, 4.0), abs=0.1)
    assert s.x[EUL + 2] == pytest.approx(1.0, abs=0.05)


def test_offboard_entry_needs_streaming_and_loss_holds_in_loiter() -> None:
    s = Sim()
    s.take_off()
    assert s.ap.set_mode(FlightMode.OFFBOARD, s.now) == "no offboard setpoints streaming"
    target = PositionTarget(pos_enu_m=NAN3, vel_enu_mps=(1.0, 0.0, 0.0))
    s.ap.command_position(target, s.now)
    assert s.ap.set_mode(FlightMode.OFFBOARD, s.now) is None
    s.fly(2.0, lambda now: s.ap.command_position(target, now))
    s.ap.events.clear()
    lost_at = s.now
    assert s.fly(3.0, until=lambda: s.ap.mode is FlightMode.LOITER)
    # COM_OF_LOSS_T (1 s) after the last setpoint: LOITER where it is, still armed, no failsafe.
    assert s.now - lost_at == pytest.approx(s.ap.nav.p.offboard_loss_s, abs=2 * DT)
    assert any("offboard setpoints lost" in text for _, text in s.ap.events)
    assert s.ap.armed and s.ap.status is VehicleStatus.ACTIVE
    s.fly(4.0)
    hold = s.ap.nav.hold
    assert hold is not None and s.x[POS:POS + 3] == pytest.approx(hold.pos_enu_m, abs=0.15)
    assert np.linalg.norm(s.x[VEL:VEL + 3]) < 0.1


def test_rtl_climbs_flies_home_lands_and_disarms() -> None:
    s = Sim()
    s.take_off()
    s.ap.nav.goto((6.0, 3.0, 3.0), None, s.x)
    assert s.fly(15.0, until=lambda: math.dist(s.x[POS:POS + 3], (6.0, 3.0, 3.0)) < 0.15)
    assert s.ap.set_mode(FlightMode.RTL, s.now) is None
    top = [0.0]

    def watch(now: float) -> None:
        top[0] = max(top[0], float(s.x[POS + 2]))

    assert s.fly(60.0, watch, until=lambda: not s.ap.armed)
    assert top[0] >= s.ap.nav.p.rtl_return_alt_m - 0.3  # RTL_RETURN_ALT over home, before flying home
    assert math.hypot(s.x[POS], s.x[POS + 1]) < 0.3 and s.x[POS + 2] < 0.05
    assert any("disarmed: landed" in text for _, text in s.ap.events)


def test_home_is_set_from_the_start_and_again_at_arming() -> None:
    s = Sim(VehicleConfig(initial=InitialState((1.0, 2.0, 0.0))))
    assert s.ap.nav.home_enu_m == pytest.approx((1.0, 2.0, 0.0))
    s.ap.set_param("SIM_INIT_N", 5.0)  # moved while disarmed: home follows
    assert s.ap.nav.home_enu_m == pytest.approx((1.0, 5.0, 0.0))
    s.plant.state[0, POS:POS + 2] = (7.0, 8.0)
    s.ap.arm(s.now)
    assert s.ap.nav.home_enu_m == pytest.approx((7.0, 8.0, 0.0))


# --- the link's services ------------------------------------------------------------------------------


class Face:
    """What `Orders` needs of a link, recording what it sends."""

    def __init__(self, ap: Autopilot) -> None:
        self.ap, self.sysid, self.stats, self.gps = ap, 1, LinkStats(), GpsConfig()
        self.streams = services.Streams(services.stream_defaults(False), 0.0)
        self.housekeeping_s = 1.0
        self.sent: list[Message] = []
        self.texts: list[str] = []

    def send(self, msgs: list[Message]) -> None:
        self.sent += [m for m in msgs if m is not None]

    def statustext(self, severity: int, text: str) -> None:
        self.texts.append(text)

    def report(self, kind: str, severity: int, text: str, now: float) -> None:
        self.texts.append(text)

    def reset(self, seed: int | None) -> None:
        pass


def _received(msg: Message) -> Message:
    """`msg` as a receiver decodes it (source system 255, component 190)."""
    mav = mavlink.MAVLink(None, 255, 190)
    return mav.decode(bytearray(msg.pack(mav)))


def _command(orders: Orders, face: Face, cmd: int, *params: float, now: float = 0.0) -> int:
    p = [*params, *[0.0] * (7 - len(params))]
    face.sent.clear()
    orders.command(_received(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p)), now)
    acks = [m for m in face.sent if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].command == cmd and acks[0].target_system == 255
    return int(acks[0].result)


def _count_due(streams: services.Streams, msgid: int, start: float, seconds: float) -> int:
    return sum(msgid in streams.due(start + k * 0.001) for k in range(round(seconds / 0.001)))


def test_set_message_interval_per_message() -> None:
    s = Sim()
    face = Face(s.ap)
    orders = Orders(face)
    gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    smi, gmi = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL
    assert _command(orders, face, smi, gpi, 50_000, now=10.0) == mavlink.MAV_RESULT_ACCEPTED
    assert _count_due(face.streams, gpi, 10.0, 1.0) == 20
    assert _command(orders, face, gmi, gpi) == mavlink.MAV_RESULT_ACCEPTED
    assert [m.interval_us for m in face.sent if m.get_type() == "MESSAGE_INTERVAL"] == [50_000]
    assert _command(orders, face, smi, gpi, -1, now=11.0) == mavlink.MAV_RESULT_ACCEPTED  # stop it
    assert _count_due(face.streams, gpi, 11.0, 1.0) == 0
    assert _command(orders, face, smi, gpi, 0, now=12.0) == mavlink.MAV_RESULT_ACCEPTED  # its default: 5 Hz
    assert _count_due(face.streams, gpi, 12.0, 1.0) == 5
    # The telemetry frame's messages keep the telemetry period; an unknown message is unsupported.
    assert _command(orders, face, smi, mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000) == mavlink.MAV_RESULT_DENIED
    assert _command(orders, face, smi, 60_000, 100_000) == mavlink.MAV_RESULT_UNSUPPORTED
    assert _command(orders, face, smi, gpi, math.nan) == mavlink.MAV_RESULT_DENIED
    # A housekeeping message set by a client is sent from the streams, no longer by housekeeping.
    hb = mavlink.MAVLINK_MSG_ID_HEARTBEAT
    assert _command(orders, face, smi, hb, 200_000, now=20.0) == mavlink.MAV_RESULT_ACCEPTED
    assert hb in face.streams.taken_over and _count_due(face.streams, hb, 20.0, 1.0) == 5
    assert _command(orders, face, gmi, hb) == mavlink.MAV_RESULT_ACCEPTED
    assert [m.interval_us for m in face.sent if m.get_type() == "MESSAGE_INTERVAL"] == [200_000]
    assert _command(orders, face, smi, hb, 0, now=21.0) == mavlink.MAV_RESULT_ACCEPTED
    assert hb not in face.streams.taken_over


def test_timesync_request_answered_and_answers_ignored() -> None:
    reply = services.timesync_reply(_received(mavlink.MAVLink_timesync_message(0, 123_456_789)))
    assert reply is not None and reply.ts1 == 123_456_789 and reply.tc1 > 0
    assert services.timesync_reply(_received(mavlink.MAVLink_timesync_message(5, 123))) is None
    ping = services.ping_reply(_received(mavlink.MAVLink_ping_message(42, 7, 0, 0)))
    assert ping is not None
    assert (ping.time_usec, ping.seq, ping.target_system, ping.target_component) == (42, 7, 255, 190)


def test_failsafe_disarm_sends_a_heartbeat_at_once() -> None:
    cfg = VehicleConfig(host="127.0.0.1", port=0, params=VehicleParams())
    plant = Plant([cfg.params], [InitialState((0.0, 0.0, 1.0))], physics_dt_s=0.001)
    ap = Autopilot(plant, 0, cfg, Env(), DT)
    ep = VehicleEndpoint(cfg, ap, lockstep=False, on_reset=lambda seed: None)
    sent: list[Message] = []
    ep.link.send = lambda msgs: sent.extend(msgs)  # type: ignore[method-assign]
    try:
        ap.arm(0.0)
        ep.flush_events(0.0)
        assert [m for m in sent if m.get_type() == "HEARTBEAT"][-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        ap.command_wrench(plant.params[0].hover_thrust_n, np.zeros(3), 0.0)  # wrench level: FS_TIMEOUT rules
        now = 0.0
        for _ in range(round(20.0 / DT)):  # silence: failsafe, landing, disarm
            ap.control(now, realtime=True)
            plant.step(4)
            ap.after_step()
            now += DT
            if not ap.armed:
                break
        assert not ap.armed and ap.arming_changed
        sent.clear()
        ep.flush_events(now)
        beats = [m for m in sent if m.get_type() == "HEARTBEAT"]
        assert len(beats) == 1 and not beats[0].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert beats[0].system_status == mavlink.MAV_STATE_STANDBY and not ap.arming_changed
        assert any(b"failsafe" in m.text.encode() if isinstance(m.text, str) else b"failsafe" in m.text
                   for m in sent if m.get_type() == "STATUSTEXT")
    finally:
        ep.close()


def test_stabilized_flies_sticks_as_attitude() -> None:
    s = Sim()
    s.take_off()
    hover = s.ap.nav.p.hover_thrust_norm
    assert s.ap.set_mode(FlightMode.STABILIZED, s.now) == "no manual control (MANUAL_CONTROL)"
    s.ap.nav.sticks = Sticks(0.0, 0.0, hover, 0.0)
    assert s.ap.set_mode(FlightMode.STABILIZED, s.now) is None
    s.fly(1.0)
    assert abs(s.x[VEL + 2]) < 0.2 and abs(s.x[EUL]) < 0.01 and abs(s.x[EUL + 1]) < 0.01
    # Roll right (y +): the vehicle banks right (FLU roll +) and accelerates to its right (ENU -y at yaw 0).
    yaw0 = float(s.x[EUL + 2])
    s.ap.nav.sticks = Sticks(0.0, 0.5, hover, 0.0)
    s.fly(1.0)
    tilt = s.ap.max_tilt_rad * 0.5
    assert s.x[EUL] == pytest.approx(tilt, abs=0.03) and s.x[EUL + 1] == pytest.approx(0.0, abs=0.03)
    right = np.array([math.sin(yaw0), -math.cos(yaw0)])
    assert float(right @ s.x[VEL:VEL + 2]) > 1.0
    # Pitch forward (x +): nose down (FLU pitch +); yaw right (r +): yaw rate negative in ENU.
    s.ap.nav.sticks = Sticks(0.5, 0.0, hover, 0.5)
    s.fly(1.0)
    assert s.x[EUL + 1] == pytest.approx(tilt, abs=0.05)
    yaw1 = float(s.x[EUL + 2])
    s.fly(1.0)
    turned = math.remainder(float(s.x[EUL + 2]) - yaw1, math.tau)
    assert turned == pytest.approx(-0.5 * s.ap.gains.max_rate[2], abs=0.05)
    assert s.x[OMG + 2] < 0
    # Thrust stick down: it descends; on the ground with the stick down, the rotors stop.
    s.ap.nav.sticks = Sticks(0.0, 0.0, 0.3 * hover, 0.0)
    assert s.fly(20.0, until=lambda: not s.ap.airborne)
    s.fly(0.5)
    assert not s.plant.rotor_cmd[0].any() or s.plant.rotor_cmd[0].max() < 1e-9


def test_no_false_fence_breach_and_takeoff_height_over_home() -> None:
    from sitl_plant.wire import status

    s = Sim()
    face = Face(s.ap)
    m = status.sys_status(s.ap, face.stats, 0)
    fence = mavlink.MAV_SYS_STATUS_GEOFENCE
    # No fence: neither present nor enabled, and never breached (MAVProxy reads a clear bit as a breach).
    assert not m.onboard_control_sensors_present & fence and m.onboard_control_sensors_health & fence
    # NAV_TAKEOFF with an altitude below home (MAVProxy's `takeoff 2.5`): 2.5 m over home.
    orders = Orders(face)
    s.ap.arm(0.0)
    nan = math.nan
    assert _command(orders, face, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, 2.5) == \
        mavlink.MAV_RESULT_ACCEPTED
    assert s.ap.mode is FlightMode.TAKEOFF and s.ap.nav.takeoff_z_m == pytest.approx(2.5)
    amsl = s.ap.nav.origin.alt_amsl_m + 4.0  # an AMSL altitude above home is PX4's reading
    assert _command(orders, face, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, amsl) == \
        mavlink.MAV_RESULT_ACCEPTED
    assert s.ap.nav.takeoff_z_m == pytest.approx(4.0, abs=1e-3)


def test_battery_current_of_an_over_driven_vehicle_is_held_at_the_fields_largest_value() -> None:
    """A heavy vehicle at full rotor speed draws (1 A/N) more than int16 centiamps carry: SYS_STATUS
    and BATTERY_STATUS both say 327.67 A and are sent (found by the fuzz test: a refused send)."""
    from sitl_plant.wire import status

    heavy = VehicleParams(mass_kg=60.0, rotor_speed_max=3000.0)
    plant = Plant([heavy], [InitialState((0.0, 0.0, 5.0))])
    ap = Autopilot(plant, 0, VehicleConfig(sysid=1), Env(), DT)
    plant.rotor_cmd[0, :] = heavy.rotor_speed_max
    assert status.Battery.current_a(ap) > 400.0
    mav = mavlink.MAVLink(None, srcSystem=1)
    for msg in (status.battery_status(ap), status.sys_status(ap, LinkStats(), 0)):
        msg.pack(mav)  # raises if a field is out of its range
    assert status.battery_status(ap).current_battery == 32767
