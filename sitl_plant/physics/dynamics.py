"""Full nonlinear 6-DOF Newton-Euler model (SPEC section 2, Eq. 3): pure, compiled functions.

State row per vehicle (float64[N_STATE]), world ENU, body FLU, ZYX Euler angles:

    0:3   pos_enu_m        3:6   vel_enu_mps
    6:9   euler_rad (roll, pitch, yaw)
    9:12  omega_flu_radps  body rates (p, q, r)
    12:16 rotor_speed      actual rotor speeds (equal to the command without motor lag)

The wind (world ENU, m/s) and the rotor-speed command are held over a step. The ground is the
plane z = 0: a vehicle resting on it neither sinks nor slides, and leaves it only when its vertical
acceleration would be positive; a vehicle that reaches it stops there, level (inelastic landing).
"""

from __future__ import annotations

import math

import numpy as np

from mavlink_dialect.compiled import kernel
from sitl_plant.physics.params import (
    P_AX,
    P_AY,
    P_AZ,
    P_AZW,
    P_CDRAG,
    P_G,
    P_IR,
    P_IXX,
    P_IYY,
    P_IZZ,
    P_MASS,
    P_RCX,
    P_RCY,
    P_RCZ,
    P_RHO,
    P_TAU_M,
)
from sitl_plant.physics.rotors import SPIN_SIGN, saturated_bits, wrench, wrench_scalars

N_STATE = 16
POS, VEL, EUL, OMG, ROT = 0, 3, 6, 9, 12


@kernel(inline="always")
def aero_scalars(x: np.ndarray, wind_enu: np.ndarray, p: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """Drag on the apparent wind (SPEC 3): force in world ENU (N) and torque r_c x F in body FLU (N.m),
    as six numbers (no array: the integrator calls it four times a step per vehicle).

    The horizontal drag is computed in the yaw-only frame, as the paper does; the vertical one only
    when the vehicle has a vertical drag area (off in the paper)."""
    psi = x[EUL + 2]
    c, s = math.cos(psi), math.sin(psi)
    # Apparent wind v_aw = v - v_w, in the yaw frame.
    ax = c * (x[VEL] - wind_enu[0]) + s * (x[VEL + 1] - wind_enu[1])
    ay = -s * (x[VEL] - wind_enu[0]) + c * (x[VEL + 1] - wind_enu[1])
    az = x[VEL + 2] - wind_enu[2]
    q = 0.5 * p[P_RHO] * p[P_CDRAG]
    fx = -q * p[P_AX] * ax * abs(ax)
    fy = -q * p[P_AY] * ay * abs(ay)
    # The paper has no vertical drag (area_z 0); air that moves vertically meets the vehicle's top view.
    area_z = p[P_AZW] if p[P_AZ] <= 0.0 and wind_enu[2] != 0.0 else p[P_AZ]
    fz = -q * area_z * az * abs(az)
    rx, ry, rz = p[P_RCX], p[P_RCY], p[P_RCZ]
    return (c * fx - s * fy, s * fx + c * fy, fz, ry * fz - rz * fy, rz * fx - rx * fz, rx * fy - ry * fx)


@kernel
def aero_force_torque(x: np.ndarray, wind_enu: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`aero_scalars` as (force ENU, torque FLU) arrays."""
    f0, f1, f2, t0, t1, t2 = aero_scalars(x, wind_enu, p)
    return np.array([f0, f1, f2]), np.array([t0, t1, t2])


@kernel(inline="always")
def derivatives_into(x: np.ndarray, w_cmd: np.ndarray, wind_enu: np.ndarray, p: np.ndarray, dx: np.ndarray) -> None:
    """dx/dt of the full model (Eq. 3) for rotor-speed command w_cmd, written into dx (N_STATE).

    Inlined into its callers (numba's `inline="always"`, with `aero_scalars` and `wrench_scalars`):
    as calls, the integrator's four per step passed 25 array fields each and cost about a fifth of a
    step (`python benchmarks/bench_physics.py`, step_fleet at 100 vehicles: 0.65 against 0.50 us per
    vehicle-step); the same operations, the same bits. The integrator itself stays a call: inlined
    into every fleet loop too, it would add about 25 s of cold compile for 0.1 us more."""
    phi, th, psi = x[EUL], x[EUL + 1], x[EUL + 2]
    pr, qr, rr = x[OMG], x[OMG + 1], x[OMG + 2]
    w = x[ROT:ROT + 4]
    thrust, tau0, tau1, tau2 = wrench_scalars(w, p)
    fa0, fa1, fa2, ta0, ta1, ta2 = aero_scalars(x, wind_enu, p)
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(th), math.sin(th)
    cps, sps = math.cos(psi), math.sin(psi)
    m = p[P_MASS]
    # Third column of R(eta): the body's up axis in the world.
    dx[POS:POS + 3] = x[VEL:VEL + 3]
    dx[VEL] = (cps * sth * cph + sps * sph) * thrust / m + fa0 / m
    dx[VEL + 1] = (sps * sth * cph - cps * sph) * thrust / m + fa1 / m
    dx[VEL + 2] = cth * cph * thrust / m - p[P_G] + fa2 / m
    # Euler rates, W(eta) omega (Eq. 2).
    tth = sth / cth
    dx[EUL] = pr + sph * tth * qr + cph * tth * rr
    dx[EUL + 1] = cph * qr - sph * rr
    dx[EUL + 2] = (sph * qr + cph * rr) / cth
    # I domega = -omega x I omega + tau_prop + tau_gyro + tau_aero.
    ixx, iyy, izz = p[P_IXX], p[P_IYY], p[P_IZZ]
    omega_r = 0.0
    for i in range(4):
        omega_r += SPIN_SIGN[i] * w[i]
    ir = p[P_IR]
    dx[OMG] = ((iyy - izz) * qr * rr + tau0 - ir * qr * omega_r + ta0) / ixx
    dx[OMG + 1] = ((izz - ixx) * pr * rr + tau1 + ir * pr * omega_r + ta1) / iyy
    dx[OMG + 2] = ((ixx - iyy) * pr * qr + tau2 + ta2) / izz
    tau_m = p[P_TAU_M]
    for i in range(4):
        dx[ROT + i] = (w_cmd[i] - w[i]) / tau_m if tau_m > 0.0 else 0.0


@kernel
def derivatives(x: np.ndarray, w_cmd: np.ndarray, wind_enu: np.ndarray, p: np.ndarray) -> np.ndarray:
    """dx/dt of the full model (Eq. 3) for rotor-speed command w_cmd (`derivatives_into`)."""
    dx = np.empty(N_STATE)
    derivatives_into(x, w_cmd, wind_enu, p, dx)
    return dx


@kernel
def resting_into(x: np.ndarray, w_cmd: np.ndarray, wind_enu: np.ndarray, p: np.ndarray, scratch: np.ndarray) -> bool:
    """On the ground and not pushed up: the ground's reaction holds the vehicle still (scratch: N_STATE
    numbers it may overwrite)."""
    if x[POS + 2] > 1e-9 or x[VEL + 2] > 1e-9:
        return False
    derivatives_into(x, w_cmd, wind_enu, p, scratch)
    return scratch[VEL + 2] <= 0.0


@kernel
def resting(x: np.ndarray, w_cmd: np.ndarray, wind_enu: np.ndarray, p: np.ndarray) -> bool:
    """`resting_into` with its own scratch."""
    if x[POS + 2] > 1e-9 or x[VEL + 2] > 1e-9:
        return False
    return resting_into(x, w_cmd, wind_enu, p, np.empty(N_STATE))


@kernel
def resting_fleet(X: np.ndarray, W_cmd: np.ndarray, wind_enu: np.ndarray, P: np.ndarray) -> np.ndarray:
    """`resting` for every vehicle."""
    out = np.empty(X.shape[0], dtype=np.bool_)
    for i in range(X.shape[0]):
        out[i] = resting(X[i], W_cmd[i], wind_enu[i], P[i])
    return out


@kernel
def _settle_on_ground(x: np.ndarray) -> None:
    x[POS + 2] = 0.0
    x[VEL:VEL + 3] = 0.0
    x[EUL] = 0.0
    x[EUL + 1] = 0.0
    x[OMG:OMG + 3] = 0.0


@kernel
def rk4_inplace(x: np.ndarray, w_cmd: np.ndarray, wind0: np.ndarray, wind_mid: np.ndarray, wind1: np.ndarray,
                p: np.ndarray, h: float, work: np.ndarray) -> None:
    """One fixed RK4 step of length h (s) of the state x, in place, ground contact included, with the
    wind of each stage: wind0 at the step's start, wind_mid at its middle (stages 2 and 3), wind1 at
    its end, so that a wind that varies in time is integrated to the method's order. work: (5, N_STATE)
    scratch, so that a step allocates nothing (the fleet's integrator runs it 1000 times a second
    per vehicle)."""
    if p[P_TAU_M] <= 0.0:
        x[ROT:ROT + 4] = w_cmd  # no motor lag: the rotors are at their command
    k1, k2, k3, k4, xs = work[0], work[1], work[2], work[3], work[4]
    if resting_into(x, w_cmd, wind0, p, k1):
        # Settled: the rotors (lagging) move on from where they were.
        if p[P_TAU_M] > 0.0:
            k = h / p[P_TAU_M]
            lag = 1.0 - math.exp(-k)
            for j in range(4):
                x[ROT + j] += (w_cmd[j] - x[ROT + j]) * lag
        _settle_on_ground(x)
        return
    hh = 0.5 * h
    derivatives_into(x, w_cmd, wind0, p, k1)
    for j in range(N_STATE):
        xs[j] = x[j] + hh * k1[j]
    derivatives_into(xs, w_cmd, wind_mid, p, k2)
    for j in range(N_STATE):
        xs[j] = x[j] + hh * k2[j]
    derivatives_into(xs, w_cmd, wind_mid, p, k3)
    for j in range(N_STATE):
        xs[j] = x[j] + h * k3[j]
    derivatives_into(xs, w_cmd, wind1, p, k4)
    h6 = h / 6.0
    for j in range(N_STATE):
        x[j] = x[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    if x[POS + 2] < 0.0:
        _settle_on_ground(x)


@kernel
def rk4_stages(x: np.ndarray, w_cmd: np.ndarray, wind0: np.ndarray, wind_mid: np.ndarray, wind1: np.ndarray,
               p: np.ndarray, h: float) -> np.ndarray:
    """`rk4_inplace` on a copy of x: returns the new state."""
    out = x.copy()
    rk4_inplace(out, w_cmd, wind0, wind_mid, wind1, p, h, np.empty((5, N_STATE)))
    return out


@kernel
def rk4_step(x: np.ndarray, w_cmd: np.ndarray, wind_enu: np.ndarray, p: np.ndarray, h: float) -> np.ndarray:
    """`rk4_stages` with the wind held over the step (still air, a constant wind)."""
    return rk4_stages(x, w_cmd, wind_enu, wind_enu, wind_enu, p, h)


@kernel
def step_fleet(X: np.ndarray, W_cmd: np.ndarray, wind_enu: np.ndarray, P: np.ndarray, h: float,
               n_steps: int) -> None:
    """Advance every vehicle (rows of X, in place) by n_steps RK4 steps of h seconds."""
    work = np.empty((5, N_STATE))
    for i in range(X.shape[0]):
        for _ in range(n_steps):
            rk4_inplace(X[i], W_cmd[i], wind_enu[i], wind_enu[i], wind_enu[i], P[i], h, work)


@kernel
def step_fleet_stages(X: np.ndarray, W_cmd: np.ndarray, wind0: np.ndarray, wind_mid: np.ndarray,
                      wind1: np.ndarray, P: np.ndarray, h: float) -> None:
    """Advance every vehicle (rows of X, in place) by one RK4 step, the wind given at the step's start,
    middle and end (rows per vehicle)."""
    work = np.empty((5, N_STATE))
    for i in range(X.shape[0]):
        rk4_inplace(X[i], W_cmd[i], wind0[i], wind_mid[i], wind1[i], P[i], h, work)


@kernel
def step_fleet_winds(X: np.ndarray, W_cmd: np.ndarray, winds: np.ndarray, P: np.ndarray, h: float) -> None:
    """`step_fleet_stages` for n steps in one call: winds (2n + 1, N, 3) holds the wind at the steps'
    starts and middles, in time order (step j: rows 2j, 2j + 1 and 2j + 2)."""
    work = np.empty((5, N_STATE))
    for i in range(X.shape[0]):
        for j in range(winds.shape[0] // 2):
            rk4_inplace(X[i], W_cmd[i], winds[2 * j, i], winds[2 * j + 1, i], winds[2 * j + 2, i], P[i], h, work)


@kernel
def _true_row(x: np.ndarray, w_cmd: np.ndarray, wind_enu: np.ndarray, p: np.ndarray, out: np.ndarray,
              scratch: np.ndarray) -> bool:
    """One row of `true_outputs` into out (zeroed); returns whether the vehicle is resting. scratch:
    N_STATE numbers it may overwrite."""
    f0, f1, f2, t0, t1, t2 = aero_scalars(x, wind_enu, p)
    thrust, _, _, _ = wrench_scalars(x[ROT:ROT + 4], p)
    rest = resting_into(x, w_cmd, wind_enu, p, scratch)
    if not rest:
        derivatives_into(x, w_cmd, wind_enu, p, scratch)
        out[0:3] = scratch[VEL:VEL + 3]
        euler_accel_into(x, scratch, out[3:6])
    out[6], out[7], out[8] = f0, f1, f2
    out[9], out[10], out[11] = t0, t1, t2
    out[12] = thrust
    return rest


@kernel
def true_outputs(X: np.ndarray, W_cmd: np.ndarray, wind_enu: np.ndarray, P: np.ndarray) -> np.ndarray:
    """What only the simulator knows, per vehicle (N, 16): accel_enu (3), euler_accel (3),
    aero force ENU (3), aero torque FLU (3), thrust (1), then 3 unused. Zero accelerations on the
    ground when resting."""
    out = np.zeros((X.shape[0], 16))
    scratch = np.empty(N_STATE)
    for i in range(X.shape[0]):
        _true_row(X[i], W_cmd[i], wind_enu[i], P[i], out[i], scratch)
    return out


@kernel
def frame_outputs(X: np.ndarray, W_cmd: np.ndarray, wind_enu: np.ndarray, P: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Everything a telemetry frame needs beyond the state, for every vehicle in one call:
    `true_outputs`; the wrench the held rotor command produces, rows of (thrust, torque FLU);
    the saturated-rotor bitmask of the command (`rotors.saturated_bits`); resting on the ground."""
    n = X.shape[0]
    truth = np.zeros((n, 16))
    applied = np.empty((n, 4))
    saturated = np.empty(n, dtype=np.int64)
    rest = np.empty(n, dtype=np.bool_)
    scratch = np.empty(N_STATE)
    for i in range(n):
        rest[i] = _true_row(X[i], W_cmd[i], wind_enu[i], P[i], truth[i], scratch)
        thrust, tau = wrench(W_cmd[i], P[i])
        applied[i, 0] = thrust
        applied[i, 1:4] = tau
        saturated[i] = saturated_bits(W_cmd[i], P[i])
    return truth, applied, saturated, rest


@kernel
def euler_accel_into(x: np.ndarray, dx: np.ndarray, out: np.ndarray) -> None:
    """Second derivative of the Euler angles, d/dt (W(eta) omega), from the state and its rate, into
    out (3)."""
    phi, th = x[EUL], x[EUL + 1]
    dphi, dth = dx[EUL], dx[EUL + 1]
    q, r = x[OMG + 1], x[OMG + 2]
    dp, dq, dr = dx[OMG], dx[OMG + 1], dx[OMG + 2]
    sph, cph = math.sin(phi), math.cos(phi)
    sth, cth = math.sin(th), math.cos(th)
    tth = sth / cth
    sec2 = 1.0 / (cth * cth)
    out[0] = (dp + (cph * dphi * tth + sph * sec2 * dth) * q + sph * tth * dq
              + (-sph * dphi * tth + cph * sec2 * dth) * r + cph * tth * dr)
    out[1] = -sph * dphi * q + cph * dq - cph * dphi * r - sph * dr
    out[2] = ((cph * dphi * q + sph * dq - sph * dphi * r + cph * dr) * cth
              + (sph * q + cph * r) * sth * dth) / (cth * cth)


@kernel
def euler_accel(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """`euler_accel_into` into a new array."""
    out = np.empty(3)
    euler_accel_into(x, dx, out)
    return out
