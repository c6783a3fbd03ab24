"""The interfaces a new controller or estimator follows, each one small protocol (the wind source's is
`sitl_plant.physics.wind.WindSource`, the trajectory's `gcs_formation.scenario.trajectory.Trajectory`).

A controller is a system: measurements in, one output row per vehicle out (the `outputs.O_*` layout:
thrust and FLU torque first, then what the record keeps), explicit state, reset to its initial state.
A new one is a compiled fleet step registered in `registry.CONTROLLERS` and wrapped by
`FormationController`, which satisfies `Controller`; `tests/test_interfaces.py` holds every registered
controller and every implementation below to its protocol.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Controller(Protocol):
    """`update(t_s, meas (N, 12): pos_enu, vel_enu, euler, omega_flu per vehicle) -> (N, N_OUT)`."""

    leader: int
    """Row of the leader in meas and in the output."""
    estimation: bool
    """Whether the output's xi1/xi2 columns are a real estimate."""

    def update(self, t_s: float, meas: np.ndarray) -> np.ndarray: ...

    def reset(self) -> None: ...


@runtime_checkable
class DisturbanceEstimator(Protocol):
    """A bank of channels ds/dt = f_bar + delta: `update(s, f_bar) -> (xi1 ~ s, xi2 ~ delta)`.

    Implementations: `hosm.SuperTwistingEstimator` (the paper's), `eso.LinearESO`."""

    n: int
    h: float
    """The step (s) between updates."""

    def reset(self, s: np.ndarray) -> None:
        """Start from xi1 = s, xi2 = 0."""
        ...

    def update(self, s: np.ndarray, f_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...
