"""What the ground sends a vehicle that closes its own inner loop (issue 14): the paper's outer loops'
thrust and attitude reference, as an attitude or a body-rate target, instead of the wrench.

    wrench    THRUST_TORQUE_TARGET: the whole cascade runs on the ground (Skein's own message)
    attitude  SET_ATTITUDE_TARGET, attitude and thrust: position, velocity and the thrust/attitude
              reference (Eq. 33-34, 54) on the ground; the vehicle's attitude and rate loops fly it
    rates     SET_ATTITUDE_TARGET, body rates and thrust: the paper's attitude loop (sine errors, PI)
              on the ground too; the vehicle's rate loop flies it

The targets here are in the project's frames (ENU/FLU, thrust in N); the wire's quaternion, FRD rates
and normalised thrust are `mavlink_dialect.frames`'. Only the backstepping law writes the yaw and rate
references an attitude or rate command needs (`outputs.O_PSI_D`, `O_RATE_D`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs_formation.control.outputs import O_PSI_D, O_RATE_D, O_SIN_D, O_THRUST

WRENCH, ATTITUDE, RATES = "wrench", "attitude", "rates"
COMMANDS = (WRENCH, ATTITUDE, RATES)


@dataclass(frozen=True)
class AttitudeTargets:
    """One control period's targets for N vehicles."""

    euler_enu: np.ndarray | None
    """(N, 3) desired ZYX roll, pitch, yaw (rad, ENU/FLU); None for a rate command."""
    rates_flu: np.ndarray
    """(N, 3) desired body rates (rad/s, FLU); zeros, and ignored by the vehicle, for an attitude command."""
    thrust_n: np.ndarray
    """(N,) collective thrust (N)."""


def body_rates_flu(euler: np.ndarray, euler_rates: np.ndarray) -> np.ndarray:
    """W(eta)^-1 deta/dt (Eq. 2 inverted): body rates FLU of Euler-angle rates, rows of vehicles."""
    sf, cf = np.sin(euler[:, 0]), np.cos(euler[:, 0])
    st, ct = np.sin(euler[:, 1]), np.cos(euler[:, 1])
    d = euler_rates
    return np.stack([d[:, 0] - st * d[:, 2], cf * d[:, 1] + sf * ct * d[:, 2], -sf * d[:, 1] + cf * ct * d[:, 2]],
                    axis=1)


def attitude_targets(out: np.ndarray, meas: np.ndarray, command: str) -> AttitudeTargets:
    """The attitude (or rate) command of the controller's output rows `out` for the measured states
    `meas` (rows of 12: pos_enu, vel_enu, euler, omega_flu). The attitude is asin of the references
    sin(phi_d), sin(theta_d) (the tilt limit keeps them inside 35 deg) with the followed yaw psi_d;
    the thrust is the allocated U1, the one the wrench would carry."""
    thrust = out[:, O_THRUST].copy()
    if command == RATES:
        return AttitudeTargets(None, body_rates_flu(meas[:, 6:9], out[:, O_RATE_D:O_RATE_D + 3]), thrust)
    if command != ATTITUDE:
        raise ValueError(f"not an attitude-level command: {command!r}")
    euler = np.empty((out.shape[0], 3))
    euler[:, 0:2] = np.arcsin(np.clip(out[:, O_SIN_D:O_SIN_D + 2], -1.0, 1.0))
    euler[:, 2] = out[:, O_PSI_D]
    return AttitudeTargets(euler, np.zeros((out.shape[0], 3)), thrust)
