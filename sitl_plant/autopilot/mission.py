"""A mission as the vehicle stores it: MISSION_ITEM_INT items, what it can fly of them, where they are."""

from __future__ import annotations

import math
from dataclasses import dataclass

from mavlink_dialect.frames import GeoOrigin, geodetic_to_ned, ned_to_enu

# MAV_CMD values (common.xml) of the items a mission may hold.
NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF, DO_CHANGE_SPEED = 16, 20, 21, 22, 178
SUPPORTED_COMMANDS = frozenset({NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF, DO_CHANGE_SPEED})
NAV_COMMANDS = frozenset({NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF})

# MAV_FRAME values: absolute (AMSL) and home-relative altitudes, float and int coordinates; MISSION.
FRAME_GLOBAL, FRAME_MISSION, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT = 0, 2, 3, 5, 6
ABSOLUTE_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_INT})
RELATIVE_FRAMES = frozenset({FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT})


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT, as received (so that a download gives back what was uploaded)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    """Latitude, degE7 (global frames)."""
    y: int
    """Longitude, degE7."""
    z: float
    """Altitude, m (AMSL or above home, by frame)."""
    mission_type: int = 0


def item_problem(item: MissionItem) -> str | None:
    """Why the vehicle cannot fly this item (None: it can)."""
    if item.command not in SUPPORTED_COMMANDS:
        return f"item {item.seq}: command {item.command} not supported"
    if item.command in NAV_COMMANDS and item.command != NAV_RETURN_TO_LAUNCH:
        if item.frame not in ABSOLUTE_FRAMES | RELATIVE_FRAMES:
            return f"item {item.seq}: frame {item.frame} not supported"
        if not (math.isfinite(item.z) and -90e7 <= item.x <= 90e7 and -180e7 <= item.y <= 180e7):
            return f"item {item.seq}: bad coordinates"
    return None


def item_pos_enu_m(item: MissionItem, origin: GeoOrigin, home_alt_amsl_m: float) -> tuple[float, float, float]:
    """Where a navigation item is, local ENU (m). Latitude and longitude 0 mean 'here' (NaN)."""
    alt = item.z + (home_alt_amsl_m if item.frame in RELATIVE_FRAMES else 0.0)
    ned = geodetic_to_ned(item.x * 1e-7, item.y * 1e-7, alt, origin)
    enu = ned_to_enu(ned)
    if item.x == 0 and item.y == 0:
        return math.nan, math.nan, float(enu[2])
    return float(enu[0]), float(enu[1]), float(enu[2])
