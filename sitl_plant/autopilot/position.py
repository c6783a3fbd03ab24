"""The on-board position and velocity controller: a position target -> collective thrust and attitude.

A cascade as PX4's multicopter position controller has it: position error (P, speed-limited) ->
velocity setpoint, velocity error (PI) plus acceleration feed-forward -> acceleration setpoint,
then the thrust vector m (a + g e_up), tilt-limited, gives the desired body z axis and, with the
desired yaw, the attitude that `attitude.attitude_torque` flies. Everything in ENU/FLU; an axis of
a target that is NaN is not controlled at that level (the type mask of a setpoint message).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mavlink_dialect.frames import rotation_body_to_world
from sitl_plant.physics.dynamics import EUL, POS, VEL
from sitl_plant.physics.params import VehicleParams

NAN3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True)
class PositionGains:
    """Gains and limits of the cascade (PX4's MPC_* defaults, close to)."""

    k_pos_xy_per_s: float = 0.95
    k_pos_z_per_s: float = 1.2
    k_vel_xy_per_s: float = 2.5
    k_vel_z_per_s: float = 4.0
    k_int_vel_xy_per_s2: float = 0.4
    k_int_vel_z_per_s2: float = 2.0
    vel_xy_max_mps: float = 8.0
    vel_up_max_mps: float = 3.0
    vel_down_max_mps: float = 1.5
    acc_xy_max_mps2: float = 5.0
    acc_z_max_mps2: float = 4.0
    tilt_max_rad: float = 0.6
    int_acc_max_mps2: float = 3.0


@dataclass(frozen=True)
class PositionTarget:
    """What to fly, ENU: position (m), velocity (m/s, feed-forward with a position, else the target),
    acceleration feed-forward (m/s^2); NaN components are free. Yaw (ENU, rad) or yaw rate (rad/s),
    None: keep. `speed_xy_mps`: horizontal speed limit, `speed_up_mps`: climb speed limit (None: the
    gains')."""

    pos_enu_m: tuple[float, float, float] = NAN3
    vel_enu_mps: tuple[float, float, float] = NAN3
    acc_enu_mps2: tuple[float, float, float] = NAN3
    yaw_enu_rad: float | None = None
    yaw_rate_radps: float | None = None
    speed_xy_mps: float | None = None
    speed_up_mps: float | None = None


@dataclass
class PositionState:
    """The controller's memory: the velocity integral (m/s^2, ENU) and the yaw it holds (rad)."""

    int_acc_enu_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_hold_enu_rad: float = 0.0

    def reset(self, yaw_enu_rad: float) -> None:
        self.int_acc_enu_mps2[:] = 0.0
        self.yaw_hold_enu_rad = yaw_enu_rad


@dataclass(frozen=True)
class ThrustAttitude:
    """The cascade's output: collective thrust (N), desired attitude (body-to-world ENU/FLU), yaw rate
    feed-forward (rad/s, body z)."""

    thrust_n: float
    r_des: np.ndarray
    yaw_rate_ff_radps: float


def velocity_setpoint(x: np.ndarray, t: PositionTarget, g: PositionGains) -> np.ndarray:
    """The velocity setpoint (ENU, m/s; NaN: acceleration only on that axis)."""
    pos = x[POS:POS + 3]
    out = np.full(3, math.nan)
    kp = (g.k_pos_xy_per_s, g.k_pos_xy_per_s, g.k_pos_z_per_s)
    for k in range(3):
        p_sp, v_ff = t.pos_enu_m[k], t.vel_enu_mps[k]
        if math.isfinite(p_sp):
            out[k] = kp[k] * (p_sp - pos[k]) + (v_ff if math.isfinite(v_ff) else 0.0)
        elif math.isfinite(v_ff):
            out[k] = v_ff
    vmax = g.vel_xy_max_mps if t.speed_xy_mps is None else min(t.speed_xy_mps, g.vel_xy_max_mps)
    if math.isfinite(out[0]) and math.isfinite(out[1]):
        h = math.hypot(out[0], out[1])
        if h > vmax:
            out[0:2] *= vmax / h
    else:
        out[0:2] = np.clip(out[0:2], -vmax, vmax)
    if math.isfinite(out[2]):
        up = g.vel_up_max_mps if t.speed_up_mps is None else min(t.speed_up_mps, g.vel_up_max_mps)
        out[2] = min(max(out[2], -g.vel_down_max_mps), up)
    return out


def position_control(x: np.ndarray, t: PositionTarget, p: VehicleParams, g: PositionGains, s: PositionState,
                     dt_s: float) -> ThrustAttitude:
    """One control period of the cascade for state x (the plant's row) and target t."""
    v_sp = velocity_setpoint(x, t, g)
    vel = x[VEL:VEL + 3]
    kv = np.array([g.k_vel_xy_per_s, g.k_vel_xy_per_s, g.k_vel_z_per_s])
    ki = np.array([g.k_int_vel_xy_per_s2, g.k_int_vel_xy_per_s2, g.k_int_vel_z_per_s2])
    acc = np.zeros(3)
    for k in range(3):
        if math.isfinite(v_sp[k]):
            err = v_sp[k] - vel[k]
            s.int_acc_enu_mps2[k] = min(max(s.int_acc_enu_mps2[k] + ki[k] * err * dt_s, -g.int_acc_max_mps2),
                                        g.int_acc_max_mps2)
            acc[k] = kv[k] * err + s.int_acc_enu_mps2[k]
        a_ff = t.acc_enu_mps2[k]
        if math.isfinite(a_ff):
            acc[k] += a_ff
    h = math.hypot(acc[0], acc[1])
    if h > g.acc_xy_max_mps2:
        acc[0:2] *= g.acc_xy_max_mps2 / h
    acc[2] = min(max(acc[2], -g.acc_z_max_mps2), g.acc_z_max_mps2)
    f = p.mass_kg * (acc + np.array([0.0, 0.0, p.gravity_mps2]))
    f[2] = max(f[2], 0.1 * p.mass_kg * p.gravity_mps2)
    # Tilt limit: keep the vertical component, shorten the horizontal one.
    h = math.hypot(f[0], f[1])
    h_max = f[2] * math.tan(g.tilt_max_rad)
    if h > h_max:
        f[0:2] *= h_max / h
    z_b = f / np.linalg.norm(f)
    if t.yaw_enu_rad is not None:
        s.yaw_hold_enu_rad = t.yaw_enu_rad
    elif t.yaw_rate_radps is not None:
        s.yaw_hold_enu_rad = float(x[EUL + 2])
    yaw = s.yaw_hold_enu_rad
    x_c = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y_b = np.cross(z_b, x_c)
    y_b /= np.linalg.norm(y_b)
    x_b = np.cross(y_b, z_b)
    r_des = np.column_stack((x_b, y_b, z_b))
    # Collective thrust: the thrust vector's component along the current body z axis.
    z_now = rotation_body_to_world(x[EUL], x[EUL + 1], x[EUL + 2])[:, 2]
    thrust = float(f @ z_now)
    thrust = min(max(thrust, 0.05 * p.thrust_max_n), 0.95 * p.thrust_max_n)
    rate = t.yaw_rate_radps if (t.yaw_enu_rad is None and t.yaw_rate_radps is not None) else 0.0
    return ThrustAttitude(thrust, r_des, rate)
