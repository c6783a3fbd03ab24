"""The on-board attitude controller: geometric attitude error -> body rates -> torque (FLU)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mavlink_dialect.frames import rotation_body_to_world
from sitl_plant.physics.dynamics import EUL, OMG
from sitl_plant.physics.params import VehicleParams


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


def attitude_torque(state: np.ndarray, r_des: np.ndarray | None, rates_ff_flu: np.ndarray,
                    p: VehicleParams, g: AttitudeGains) -> np.ndarray:
    """Body torque (N.m, FLU) that steers the attitude to r_des (body-to-world ENU/FLU) or, with
    r_des None, the body rates to rates_ff_flu. Uses the vehicle's own inertia (it knows itself)."""
    omega = state[OMG:OMG + 3]
    w_d = np.asarray(rates_ff_flu, dtype=np.float64).copy()
    if r_des is not None:
        r = rotation_body_to_world(state[EUL], state[EUL + 1], state[EUL + 2])
        e = r_des.T @ r - r.T @ r_des  # skew matrix of twice the attitude error (body frame)
        w_d -= np.asarray(g.k_att) * 0.5 * np.array([e[2, 1], e[0, 2], e[1, 0]])
    w_d = np.clip(w_d, -np.asarray(g.max_rate), np.asarray(g.max_rate))
    inertia = np.array([p.ixx_kgm2, p.iyy_kgm2, p.izz_kgm2])
    return inertia * np.asarray(g.k_rate) * (w_d - omega) + np.cross(omega, inertia * omega)
