"""The status messages a vehicle sends: HEARTBEAT, SYS_STATUS, SKEIN_LINK_STATS, AUTOPILOT_VERSION, VFR_HUD.

Pure builders from the autopilot's state and the link's counters; the endpoint decides when to send.
"""

from __future__ import annotations

import math

from mavlink_dialect import mavlink
from mavlink_dialect.frames import euler_enu_to_ned
from sitl_plant.autopilot.status import VehicleStatus
from sitl_plant.autopilot.vehicle import Autopilot
from sitl_plant.physics.dynamics import EUL, POS, VEL
from sitl_plant.wire.reports import STATS_FIELDS, LinkStats
from sitl_plant.wire.values import U16_MAX, U32_MAX, Message, clamp_f32

STATUS_OF = {VehicleStatus.STANDBY: mavlink.MAV_STATE_STANDBY, VehicleStatus.ACTIVE: mavlink.MAV_STATE_ACTIVE,
             VehicleStatus.CRITICAL: mavlink.MAV_STATE_CRITICAL,
             VehicleStatus.EMERGENCY: mavlink.MAV_STATE_EMERGENCY}
"""HEARTBEAT system_status of each vehicle state."""
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


def heartbeat(ap: Autopilot) -> Message:
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if ap.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                                             base, 0, STATUS_OF[ap.status], 3)


def sys_status(ap: Autopilot, s: LinkStats, load_permille: int) -> Message:
    total = s.rx_frames + s.bad_frames
    drop = round(10000 * s.bad_frames / total) if total else 0
    return mavlink.MAVLink_sys_status_message(
        SENSORS, SENSORS, SENSORS if ap.status is not VehicleStatus.EMERGENCY else 0,
        min(load_permille, 1000), U16_MAX, -1, -1, drop, min(s.bad_frames, U16_MAX), min(s.wrong_target, U16_MAX),
        min(s.bad_values, U16_MAX), min(s.refused_commands, U16_MAX), min(s.saturated_commands, U16_MAX), 0, 0, 0)


def link_stats(ap: Autopilot, s: LinkStats) -> Message:
    t_us = round(ap.plant.steps * ap.plant.physics_dt_s * 1e6)
    return mavlink.MAVLink_skein_link_stats_message(t_us, *(getattr(s, name) & U32_MAX for name in STATS_FIELDS))


def autopilot_version(sysid: int) -> Message:
    caps = mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    return mavlink.MAVLink_autopilot_version_message(caps, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                     sysid, [0] * 18)


def vfr_hud(ap: Autopilot) -> Message:
    x = ap.plant.state[ap.i]
    heading = round(math.degrees(float(euler_enu_to_ned(x[EUL:EUL + 3])[2]))) % 360
    thrust, _ = ap.plant.applied(ap.i)
    throttle = min(max(round(100.0 * thrust / ap.params.thrust_max_n), 0), 100)
    return mavlink.MAVLink_vfr_hud_message(0.0, clamp_f32(math.hypot(x[VEL], x[VEL + 1])), heading,
                                           throttle, clamp_f32(x[POS + 2]), clamp_f32(x[VEL + 2]))
