"""PX4's flight-mode encoding in HEARTBEAT.custom_mode and MAV_CMD_DO_SET_MODE: the convention every
stock client decodes, in one place for the vehicle (`sitl_plant.autopilot.modes`) and the ground.

custom_mode = main << 16 | sub << 24 (PX4's `px4_custom_mode`); DO_SET_MODE carries
(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub) as param1..3.
"""

from __future__ import annotations

# PX4 main modes (px4_custom_mode.h).
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
# PX4 AUTO sub modes.
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

NAMES: dict[tuple[int, int], str] = {
    (MAIN_MANUAL, 0): "MANUAL", (MAIN_ALTCTL, 0): "ALTCTL", (MAIN_POSCTL, 0): "POSCTL", (MAIN_ACRO, 0): "ACRO",
    (MAIN_OFFBOARD, 0): "OFFBOARD", (MAIN_STABILIZED, 0): "STABILIZED", (MAIN_AUTO, SUB_READY): "READY",
    (MAIN_AUTO, SUB_TAKEOFF): "TAKEOFF", (MAIN_AUTO, SUB_LOITER): "LOITER", (MAIN_AUTO, SUB_MISSION): "MISSION",
    (MAIN_AUTO, SUB_RTL): "RTL", (MAIN_AUTO, SUB_LAND): "LAND"}
"""The names pymavlink, MAVProxy and MAVSDK give PX4's modes."""


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode word."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def encode_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def mode_name(custom_mode: int) -> str:
    """PX4's name of a custom_mode word ("mode 9.0" for one without a name)."""
    main, sub = decode_custom_mode(custom_mode)
    return NAMES.get((main, sub if main == MAIN_AUTO else 0), f"mode {main}.{sub}")
