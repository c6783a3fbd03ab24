"""X-configuration rotors: mixer, saturation and prioritised control allocation (SPEC 2, 5a).

Layout, body FLU, arm l at 45 deg, numbered as PX4 and ArduPilot number a quad-X: rotor 1
front-right, 2 rear-left, 3 front-left, 4 rear-right. Rotors 1 and 2 turn counter-clockwise seen
from above (reaction torque -z on the body), 3 and 4 clockwise, so the net rotor speed is
Omega_r = w1 + w2 - w3 - w4 (SPEC section 2, renumbered). SERVO_OUTPUT_RAW servo1..4 are these.

Wrench (T, tau_x, tau_y, tau_z) from rotor thrusts F_i = c_thrust w_i^2, with d = l / sqrt(2) and
k = c_rotor_drag / c_thrust:

    T     = F1 + F2 + F3 + F4
    tau_x = d (-F1 + F2 + F3 - F4)     roll, +x forward: left rotors push the left side up
    tau_y = d (-F1 + F2 - F3 + F4)     pitch, +y left: tau = r x F gives -x F
    tau_z = k (-F1 - F2 + F3 + F4)

Everything here is compiled with numba and takes the packed parameter row of `params.pack_params`.
"""

from __future__ import annotations

import math

import numpy as np

from mavlink_dialect.compiled import kernel
from sitl_plant.physics.params import P_ARM, P_CD, P_CT, P_WMAX

# Sign patterns of the wrench rows above, per rotor.
ROLL_SIGN = np.array([-1.0, 1.0, 1.0, -1.0])
PITCH_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])
YAW_SIGN = np.array([-1.0, -1.0, 1.0, 1.0])
SPIN_SIGN = np.array([1.0, 1.0, -1.0, -1.0])
"""Omega_r = sum SPIN_SIGN * w."""


@kernel
def _rotor_thrust(i: int, thrust_n: float, torque_flu: np.ndarray, d: float, k: float) -> float:
    """Rotor i's thrust (N) for a wrench, unclamped; d = l / sqrt(2), k = c_rotor_drag / c_thrust."""
    return 0.25 * (thrust_n + ROLL_SIGN[i] * torque_flu[0] / d + PITCH_SIGN[i] * torque_flu[1] / d
                   + YAW_SIGN[i] * torque_flu[2] / k)


@kernel
def _rotor_speed(i: int, thrust_n: float, torque_flu: np.ndarray, p: np.ndarray, d: float, k: float) -> float:
    """Rotor i's speed for a wrench, clamped to [0, w_max] (what `mix` gives it)."""
    return min(math.sqrt(max(_rotor_thrust(i, thrust_n, torque_flu, d, k), 0.0) / p[P_CT]), p[P_WMAX])


@kernel
def rotor_thrusts(thrust_n: float, torque_flu: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Inverse of the wrench map: per-rotor thrusts (N) for a wrench, unclamped."""
    d = p[P_ARM] / math.sqrt(2.0)
    k = p[P_CD] / p[P_CT]
    out = np.empty(4)
    for i in range(4):
        out[i] = _rotor_thrust(i, thrust_n, torque_flu, d, k)
    return out


@kernel
def mix(thrust_n: float, torque_flu: np.ndarray, p: np.ndarray) -> np.ndarray:
    """What the actuators do: rotor speeds for a wrench, each clamped to [0, w_max]."""
    d = p[P_ARM] / math.sqrt(2.0)
    k = p[P_CD] / p[P_CT]
    w = np.empty(4)
    for i in range(4):
        w[i] = _rotor_speed(i, thrust_n, torque_flu, p, d, k)
    return w


@kernel
def net_rotor_speed(thrust_n: float, torque_flu: np.ndarray, p: np.ndarray) -> float:
    """Omega_r of the rotor speeds `mix` gives for a wrench (summed in rotor order), without their array."""
    d = p[P_ARM] / math.sqrt(2.0)
    k = p[P_CD] / p[P_CT]
    om = 0.0
    for i in range(4):
        om += SPIN_SIGN[i] * _rotor_speed(i, thrust_n, torque_flu, p, d, k)
    return om


@kernel(inline="always")
def wrench_scalars(w: np.ndarray, p: np.ndarray) -> tuple[float, float, float, float]:
    """Thrust (N) and body torque (N.m, FLU: x, y, z) that rotor speeds w produce, as four numbers."""
    d = p[P_ARM] / math.sqrt(2.0)
    thrust = 0.0
    tau0, tau1, tau2 = 0.0, 0.0, 0.0
    for i in range(4):
        f = p[P_CT] * w[i] * w[i]
        thrust += f
        tau0 += d * ROLL_SIGN[i] * f
        tau1 += d * PITCH_SIGN[i] * f
        tau2 += YAW_SIGN[i] * p[P_CD] * w[i] * w[i]
    return thrust, tau0, tau1, tau2


@kernel
def wrench(w: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray]:
    """Thrust (N) and body torque (N.m, FLU) that rotor speeds w produce (`wrench_scalars`)."""
    thrust, tau0, tau1, tau2 = wrench_scalars(w, p)
    return thrust, np.array([tau0, tau1, tau2])


@kernel
def mix_checked(thrust: np.ndarray, torque_flu: np.ndarray, vehicles: np.ndarray, P: np.ndarray,
                f_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For wrench commands j (vehicle vehicles[j], rows of P and f_max): whether a rotor thrust is
    beyond [0, f_max] (1e-9 relative tolerance, `Autopilot.command_wrench`'s test) and the rotor
    speeds `mix` gives."""
    k = thrust.shape[0]
    saturated = np.empty(k, dtype=np.bool_)
    w = np.empty((k, 4))
    for j in range(k):
        p = P[vehicles[j]]
        f = rotor_thrusts(thrust[j], torque_flu[j], p)
        lo, hi = f[0], f[0]
        for i in range(1, 4):
            lo = min(lo, f[i])
            hi = max(hi, f[i])
        fm = f_max[vehicles[j]]
        tol = 1e-9 * fm
        saturated[j] = lo < -tol or hi > fm + tol
        w[j] = mix(thrust[j], torque_flu[j], p)
    return saturated, w


@kernel
def wrench_fleet(W: np.ndarray, P: np.ndarray) -> np.ndarray:
    """`wrench` for every vehicle: rows of rotor speeds -> rows of (thrust N, torque N.m FLU)."""
    out = np.empty((W.shape[0], 4))
    for i in range(W.shape[0]):
        thrust, tau = wrench(W[i], P[i])
        out[i, 0] = thrust
        out[i, 1:4] = tau
    return out


@kernel
def saturated_bits(w: np.ndarray, p: np.ndarray) -> int:
    """Bitmask of rotors at 0 or w_max in rotor speeds w, bit k = rotor k+1."""
    bits = 0
    for k in range(4):
        if w[k] <= 0.0 or w[k] >= p[P_WMAX]:
            bits |= 1 << k
    return bits


@kernel
def _largest_scale(base: np.ndarray, delta: np.ndarray, f_max: float) -> float:
    """Largest s in [0, 1] with 0 <= base_i + s delta_i <= f_max for every rotor."""
    s = 1.0
    for i in range(4):
        if delta[i] > 0.0 and base[i] + delta[i] > f_max:
            s = min(s, max(f_max - base[i], 0.0) / delta[i])
        elif delta[i] < 0.0 and base[i] + delta[i] < 0.0:
            s = min(s, max(base[i], 0.0) / -delta[i])
    return s


@kernel
def _largest_scale_with_yaw(base: np.ndarray, rp: np.ndarray, yw: np.ndarray, f_max: float) -> float:
    """Largest s in [0, 1] such that some yaw scale u in [0, 1] keeps 0 <= base_i + s rp_i + u yw_i
    <= f_max on every rotor (yw_i != 0). Each rotor bounds u between two lines in s; s is feasible
    while every upper line stays above every lower one, and s = 0 is (base within range, u = 0)."""
    lo_c, lo_d = np.zeros(5), np.zeros(5)  # u >= lo_c + lo_d s   (row 0: u >= 0)
    hi_c, hi_d = np.ones(5), np.zeros(5)   # u <= hi_c + hi_d s   (row 0: u <= 1)
    for i in range(4):
        a, b = -base[i] / yw[i], (f_max - base[i]) / yw[i]
        lo_c[i + 1], hi_c[i + 1] = (a, b) if yw[i] > 0.0 else (b, a)
        lo_d[i + 1] = hi_d[i + 1] = -rp[i] / yw[i]
    s = 1.0
    for j in range(5):
        for k in range(5):
            slope = hi_d[j] - lo_d[k]
            if slope < 0.0:
                s = min(s, max(hi_c[j] - lo_c[k], 0.0) / -slope)
    return s


@kernel
def allocate(thrust_n: float, torque_flu: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray, bool]:
    """Prioritised allocation: keep the thrust, then scale roll/pitch torque, then yaw torque,
    so that every rotor stays within [0, w_max] (SPEC 5a: per-rotor clamping alone couples the
    axes and diverges). Returns the reachable (thrust, torque) and whether anything was cut."""
    out = np.empty(3)
    t, cut = allocate_into(thrust_n, torque_flu, p, out)
    return t, out, cut


@kernel
def allocate_into(thrust_n: float, torque_flu: np.ndarray, p: np.ndarray, out: np.ndarray) -> tuple[float, bool]:
    """`allocate` with the reachable torque written into out (3; it may be torque_flu itself): returns
    the reachable thrust and whether anything was cut."""
    f_max = p[P_CT] * p[P_WMAX] ** 2
    t = min(max(thrust_n, 0.0), 4.0 * f_max)
    cut = t != thrust_n
    d = p[P_ARM] / math.sqrt(2.0)
    k = p[P_CD] / p[P_CT]
    b = 0.25 * t
    fits = True
    for i in range(4):  # the usual case first, without arrays: every period of every vehicle comes here
        rp_i = 0.25 * (ROLL_SIGN[i] * torque_flu[0] + PITCH_SIGN[i] * torque_flu[1]) / d
        yw_i = 0.25 * YAW_SIGN[i] * torque_flu[2] / k
        fits = fits and 0.0 <= b + rp_i + yw_i <= f_max
    if fits:  # reachable as asked: unchanged
        for j in range(3):
            out[j] = torque_flu[j]
        return t, cut
    base = np.full(4, b)
    rp = np.empty(4)
    yw = np.empty(4)
    for i in range(4):
        rp[i] = 0.25 * (ROLL_SIGN[i] * torque_flu[0] + PITCH_SIGN[i] * torque_flu[1]) / d
        yw[i] = 0.25 * YAW_SIGN[i] * torque_flu[2] / k
    # Roll/pitch first, counting on whatever part of the yaw demand helps them, then yaw.
    s_rp = _largest_scale(base, rp, f_max) if torque_flu[2] == 0.0 else \
        _largest_scale_with_yaw(base, rp, yw, f_max)
    base2 = base + s_rp * rp
    s_y = _largest_scale(base2, yw, f_max)
    out[0], out[1], out[2] = torque_flu[0] * s_rp, torque_flu[1] * s_rp, torque_flu[2] * s_y
    return t, cut or s_rp < 1.0 or s_y < 1.0


@kernel
def mix_fleet(wrenches: np.ndarray, P: np.ndarray, out: np.ndarray) -> None:
    """`mix` for every vehicle: rows of (thrust, torque FLU) -> rows of rotor speeds, in place."""
    for i in range(wrenches.shape[0]):
        out[i] = mix(wrenches[i, 0], wrenches[i, 1:4], P[i])
