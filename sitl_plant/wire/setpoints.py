"""Standard setpoint messages read as the vehicle's targets: SET_POSITION_TARGET_LOCAL_NED and
SET_POSITION_TARGET_GLOBAL_INT (type mask honoured per axis), SET_ATTITUDE_TARGET, MANUAL_CONTROL
sticks."""

from __future__ import annotations

import math
from typing import Any

from mavlink_dialect import mavlink
from mavlink_dialect.frames import (
    GeoOrigin,
    body_rates_frd_to_flu,
    euler_ned_to_enu,
    geodetic_to_ned,
    ned_to_enu,
    normalised_to_thrust,
    quaternion_to_euler,
)
from sitl_plant.autopilot.attitude import AttitudeSetpoint
from sitl_plant.autopilot.navigator import Sticks
from sitl_plant.autopilot.position import PositionTarget
from sitl_plant.autopilot.vehicle import Autopilot
from sitl_plant.wire.values import Message

IGNORE_POS = (1, 2, 4)
IGNORE_VEL = (8, 16, 32)
IGNORE_ACC = (64, 128, 256)
FORCE_SET, IGNORE_YAW, IGNORE_YAW_RATE = 512, 1024, 2048
LOCAL_FRAMES = frozenset({mavlink.MAV_FRAME_LOCAL_NED})
GLOBAL_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                           mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT})


def _masked(vals: tuple[float, float, float], mask: int, bits: tuple[int, int, int]) -> tuple[float, float, float]:
    a, b, c = (math.nan if mask & bit else float(v) for v, bit in zip(vals, bits, strict=True))
    return a, b, c


def _yaw(m: Message, mask: int) -> tuple[float | None, float | None]:
    yaw = None if mask & IGNORE_YAW else float(euler_ned_to_enu([0.0, 0.0, float(m.yaw)])[2])
    rate = None if mask & IGNORE_YAW_RATE else -float(m.yaw_rate)  # NED yaw rate -> ENU
    return yaw, rate


def position_target(m: Message, origin: GeoOrigin, home_z_enu_m: float) -> PositionTarget | str:
    """The target a SET_POSITION_TARGET_* message asks for, in ENU, or why it cannot be flown."""
    mask = m.type_mask
    if mask & FORCE_SET:
        return "force setpoints not supported"
    vel = ned_to_enu(_masked((m.vx, m.vy, m.vz), mask, IGNORE_VEL))
    acc = ned_to_enu(_masked((m.afx, m.afy, m.afz), mask, IGNORE_ACC))
    if m.get_msgId() == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
        if m.coordinate_frame not in LOCAL_FRAMES:
            return f"frame {m.coordinate_frame} not supported (LOCAL_NED only)"
        pos = ned_to_enu(_masked((m.x, m.y, m.z), mask, IGNORE_POS))
    else:
        if m.coordinate_frame not in GLOBAL_FRAMES:
            return f"frame {m.coordinate_frame} not supported"
        lat, lon, alt = m.lat_int * 1e-7, m.lon_int * 1e-7, float(m.alt)
        if m.coordinate_frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            alt += origin.alt_amsl_m + home_z_enu_m
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
            return "bad coordinates"
        n, e, d = (float(v) for v in geodetic_to_ned(lat, lon, alt, origin))
        pos = ned_to_enu(_masked((n, e, d), mask, IGNORE_POS))
    yaw, rate = _yaw(m, mask)
    p3 = tuple(float(v) for v in pos)
    v3 = tuple(float(v) for v in vel)
    a3 = tuple(float(v) for v in acc)
    return PositionTarget(pos_enu_m=p3, vel_enu_mps=v3, acc_enu_mps2=a3,  # type: ignore[arg-type]
                          yaw_enu_rad=yaw, yaw_rate_radps=rate)


def sticks(m: Message) -> Sticks | None:
    """MANUAL_CONTROL normalised (x, y, r -1..1, z 0..1); an invalid axis (INT16_MAX) makes it None."""
    vals = (m.x, m.y, m.z, m.r)
    if any(v == 0x7FFF for v in vals):
        return None
    return Sticks(max(-1.0, min(1.0, m.x / 1000)), max(-1.0, min(1.0, m.y / 1000)),
                  max(0.0, min(1.0, m.z / 1000)), max(-1.0, min(1.0, m.r / 1000)))


def attitude_setpoint(m: Any, ap: Autopilot) -> AttitudeSetpoint | str:
    """The setpoint a SET_ATTITUDE_TARGET (a message, or a `FastCommand` of one) asks for, in ENU/FLU
    with thrust in N (normalised thrust as PX4 and ArduPilot read it), or why it cannot be flown.
    Ignored thrust keeps the held setpoint's."""
    mask = m.type_mask
    euler = None
    if not mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
        q = [float(v) for v in m.q]
        norm = math.sqrt(sum(v * v for v in q))
        if not math.isfinite(norm) or norm < 0.5:
            return "bad quaternion"
        e_ned = quaternion_to_euler([v / norm for v in q])
        euler = tuple(float(v) for v in euler_ned_to_enu(e_ned))
    rates = [0.0 if mask & bit else float(v) for bit, v in
             ((1, m.body_roll_rate), (2, m.body_pitch_rate), (4, m.body_yaw_rate))]
    rates_flu = tuple(float(v) for v in body_rates_frd_to_flu(rates))
    if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
        thrust_n = ap.setpoint.thrust_n if ap.setpoint else 0.0
    else:
        # As PX4 and ArduPilot read it: normalised thrust, MPC_THR_HOVER of it hovers.
        thrust_n = normalised_to_thrust(float(m.thrust), ap.nav.p.hover_thrust_norm, ap.params.hover_thrust_n,
                                        ap.params.thrust_max_n)
    return AttitudeSetpoint(euler, rates_flu, thrust_n)
