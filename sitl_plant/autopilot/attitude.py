"""The on-board attitude controller: geometric attitude error -> body rates -> torque (FLU)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mavlink_dialect.compiled import kernel
from mavlink_dialect.frames import rotation_zyx
from sitl_plant.physics.dynamics import EUL, OMG
from sitl_plant.physics.params import P_IXX, P_IYY, P_IZZ, VehicleParams
from sitl_plant.physics.rotors import allocate


@dataclass(frozen=True)
class AttitudeGains:
    """Onboard attitude controller (geometric attitude error -> body rates -> angular acceleration)."""

    k_att: tuple[float, float, float] = (6.0, 6.0, 3.0)
    """1/s: desired body rate per rad of attitude error."""
    k_rate: tuple[float, float, float] = (20.0, 20.0, 8.0)
    """1/s: desired angular acceleration per rad/s of rate error."""
    max_rate: tuple[float, float, float] = (3.0, 3.0, 1.5)
    k_vz: float = 2.0
    """1/s: failsafe vertical-speed loop."""
    descent_mps: float = 0.5
    landed_s: float = 0.25
    """Failsafe: time at rest on the ground before disarming."""
    crash_speed_mps: float = 3.0
    airborne_m: float = 0.05
    """Height above which the vehicle counts as flying (hysteresis for the 'landed' event)."""


@dataclass(frozen=True)
class AttitudeSetpoint:
    """SET_ATTITUDE_TARGET in the project's frames: desired ZYX Euler angles ENU/FLU (or None: rates
    only), body-rate feed-forward FLU (rad/s, 0 on ignored axes), collective thrust (N)."""

    euler_enu: tuple[float, float, float] | None
    rates_flu: tuple[float, float, float]
    thrust_n: float


@kernel
def torque_kernel(omega: np.ndarray, r: np.ndarray, r_des: np.ndarray, use_att: bool, rates_ff_flu: np.ndarray,
                  inertia: np.ndarray, k_att: np.ndarray, k_rate: np.ndarray, max_rate: np.ndarray) -> np.ndarray:
    """The controller's law, compiled: body rates w_d = rates_ff - k_att e_R (e_R the geometric attitude
    error, vee of (R_d^T R - R^T R_d) / 2, when use_att), clipped to max_rate; torque
    I k_rate (w_d - omega) + omega x I omega."""
    w_d = rates_ff_flu.copy()
    if use_att:
        e = np.empty((3, 3))  # R_d^T R - R^T R_d: the skew matrix of twice the attitude error (body frame)
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for c in range(3):
                    acc += r_des[c, a] * r[c, b] - r[c, a] * r_des[c, b]
                e[a, b] = acc
        w_d[0] -= k_att[0] * 0.5 * e[2, 1]
        w_d[1] -= k_att[1] * 0.5 * e[0, 2]
        w_d[2] -= k_att[2] * 0.5 * e[1, 0]
    tau = np.empty(3)
    io = inertia * omega
    cross = np.array([omega[1] * io[2] - omega[2] * io[1], omega[2] * io[0] - omega[0] * io[2],
                      omega[0] * io[1] - omega[1] * io[0]])
    for a in range(3):
        w = min(max(w_d[a], -max_rate[a]), max_rate[a])
        tau[a] = inertia[a] * k_rate[a] * (w - omega[a]) + cross[a]
    return tau


def attitude_torque(state: np.ndarray, r_des: np.ndarray | None, rates_ff_flu: np.ndarray,
                    p: VehicleParams, g: AttitudeGains) -> np.ndarray:
    """Body torque (N.m, FLU) that steers the attitude to r_des (body-to-world ENU/FLU) or, with
    r_des None, the body rates to rates_ff_flu. Uses the vehicle's own inertia (it knows itself)."""
    x = np.asarray(state, dtype=np.float64)
    r = rotation_zyx(float(x[EUL]), float(x[EUL + 1]), float(x[EUL + 2]))
    return torque_kernel(np.ascontiguousarray(x[OMG:OMG + 3]), r, r if r_des is None else np.asarray(r_des, np.float64),
                         r_des is not None, np.asarray(rates_ff_flu, dtype=np.float64),
                         np.array([p.ixx_kgm2, p.iyy_kgm2, p.izz_kgm2]), np.asarray(g.k_att, np.float64),
                         np.asarray(g.k_rate, np.float64), np.asarray(g.max_rate, np.float64))


@kernel
def fleet_setpoint_wrenches(X: np.ndarray, euler_enu: np.ndarray, use_att: bool, rates_ff_flu: np.ndarray,
                            thrust_n: np.ndarray, P: np.ndarray, k_att: np.ndarray, k_rate: np.ndarray,
                            max_rate: np.ndarray) -> np.ndarray:
    """What every vehicle of a fleet applies for its attitude setpoint (row i: desired ZYX angles ENU/FLU,
    or with use_att False none, body-rate feed-forward FLU, thrust N) in one compiled call: the law of
    `attitude_torque` and the prioritised allocation of `Autopilot._fly`, per row of the packed
    parameters P. Returns (N, 4) wrenches. The SITL vehicle flies its setpoint through this (one row),
    and so does an in-process model of it (for a whole fleet)."""
    n = X.shape[0]
    out = np.empty((n, 4))
    for i in range(n):
        x = X[i]
        r = rotation_zyx(x[EUL], x[EUL + 1], x[EUL + 2])
        r_des = rotation_zyx(euler_enu[i, 0], euler_enu[i, 1], euler_enu[i, 2]) if use_att else r
        inertia = np.array([P[i, P_IXX], P[i, P_IYY], P[i, P_IZZ]])
        tau = torque_kernel(x[OMG:OMG + 3].copy(), r, r_des, use_att, rates_ff_flu[i].copy(), inertia, k_att, k_rate,
                            max_rate)
        t, tau_a, _ = allocate(thrust_n[i], tau, P[i])
        out[i, 0] = t
        out[i, 1:4] = tau_a
    return out


def gain_rows(g: AttitudeGains) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(k_att, k_rate, max_rate) as the arrays `fleet_setpoint_wrenches` takes."""
    return np.array(g.k_att, np.float64), np.array(g.k_rate, np.float64), np.array(g.max_rate, np.float64)


def setpoint_wrench(state: np.ndarray, sp: AttitudeSetpoint, p_row: np.ndarray,
                    gains: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[float, np.ndarray]:
    """(thrust N, torque N.m FLU) one vehicle applies for its setpoint: `fleet_setpoint_wrenches` of one row."""
    w = fleet_setpoint_wrenches(np.ascontiguousarray(state, dtype=np.float64)[None, :],
                                np.array([sp.euler_enu or (0.0, 0.0, 0.0)]), sp.euler_enu is not None,
                                np.array([sp.rates_flu]), np.array([sp.thrust_n]), p_row[None, :], *gains)
    return float(w[0, 0]), w[0, 1:4]
