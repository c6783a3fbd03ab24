"""The flight modes, in PX4's custom_mode encoding (the convention every stock client decodes).

A HEARTBEAT's `custom_mode` is `main << 16 | sub << 24` (PX4's `px4_custom_mode`), with
`autopilot = MAV_AUTOPILOT_PX4`: MAVSDK decodes it fully (flight mode, offboard, mission, health),
pymavlink's `mode_string_v10` and MAVProxy's `mode` command know the same names, and so does
QGroundControl. Why PX4's and not ArduPilot's numbers: see docs/clients.md.

Skein's own THRUST_TORQUE_TARGET is offboard control at PX4's lowest offboard level (thrust and
torque): the vehicle is in OFFBOARD and its `ControlSource` is WRENCH.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from mavlink_dialect.px4_modes import (  # noqa: F401 (re-exported: the vehicle's names for them)
    MAIN_ACRO,
    MAIN_ALTCTL,
    MAIN_AUTO,
    MAIN_MANUAL,
    MAIN_OFFBOARD,
    MAIN_POSCTL,
    MAIN_STABILIZED,
    SUB_LAND,
    SUB_LOITER,
    SUB_MISSION,
    SUB_READY,
    SUB_RTL,
    SUB_TAKEOFF,
    decode_custom_mode,
    encode_custom_mode,
)

# MAV_MODE_FLAG bits (common.xml), as PX4 sets them per mode.
FLAG_CUSTOM, FLAG_AUTO, FLAG_GUIDED, FLAG_STABILIZE, FLAG_MANUAL, FLAG_ARMED = 1, 4, 8, 16, 64, 128


@dataclass(frozen=True)
class ModeCode:
    """A mode's PX4 encoding: main mode, sub mode (AUTO only), and the base_mode flags PX4 sends with it."""

    main: int
    sub: int
    flags: int

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(self.main, self.sub)


class FlightMode(Enum):
    """What the vehicle flies (the names are PX4's, as pymavlink and MAVProxy spell them)."""

    STABILIZED = "STABILIZED"
    """Attitude mode: MANUAL_CONTROL x/y as pitch/roll (a full stick tilts MPC_MAN_TILT_MAX, 35 deg),
    r as yaw rate, z as normalised thrust (MPC_THR_HOVER hovers); entered only once sticks arrived."""
    POSCTL = "POSCTL"
    """Position mode: MANUAL_CONTROL sticks as velocities; centred sticks (or none) hold the position."""
    OFFBOARD = "OFFBOARD"
    """External setpoints: SET_POSITION_TARGET_*, SET_ATTITUDE_TARGET, or Skein's THRUST_TORQUE_TARGET."""
    TAKEOFF = "TAKEOFF"
    """AUTO.TAKEOFF: climb to the takeoff altitude over the current point, then LOITER."""
    LOITER = "LOITER"
    """AUTO.LOITER (MAVSDK: HOLD): hold the position (reposition / go-to targets fly here)."""
    MISSION = "MISSION"
    """AUTO.MISSION: fly the uploaded mission."""
    RTL = "RTL"
    """AUTO.RTL: climb to RTL_RETURN_ALT, fly home, land."""
    LAND = "LAND"
    """AUTO.LAND: descend at MPC_LAND_SPEED over the current point, then disarm."""


_AUTO = FLAG_CUSTOM | FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE
_MANUAL = FLAG_CUSTOM | FLAG_STABILIZE | FLAG_MANUAL

CODES: dict[FlightMode, ModeCode] = {
    FlightMode.STABILIZED: ModeCode(MAIN_STABILIZED, 0, _MANUAL),
    FlightMode.POSCTL: ModeCode(MAIN_POSCTL, 0, _MANUAL),
    FlightMode.OFFBOARD: ModeCode(MAIN_OFFBOARD, 0, _AUTO),
    FlightMode.TAKEOFF: ModeCode(MAIN_AUTO, SUB_TAKEOFF, _AUTO),
    FlightMode.LOITER: ModeCode(MAIN_AUTO, SUB_LOITER, _AUTO),
    FlightMode.MISSION: ModeCode(MAIN_AUTO, SUB_MISSION, _AUTO),
    FlightMode.RTL: ModeCode(MAIN_AUTO, SUB_RTL, _AUTO),
    FlightMode.LAND: ModeCode(MAIN_AUTO, SUB_LAND, _AUTO),
}

KNOWN_UNSUPPORTED = {(MAIN_MANUAL, 0), (MAIN_ALTCTL, 0), (MAIN_ACRO, 0), (8, 0), (MAIN_AUTO, SUB_READY),
                     (MAIN_AUTO, 7), (MAIN_AUTO, 8), (MAIN_AUTO, 9)}
"""PX4 modes this vehicle does not fly (MANUAL, ALTCTL, ACRO, RATTITUDE, AUTO.READY/RTGS/FOLLOW/PRECLAND)."""

_BY_CODE = {(c.main, c.sub): m for m, c in CODES.items()}


def mode_of(main: int, sub: int) -> FlightMode | None:
    """The mode of a PX4 (main, sub) pair; a non-AUTO main mode ignores sub (as PX4 does)."""
    return _BY_CODE.get((main, sub if main == MAIN_AUTO else 0))


class LandedState(Enum):
    """MAV_LANDED_STATE (EXTENDED_SYS_STATE)."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4
