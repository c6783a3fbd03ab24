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

import math
from dataclasses import dataclass

import numpy as np

from gcs_formation.control.outputs import O_PSI_D, O_RATE_D, O_SIN_D, O_THRUST
from mavlink_dialect.compiled import kernel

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


@kernel
def body_rates_flu(euler: np.ndarray, euler_rates: np.ndarray) -> np.ndarray:
    """W(eta)^-1 deta/dt (Eq. 2 inverted): body rates FLU of Euler-angle rates, rows of vehicles."""
    out = np.empty((euler.shape[0], 3))
    for i in range(euler.shape[0]):
        sf, cf = math.sin(euler[i, 0]), math.cos(euler[i, 0])
        st, ct = math.sin(euler[i, 1]), math.cos(euler[i, 1])
        d = euler_rates[i]
        out[i, 0] = d[0] - st * d[2]
        out[i, 1] = cf * d[1] + sf * ct * d[2]
        out[i, 2] = -sf * d[1] + cf * ct * d[2]
    return out


@kernel
def target_rows(out: np.ndarray, meas: np.ndarray, rates: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(euler_enu (N, 3), rates_flu (N, 3), thrust_n (N,)) of the controller's rows: the attitude (zeros
    for a rate command) and the body rates (zeros for an attitude command), see `attitude_targets`."""
    n = out.shape[0]
    euler = np.zeros((n, 3))
    thrust = out[:, O_THRUST].copy()
    if rates:
        return euler, body_rates_flu(meas[:, 6:9], out[:, O_RATE_D:O_RATE_D + 3]), thrust
    for i in range(n):
        for a in range(2):
            euler[i, a] = math.asin(min(max(out[i, O_SIN_D + a], -1.0), 1.0))
        euler[i, 2] = out[i, O_PSI_D]
    return euler, np.zeros((n, 3)), thrust


def attitude_targets(out: np.ndarray, meas: np.ndarray, command: str) -> AttitudeTargets:
    """The attitude (or rate) command of the controller's output rows `out` for the measured states
    `meas` (rows of 12: pos_enu, vel_enu, euler, omega_flu). The attitude is asin of the references
    sin(phi_d), sin(theta_d) (the tilt limit keeps them inside 35 deg) with the followed yaw psi_d;
    the thrust is the allocated U1, the one the wrench would carry."""
    if command not in (ATTITUDE, RATES):
        raise ValueError(f"not an attitude-level command: {command!r}")
    euler, rates, thrust = target_rows(np.ascontiguousarray(out), np.ascontiguousarray(meas), command == RATES)
    return AttitudeTargets(None if command == RATES else euler, rates, thrust)
