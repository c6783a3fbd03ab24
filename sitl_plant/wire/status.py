"""The status messages a vehicle sends: HEARTBEAT, SYS_STATUS, SKEIN_LINK_STATS, AUTOPILOT_VERSION, VFR_HUD,
EXTENDED_SYS_STATE, BATTERY_STATUS, SERVO_OUTPUT_RAW, GPS_RAW_INT, GLOBAL_POSITION_INT, HOME_POSITION,
GPS_GLOBAL_ORIGIN, MISSION_CURRENT.

Pure builders from the autopilot's state and the link's counters; the endpoint decides when to send.
"""

from __future__ import annotations

import math

from mavlink_dialect import mavlink
from mavlink_dialect.frames import enu_to_ned, euler_enu_to_ned, ned_to_geodetic
from sitl_plant.autopilot.modes import CODES, FlightMode, LandedState
from sitl_plant.autopilot.status import VehicleStatus
from sitl_plant.autopilot.vehicle import Autopilot
from sitl_plant.config import GpsConfig
from sitl_plant.physics.dynamics import EUL, POS, VEL
from sitl_plant.wire.reports import STATS_FIELDS, LinkStats
from sitl_plant.wire.values import I16_MAX, U16_MAX, U32_MAX, Message, clamp_f32

STATUS_OF = {VehicleStatus.STANDBY: mavlink.MAV_STATE_STANDBY, VehicleStatus.ACTIVE: mavlink.MAV_STATE_ACTIVE,
             VehicleStatus.CRITICAL: mavlink.MAV_STATE_CRITICAL,
             VehicleStatus.EMERGENCY: mavlink.MAV_STATE_EMERGENCY}
"""HEARTBEAT system_status of each vehicle state."""
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS
           | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
"""What the simulated vehicle has, all of it healthy while its state is sane (no fence, no RC: not
present, so no client warns of them)."""
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
NO_BREACH = mavlink.MAV_SYS_STATUS_GEOFENCE
"""No fence (not present, not enabled), so never breached: its health bit says so, as ArduPilot's does
(MAVProxy reads a clear geofence health bit as "fence breach")."""
MAX_AUTO_DOWN = 1


def heartbeat(ap: Autopilot) -> Message:
    code = CODES[ap.mode]
    base = code.flags
    if ap.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                             base, code.custom_mode, STATUS_OF[ap.status], 3)


def sys_status(ap: Autopilot, s: LinkStats, load_permille: int) -> Message:
    total = s.rx_frames + s.bad_frames
    drop = round(10000 * s.bad_frames / total) if total else 0
    sane = ap.status is not VehicleStatus.EMERGENCY
    # The pre-arm bit: present and enabled, healthy when arming would be accepted now.
    health = (SENSORS if sane else 0) | (PREARM if sane and not ap.armed else 0) | NO_BREACH
    return mavlink.MAVLink_sys_status_message(
        SENSORS | PREARM, SENSORS | PREARM, health,
        min(load_permille, 1000), round(BATTERY.voltage_v * 1000), BATTERY.current_ca(ap),
        BATTERY.remaining_pct, drop, min(s.bad_frames, U16_MAX), min(s.wrong_target, U16_MAX),
        min(s.bad_values, U16_MAX), min(s.refused_commands, U16_MAX), min(s.saturated_commands, U16_MAX), 0, 0, 0)


def link_stats(ap: Autopilot, s: LinkStats) -> Message:
    t_us = round(ap.plant.steps * ap.plant.physics_dt_s * 1e6)
    return mavlink.MAVLink_skein_link_stats_message(t_us, *(getattr(s, name) & U32_MAX for name in STATS_FIELDS))


CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
"""What the vehicle truly implements: no FTP, no terrain, no parameter union or extended parameters."""
FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255
"""Reported as PX4 1.14.0 release (the PX4 behaviour this vehicle follows; clients gate features on it)."""


def autopilot_version(sysid: int) -> Message:
    return mavlink.MAVLink_autopilot_version_message(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                                                     [0] * 8, 0x5348, 0x4B4E, 0x534B45494E000000 + sysid,
                                                     [0] * 18)


class Battery:
    """A simple battery: 4S, 5 Ah, full; current in proportion to the applied thrust (1 A/N), for
    honest SYS_STATUS and BATTERY_STATUS values (no discharge is modelled: the voltage stays)."""

    cells = 4
    voltage_v = 16.2
    remaining_pct = 100

    @staticmethod
    def current_a(ap: Autopilot) -> float:
        thrust, _ = ap.plant.applied(ap.i)
        return max(float(thrust), 0.0) * 1.0 + 0.3

    @classmethod
    def current_ca(cls, ap: Autopilot) -> int:
        """The current in the wire's unit (cA, int16): held at its largest value, 327.67 A, which a
        heavy or over-driven vehicle's thrust can pass."""
        return min(round(cls.current_a(ap) * 100), I16_MAX)


BATTERY = Battery()


def battery_status(ap: Autopilot) -> Message:
    cell_mv = round(BATTERY.voltage_v * 1000 / BATTERY.cells)
    return mavlink.MAVLink_battery_status_message(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
        [cell_mv] * BATTERY.cells + [U16_MAX] * 6, BATTERY.current_ca(ap), -1, -1,
        BATTERY.remaining_pct, 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK)


def extended_sys_state(ap: Autopilot) -> Message:
    x = ap.plant.state[ap.i]
    if not ap.airborne:
        landed = LandedState.ON_GROUND
    elif ap.mode in (FlightMode.LAND,) or (ap.mode is FlightMode.RTL and x[VEL + 2] < -0.2):
        landed = LandedState.LANDING
    elif ap.mode is FlightMode.TAKEOFF:
        landed = LandedState.TAKEOFF
    else:
        landed = LandedState.IN_AIR
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_MC, landed.value)


def servo_output_raw(ap: Autopilot) -> Message:
    """The four motor outputs as PWM, 1000 (stopped) to 2000 (full), linear in thrust."""
    w = ap.plant.rotor_cmd[ap.i]
    w_max = ap.params.rotor_speed_max
    pwm = [1000 + round(1000 * min(max(float(v) / w_max, 0.0), 1.0) ** 2) for v in w]
    t_us = round(ap.plant.steps * ap.plant.physics_dt_s * 1e6)
    return mavlink.MAVLink_servo_output_raw_message(t_us & U32_MAX, 0, *pwm, 0, 0, 0, 0)


def _global(ap: Autopilot) -> tuple[int, int, float, float]:
    x = ap.plant.state[ap.i]
    lat, lon, alt = ned_to_geodetic(enu_to_ned(x[POS:POS + 3]), ap.nav.origin)
    return round(lat * 1e7), round(lon * 1e7), alt, float(x[POS + 2])


def time_boot_ms(ap: Autopilot) -> int:
    return round(ap.plant.steps * ap.plant.physics_dt_s * 1000) & U32_MAX


def global_position_int(ap: Autopilot) -> Message:
    x = ap.plant.state[ap.i]
    lat, lon, alt, z = _global(ap)
    home_z = ap.nav.home_enu_m[2] if ap.nav.home_enu_m is not None else 0.0
    v_ned = enu_to_ned(x[VEL:VEL + 3])
    hdg = round(math.degrees(float(euler_enu_to_ned(x[EUL:EUL + 3])[2])) * 100) % 36000
    return mavlink.MAVLink_global_position_int_message(
        time_boot_ms(ap), lat, lon, round(alt * 1000), round((z - home_z) * 1000),
        *(min(max(round(v * 100), -32767), 32767) for v in v_ned), hdg)


def gps_raw_int(ap: Autopilot, gps: GpsConfig) -> Message:
    x = ap.plant.state[ap.i]
    lat, lon, alt, _ = _global(ap)
    speed = math.hypot(x[VEL], x[VEL + 1])
    cog = round(math.degrees(math.atan2(x[VEL], x[VEL + 1])) * 100) % 36000 if speed > 0.2 else U16_MAX
    return mavlink.MAVLink_gps_raw_int_message(
        round(ap.plant.steps * ap.plant.physics_dt_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, lat, lon,
        round(alt * 1000), round(gps.hdop * 100), round(gps.vdop * 100), min(round(speed * 100), U16_MAX - 1),
        cog, gps.satellites, round(alt * 1000), round(gps.h_acc_m * 1000), round(gps.v_acc_m * 1000),
        round(gps.vel_acc_mps * 1000), 0, 0)


def home_position(ap: Autopilot) -> Message | None:
    home = ap.nav.home_enu_m
    if home is None:
        return None
    ned = enu_to_ned(home)
    lat, lon, alt = ned_to_geodetic(ned, ap.nav.origin)
    return mavlink.MAVLink_home_position_message(round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                                 *(float(v) for v in ned), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                 round(ap.plant.steps * ap.plant.physics_dt_s * 1e6))


def gps_global_origin(ap: Autopilot) -> Message:
    o = ap.nav.origin
    return mavlink.MAVLink_gps_global_origin_message(round(o.lat_deg * 1e7), round(o.lon_deg * 1e7),
                                                     round(o.alt_amsl_m * 1000),
                                                     round(ap.plant.steps * ap.plant.physics_dt_s * 1e6))


def mission_current(ap: Autopilot) -> Message:
    nav = ap.nav
    n = len(nav.mission)
    if not n:
        state = mavlink.MISSION_STATE_NO_MISSION
    elif nav.current >= n:
        state = mavlink.MISSION_STATE_COMPLETE
    elif ap.mode is FlightMode.MISSION:
        state = mavlink.MISSION_STATE_ACTIVE
    else:
        state = mavlink.MISSION_STATE_NOT_STARTED if nav.current == 0 else mavlink.MISSION_STATE_PAUSED
    return mavlink.MAVLink_mission_current_message(min(nav.current, max(n - 1, 0)), n, state, 0)


def vfr_hud(ap: Autopilot) -> Message:
    x = ap.plant.state[ap.i]
    heading = round(math.degrees(float(euler_enu_to_ned(x[EUL:EUL + 3])[2]))) % 360
    thrust, _ = ap.plant.applied(ap.i)
    throttle = min(max(round(100.0 * thrust / ap.params.thrust_max_n), 0), 100)
    # alt: above mean sea level, as clients read it (pymavlink's location()).
    return mavlink.MAVLink_vfr_hud_message(0.0, clamp_f32(math.hypot(x[VEL], x[VEL + 1])), heading,
                                           throttle, clamp_f32(x[POS + 2] + ap.nav.origin.alt_amsl_m),
                                           clamp_f32(x[VEL + 2]))
