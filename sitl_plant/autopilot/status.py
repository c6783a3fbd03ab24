"""The on-board state machine's vocabulary: vehicle states, command results, control sources, severities."""

from __future__ import annotations

from enum import Enum
from typing import Protocol

STATE_LIMIT = 1e12
"""Beyond this magnitude (m, m/s, rad, rad/s, rotor units) a state component has diverged."""


# STATUSTEXT severities (MAV_SEVERITY values, the same as syslog's).
SEV_EMERGENCY, SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 0, 2, 4, 5, 6


class VehicleStatus(Enum):
    STANDBY = "standby"
    ACTIVE = "active"
    CRITICAL = "critical"
    EMERGENCY = "emergency"


class CommandResult(Enum):
    ACCEPTED = "accepted"
    SATURATED = "saturated"
    """Accepted, but beyond the rotors' reach: applied as the mixer clamps it."""
    BAD_VALUE = "bad_value"
    REFUSED = "refused"


class ControlSource(Enum):
    WRENCH = "wrench"
    ATTITUDE = "attitude"
    POSITION = "position"
    """SET_POSITION_TARGET_* (position, velocity, acceleration, yaw), flown by the position controller."""


class Environment(Protocol):
    """What a vehicle shares with the others of its process: the wind source, the sensors and their seed."""

    @property
    def seed(self) -> int: ...

    def set_seed(self, seed: int) -> None: ...

    def wind_changed(self) -> None: ...

    def sensors_changed(self) -> None: ...
