"""The board: what the per-period checks read of every vehicle of a plant, as fleet arrays, and the
`Autopilot` attributes mirrored into it. Imports only numpy and the physics' state layout."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sitl_plant.physics.dynamics import N_STATE


class Board:
    """What the per-period checks read of every vehicle of a plant, as fleet arrays (row = vehicle):
    `Fleet` checks them all in one compiled call, and only the vehicles it flags run Python. Written
    only through the `Autopilot` properties of the same names."""

    def __init__(self, n: int) -> None:
        self.armed = np.zeros(n, dtype=np.bool_)
        self.failsafe = np.zeros(n, dtype=np.bool_)
        self.attitude = np.zeros(n, dtype=np.bool_)
        """An onboard controller runs every control period (any mode but OFFBOARD at the wrench level)."""
        self.airborne = np.zeros(n, dtype=np.bool_)
        self.last_command_wall = np.full(n, -math.inf)
        self.command_timeout_s = np.zeros(n)
        """The command timeout in force (s): FS_TIMEOUT at the wrench level, COM_OF_LOSS_T for other
        offboard setpoints, infinite in the modes that fly themselves."""
        self.airborne_m = np.zeros(n)
        self.last_good = np.zeros((n, N_STATE))
        """The state after the last sane control period (restored when the state goes non-finite)."""
        self.sink_mps = np.zeros(n)
        """Descent speed (m/s) in the last control period that ended in the air: a touchdown's impact
        speed (the period that touches down settles the state at rest)."""
        self.f_max = np.zeros(n)
        """Rotor thrust limit, N (`VehicleParams.rotor_thrust_max_n`)."""


def mirrored(name: str) -> property:
    """An `Autopilot` attribute mirrored into its `Board` row (the owner has `board` and its row `i`):
    read from the object (cheap, per message), written to both."""
    attr = "_" + name

    def get(self: Any) -> bool:
        return getattr(self, attr)  # type: ignore[no-any-return]

    def set_(self: Any, value: bool) -> None:
        setattr(self, attr, value)
        getattr(self.board, name)[self.i] = value

    return property(get, set_)


def boarded(name: str) -> property:
    """An `Autopilot` attribute kept in its `Board` row alone (the owner has `board` and its row `i`):
    for what a whole batch writes at once (`Fleet.hold`), read as a float."""

    def get(self: Any) -> float:
        return float(getattr(self.board, name)[self.i])

    def set_(self: Any, value: float) -> None:
        getattr(self.board, name)[self.i] = value

    return property(get, set_)
