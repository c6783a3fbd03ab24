"""The paper's controller (SPEC 5, 5a): backstepping with PI virtual controls and HOSM estimators.

Every vehicle runs the same cascade, compiled with numba; only the position loop differs:

    position (leader: track P_ref; follower: hold L_d, exact V_F,d law)  -> V_d
    velocity (PI, dV_d/dt filtered, minus delta_hat_xyz)                  -> a_d
    thrust and attitude reference (any yaw, Eq. 33-34, 54)                -> U1, sin(phi_d), sin(theta_d)
    attitude (sine errors, PI)                                            -> desired Euler rates
    rate (PI, model inversion, minus delta_hat_angles)                    -> U2..U4 as body torque
    prioritised allocation (keep thrust, then roll/pitch, then yaw)       -> (thrust, torque) sent

delta_hat is the HOSM's (the paper), the linear ESO's (`eso.py`) or zero, an integer mode of
`inner_loops`. The position loops (`position_setpoint`) are the formation law of every controller,
`pid.py`'s too. It knows only nominal parameters. Per-vehicle memory is a float array with the M_* layout, the
output a float array with the O_* layout; `FormationController` is the typed system around them.
Measurements are rows of 12: pos_enu, vel_enu, euler (roll, pitch, yaw; ENU/FLU), omega_flu.
"""

from __future__ import annotations

import math

import numpy as np

from gcs_formation.control.eso import eso_step
from gcs_formation.control.filters import filter2_reset, filter2_step
from gcs_formation.control.formation import (
    euler_rates,
    euler_rates_into,
    follower_desired_velocity_into,
    formation_distance_into,
    leader_frame,
    lift_above_ground,
)
from gcs_formation.control.gains import (
    G_AMAX,
    G_ATT_K,
    G_ATT_K0,
    G_CLEAR,
    G_FLOOR,
    G_FZMIN,
    G_HOLD,
    G_L1,
    G_L2,
    G_POS_K,
    G_POS_K0,
    G_RAMP,
    G_RATE_K,
    G_RATE_K0,
    G_RATE_MAX,
    G_RATE_W,
    G_SIN_W,
    G_TILT,
    G_TMAX,
    G_TMIN,
    G_VCORR,
    G_VD_W,
    G_VEL_K,
    G_VEL_K0,
    G_WINDUP,
)
from gcs_formation.control.hosm import hosm_step
from gcs_formation.control.kernels import clamp, copy_into, fill, integrate, limit_norm_inplace, saturated_before
from gcs_formation.control.outputs import (
    M_CUT,
    M_FRATE,
    M_FSIN,
    M_FVD,
    M_IATT,
    M_INIT,
    M_IPOS,
    M_IRATE,
    M_IVEL,
    M_OMR,
    M_RATESAT,
    M_TAU,
    M_THRSAT,
    M_THRUST,
    M_TILTSAT,
    M_VCSAT,
    M_XI,
    O_E,
    O_FBAR,
    O_PSI_D,
    O_RATE_D,
    O_REST,
    O_SAT,
    O_SIN_D,
    O_TAU,
    O_THRUST,
    O_VD,
    O_XI1,
    O_XI2,
)
from gcs_formation.control.registry import C_ESO_W, EST_HOSM, EST_NONE
from mavlink_dialect.compiled import kernel
from sitl_plant.physics.params import P_CT, P_G, P_IR, P_IXX, P_IYY, P_IZZ, P_MASS, P_WMAX
from sitl_plant.physics.rotors import allocate_into, net_rotor_speed

RESTING_ALT_M = 0.01
"""Below this altitude, and not climbing, a vehicle is taken to rest on the ground."""


@kernel(inline="always")
def is_resting(meas: np.ndarray) -> bool:
    return meas[2] <= RESTING_ALT_M and meas[5] <= 0.01


@kernel(inline="always")
def leader_position_loop(meas: np.ndarray, p_ref: np.ndarray, v_ref: np.ndarray, mem: np.ndarray,
                         g: np.ndarray, h: float, out: np.ndarray, V_d: np.ndarray, tmp: np.ndarray) -> None:
    """V_d = dP_ref/dt - K e - K0 I_e, e = P - P_ref (world), correction limited. V_d: the output (3);
    tmp: 6 numbers of scratch."""
    e, corr = tmp[0:3], tmp[3:6]
    for a in range(3):
        e[a] = meas[a] - p_ref[a]
    hold = (is_resting(meas) or saturated_before(mem) or mem[M_VCSAT] > 0.5
            or math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2) > g[G_WINDUP])
    for a in range(3):
        ie = integrate(mem, M_IPOS + a, e[a], h, hold)
        corr[a] = -g[G_POS_K + a] * e[a] - g[G_POS_K0 + a] * ie
    sat = limit_norm_inplace(corr, g[G_VCORR])
    mem[M_VCSAT] = 1.0 if sat else 0.0
    copy_into(out, O_E, e, 0, 3)
    for a in range(3):
        V_d[a] = v_ref[a] + corr[a]


@kernel(inline="always")
def follower_position_loop(meas: np.ndarray, leader: np.ndarray, R_L: np.ndarray, w_L: np.ndarray,
                           L_d: np.ndarray, dL_d: np.ndarray, mem: np.ndarray, g: np.ndarray, h: float,
                           out: np.ndarray, V_d: np.ndarray, tmp: np.ndarray) -> None:
    """e = L - L_d in the leader frame; V_F,d = V_L + R_L (K e + K0 I_e - dL_d - w_L x L). R_L, w_L: the
    formation frame (`formation.leader_frame`), the same for every follower of a run. V_d: the output
    (3); tmp: 9 numbers of scratch."""
    L_d2, dL_d2, _ = lift_above_ground(leader[0:3], leader[3:6], R_L, w_L, L_d, dL_d, max(g[G_CLEAR], g[G_FLOOR]))
    L, e, corr = tmp[0:3], tmp[3:6], tmp[6:9]
    formation_distance_into(leader[0:3], R_L, meas[0:3], L)
    for a in range(3):
        e[a] = L[a] - L_d2[a]
    hold = (is_resting(meas) or saturated_before(mem) or mem[M_VCSAT] > 0.5 or g[G_HOLD] > 0.5
            or math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2) > g[G_WINDUP])
    for a in range(3):
        ie = integrate(mem, M_IPOS + a, e[a], h, hold)
        corr[a] = g[G_POS_K + a] * e[a] + g[G_POS_K0 + a] * ie
    sat = limit_norm_inplace(corr, g[G_VCORR])
    mem[M_VCSAT] = 1.0 if sat else 0.0
    copy_into(out, O_E, e, 0, 3)
    follower_desired_velocity_into(leader[3:6], R_L, w_L, L, corr, dL_d2, V_d)


@kernel
def nominal_accel(meas: np.ndarray, deta: np.ndarray, thrust: float, tau: np.ndarray, omega_r: float,
                  p: np.ndarray) -> np.ndarray:
    """f_bar: the small-angle nominal model's accelerations (Eq. 4) for the six HOSM channels,
    world-frame linear (x, y, z) and Euler-angle (roll, pitch, yaw), under the applied input."""
    f = np.empty(6)
    nominal_accel_into(meas, deta, thrust, tau, omega_r, p, f)
    return f


@kernel(inline="always")
def nominal_accel_into(meas: np.ndarray, deta: np.ndarray, thrust: float, tau: np.ndarray, omega_r: float,
                       p: np.ndarray, f: np.ndarray) -> None:
    """`nominal_accel` into f (6)."""
    # The third column of rotation_zyx(roll, pitch, yaw), its own expressions: the body's up axis.
    cf, sf = math.cos(meas[6]), math.sin(meas[6])
    ct, st = math.cos(meas[7]), math.sin(meas[7])
    cp, sp = math.cos(meas[8]), math.sin(meas[8])
    m, ixx, iyy, izz, ir = p[P_MASS], p[P_IXX], p[P_IYY], p[P_IZZ], p[P_IR]
    f[0] = (cp * st * cf + sp * sf) * thrust / m
    f[1] = (sp * st * cf - cp * sf) * thrust / m
    f[2] = (ct * cf) * thrust / m - p[P_G]
    f[3] = (deta[1] * deta[2] * (iyy - izz) - ir * deta[1] * omega_r + tau[0]) / ixx
    f[4] = (deta[0] * deta[2] * (izz - ixx) + ir * deta[0] * omega_r + tau[1]) / iyy
    f[5] = (deta[0] * deta[1] * (ixx - iyy) + tau[2]) / izz


@kernel(inline="always")
def limit_horizontal(a: np.ndarray, a_max: float) -> bool:
    """Scale the horizontal part of a down to the norm a_max, in place; True when it was limited."""
    a_h = math.sqrt(a[0] ** 2 + a[1] ** 2)
    if a_h > a_max:
        s = a_max / a_h
        a[0] *= s
        a[1] *= s
        return True
    return False


@kernel(inline="always")
def apply_wrench(u1: float, tau: np.ndarray, resting: bool, mem: np.ndarray, p: np.ndarray, out: np.ndarray) -> bool:
    """Prioritised allocation of the demanded wrench, and the bookkeeping every controller shares:
    the applied wrench and net rotor speed (for the next f_bar and gyroscopic term), the cut flag
    (anti-windup), and the command in the output row. Returns whether anything was cut."""
    tau_a = mem[M_TAU:M_TAU + 3]  # the applied torque, straight into the memory
    thrust, cut = allocate_into(u1, tau, p, tau_a)
    om = net_rotor_speed(thrust, tau_a, p)
    mem[M_CUT] = 1.0 if cut and not resting else 0.0
    mem[M_THRUST] = thrust
    mem[M_OMR] = om
    out[O_THRUST] = thrust
    copy_into(out, O_TAU, tau_a, 0, 3)
    return cut


@kernel(inline="always")
def inner_loops(meas: np.ndarray, V_d: np.ndarray, v_base: np.ndarray, a_base: np.ndarray, psi_d: float,
                dpsi_d: float, estimator: int, mem: np.ndarray, g: np.ndarray, c: np.ndarray, p: np.ndarray,
                h: float, out: np.ndarray) -> None:
    """Velocity, thrust/attitude reference, attitude, rate loops, estimator and allocation.

    The estimator is a pluggable step (`registry.EST_*`): none, HOSM (gains in g) or the linear ESO
    (bandwidths in the controller row c); either way xi holds (estimate of s, estimate of delta).

    dV_d/dt = a_base + (filtered derivative of V_d - v_base): with feed-forward, v_base and a_base
    are the reference's (or the leader's) velocity and acceleration, known exactly, so the filter
    only differentiates the smooth correction; without it both are zero (the paper's numerical
    derivative of the whole V_d)."""
    vel, eta = meas[3:6], meas[6:9]
    # One scratch array for the loops' small vectors (a heap array costs about 18 ns,
    # benchmarks/bench_small_arrays.py; this runs per vehicle and update): s (0:6), a_d (6:9),
    # rates_d (9:12), dd (12:15), tau (15:18), deta (18:21), f_bar (21:27).
    work = np.empty(27)
    deta = work[18:21]
    euler_rates_into(eta, meas[9:12], deta)
    resting = is_resting(meas)
    s = work[0:6]
    copy_into(s, 0, vel, 0, 3)
    copy_into(s, 3, deta, 0, 3)
    if mem[M_INIT] < 0.5:
        for a in range(3):
            filter2_reset(mem, M_FVD + 2 * a, V_d[a] - v_base[a])
            filter2_reset(mem, M_FRATE + 2 * a, 0.0)
        filter2_reset(mem, M_FSIN, 0.0)
        filter2_reset(mem, M_FSIN + 2, 0.0)
        mem[M_INIT] = 1.0
    xi = mem[M_XI:M_XI + 12]
    # f_bar at the new state under the input held since the last update: implicit in the state.
    f_bar = work[21:27]
    nominal_accel_into(meas, deta, mem[M_THRUST], mem[M_TAU:M_TAU + 3], mem[M_OMR], p, f_bar)
    # Thrust ramp on the ground (ground_ramp > 0, the tuned mode): while resting and asked to climb,
    # the demanded vertical acceleration rises at ground_ramp m/s^3 until lift-off. With an estimator
    # the ramp is its vertical estimate (the vehicle is heavier than believed until it lifts off),
    # which it then keeps refining; without one, the vertical velocity integrator (below).
    ramp = resting and g[G_RAMP] > 0.0 and vel[2] - V_d[2] < 0.0
    if resting or estimator == EST_NONE:
        copy_into(xi, 0, s, 0, 6)
        dz = xi[8] - g[G_RAMP] * h if ramp and estimator != EST_NONE else 0.0
        fill(xi, 6, 6, 0.0)
        xi[8] = dz
    elif estimator == EST_HOSM:
        for j in range(6):
            hosm_step(xi, j, 6, s[j], f_bar[j], g[G_L1 + j], g[G_L2 + j], h)
    else:
        for j in range(6):
            eso_step(xi, j, 6, s[j], f_bar[j], c[C_ESO_W + j], h)
    dhat = xi[6:12]
    # During the tuned mode's assembly (G_HOLD) the velocity integrators hold too: the lag behind a
    # known, fast reference is a transient, not a disturbance to remember (the estimator has that).
    hold_vel = saturated_before(mem) or g[G_HOLD] > 0.5

    # Velocity loop.
    grav = p[P_G]
    a_d = work[6:9]
    for a in range(3):
        dvd = a_base[a] + filter2_step(mem, M_FVD + 2 * a, V_d[a] - v_base[a], g[G_VD_W], h)
        ev = vel[a] - V_d[a]
        # On the ground every integrator holds (SPEC 5a), but for the thrust ramp without an estimator.
        iramp = ramp and a == 2 and estimator == EST_NONE
        iev = integrate(mem, M_IVEL + a, -g[G_RAMP] / g[G_VEL_K0 + a] if iramp else ev, h,
                         (resting and not iramp) or hold_vel)
        a_d[a] = dvd - g[G_VEL_K + a] * ev - g[G_VEL_K0 + a] * iev

    # Thrust and attitude reference for any yaw (Eq. 33-34, 54).
    m = p[P_MASS]
    full = 4.0 * p[P_CT] * p[P_WMAX] ** 2
    # The manoeuvre's horizontal acceleration is limited; the disturbance compensation is not.
    acc_sat = limit_horizontal(a_d, g[G_AMAX])
    for a in range(3):
        a_d[a] -= dhat[a]
    fx, fy = a_d[0], a_d[1]
    fz = max(a_d[2] + grav, g[G_FZMIN] * grav)
    phi, th, psi = eta[0], eta[1], eta[2]
    u1, thr_sat = clamp(m * fz / (math.cos(th) * math.cos(phi)), g[G_TMIN] * full, g[G_TMAX] * full)
    smax = math.sin(g[G_TILT])
    cps, sps = math.cos(psi), math.sin(psi)
    sphi_d, sat_a = clamp(m * (fx * sps - fy * cps) / u1, -smax, smax)
    sth_d, sat_b = clamp(m * (fx * cps + fy * sps) / (u1 * math.sqrt(1.0 - sphi_d ** 2)), -smax, smax)
    if resting:
        sphi_d, sth_d = 0.0, 0.0
    mem[M_TILTSAT] = 1.0 if (sat_a or sat_b or acc_sat) and not resting else 0.0
    mem[M_THRSAT] = 1.0 if thr_sat and not resting else 0.0

    # Attitude loop with sine errors.
    hold_att = resting or mem[M_CUT] > 0.5 or mem[M_RATESAT] > 0.5
    rates_d = work[9:12]
    rate_sat = False
    for a, sd in ((0, sphi_d), (1, sth_d)):
        dsd = filter2_step(mem, M_FSIN + 2 * a, sd, g[G_SIN_W], h)
        ea = math.sin(eta[a]) - sd
        iea = integrate(mem, M_IATT + a, ea, h, hold_att)
        rates_d[a], sat = clamp((dsd - g[G_ATT_K + a] * ea - g[G_ATT_K0 + a] * iea) / math.cos(eta[a]),
                                 -g[G_RATE_MAX], g[G_RATE_MAX])
        rate_sat = rate_sat or sat
    epsi = math.atan2(math.sin(psi - psi_d), math.cos(psi - psi_d))
    iepsi = integrate(mem, M_IATT + 2, epsi, h, hold_att)
    rates_d[2], sat = clamp(dpsi_d - g[G_ATT_K + 2] * epsi - g[G_ATT_K0 + 2] * iepsi,
                             -g[G_RATE_MAX], g[G_RATE_MAX])
    mem[M_RATESAT] = 1.0 if (rate_sat or sat) and not resting else 0.0

    # Rate loop: invert the nominal rotational model (Eq. 42-47).
    ixx, iyy, izz, ir = p[P_IXX], p[P_IYY], p[P_IZZ], p[P_IR]
    om_r = mem[M_OMR]
    dd = work[12:15]
    for a in range(3):
        dd_d = filter2_step(mem, M_FRATE + 2 * a, rates_d[a], g[G_RATE_W], h)
        er = deta[a] - rates_d[a]
        ier = integrate(mem, M_IRATE + a, er, h, resting or mem[M_CUT] > 0.5)
        dd[a] = dd_d - g[G_RATE_K + a] * er - g[G_RATE_K0 + a] * ier - dhat[3 + a]
    tau = work[15:18]
    tau[0] = ixx * dd[0] - deta[1] * deta[2] * (iyy - izz) + ir * deta[1] * om_r
    tau[1] = iyy * dd[1] - deta[0] * deta[2] * (izz - ixx) - ir * deta[0] * om_r
    tau[2] = izz * dd[2] - deta[0] * deta[1] * (ixx - iyy)

    cut = apply_wrench(u1, tau, resting, mem, p, out)
    copy_into(out, O_XI1, xi, 0, 6)
    copy_into(out, O_XI2, xi, 6, 6)
    copy_into(out, O_FBAR, f_bar, 0, 6)
    copy_into(out, O_VD, V_d, 0, 3)
    out[O_SIN_D] = sphi_d
    out[O_SIN_D + 1] = sth_d
    out[O_PSI_D] = psi_d
    copy_into(out, O_RATE_D, rates_d, 0, 3)
    out[O_SAT] = 1.0 if (cut or thr_sat or sat_a or sat_b) and not resting else 0.0
    out[O_REST] = 1.0 if resting else 0.0


N_WORK = 18
"""Scratch numbers per vehicle of `position_setpoint` and `formation_step` (a heap array costs about 18 ns,
`benchmarks/bench_small_arrays.py`, and these run per vehicle and update)."""


@kernel(inline="always")
def position_setpoint(meas: np.ndarray, i: int, leader: int, dpsi_L: float, R_L: np.ndarray, w_L: np.ndarray,
                      p_ref: np.ndarray, v_ref: np.ndarray, psi_ref: float, dpsi_ref: float, L_d: np.ndarray,
                      dL_d: np.ndarray, v_off: np.ndarray, feedforward: bool, mem: np.ndarray, g: np.ndarray,
                      h: float, out: np.ndarray, work: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The formation law for vehicle i, shared by every controller: its desired velocity V_d (leader:
    track P_ref; follower: the exact V_F,d law), the velocity v_base its dV_d/dt filter leaves out,
    and the yaw it follows (psi_d, dpsi_d). v_off: the part of the commanded offset's world velocity
    whose derivative is fed forward (see `formation_step`); the filter leaves it out too. V_d and
    v_base are work[0:3] and work[3:6] (work: at least 15 numbers, overwritten)."""
    lead = meas[leader]
    V_d, v_base, tmp = work[0:3], work[3:6], work[6:15]
    if i == leader:
        leader_position_loop(meas[i], p_ref, v_ref, mem, g, h, out, V_d, tmp)
        for a in range(3):
            v_base[a] = v_ref[a] if feedforward else 0.0
        return V_d, v_base, psi_ref, dpsi_ref
    follower_position_loop(meas[i], lead, R_L, w_L, L_d, dL_d, mem, g, h, out, V_d, tmp)
    for a in range(3):
        v_base[a] = (lead[3 + a] if feedforward else 0.0) - v_off[a]
    return V_d, v_base, lead[8], dpsi_L


@kernel(inline="always")
def feedforward_accel(a_ref: np.ndarray, feedforward: bool, off_accel: np.ndarray, work: np.ndarray) -> np.ndarray:
    """a_base: the reference's acceleration (with feed-forward) less the commanded offset's, as
    work[15:18] (the rest of `position_setpoint`'s scratch)."""
    a_base = work[15:18]
    for a in range(3):
        a_base[a] = (a_ref[a] if feedforward else 0.0) - off_accel[a]
    return a_base


@kernel
def formation_step(meas: np.ndarray, leader: int, p_ref: np.ndarray, v_ref: np.ndarray, a_ref: np.ndarray,
                   psi_ref: float, dpsi_ref: float, L_d: np.ndarray, dL_d: np.ndarray, off_ff: np.ndarray,
                   yaw_only: bool, estimator: int, feedforward: bool, mem: np.ndarray, G: np.ndarray, C: np.ndarray,
                   P: np.ndarray, h: float, out: np.ndarray) -> None:
    """One control update of the whole formation: rows of meas/L_d/off_ff/mem/G/C/P/out are vehicles.

    With feed-forward the leader's reference acceleration enters every vehicle's dV_d/dt directly
    (the followers' desired velocity is the leader's plus a smooth correction). A follower's
    commanded world offset P_L - P_F,d may also move in a known way (the tuned mode's assembly, its
    own reference, fed forward with or without the leader's motion): off_ff[i] holds that motion's
    world velocity (0:3) and its exact derivative (3:6), which enter v_base and a_base with a minus
    sign. Zeros (the paper) change nothing."""
    lead = meas[leader]
    dpsi_L = euler_rates(lead[6:9], lead[9:12])[2]
    R_L, w_L = leader_frame(lead[6:9], lead[9:12], yaw_only)
    work = np.empty(N_WORK)
    for i in range(meas.shape[0]):
        V_d, v_base, psi_d, dpsi_d = position_setpoint(meas, i, leader, dpsi_L, R_L, w_L, p_ref, v_ref, psi_ref,
                                                       dpsi_ref, L_d[i], dL_d[i], off_ff[i, 0:3], feedforward,
                                                       mem[i], G[i], h, out[i], work)
        a_base = feedforward_accel(a_ref, feedforward, off_ff[i, 3:6], work)
        inner_loops(meas[i], V_d, v_base, a_base, psi_d, dpsi_d, estimator, mem[i], G[i], C[i], P[i], h, out[i])


@kernel
def formation_steps(meas: np.ndarray, n_run: int, leader: int, p_ref: np.ndarray, v_ref: np.ndarray,
                    a_ref: np.ndarray, psi_ref: float, dpsi_ref: float, L_d: np.ndarray, dL_d: np.ndarray,
                    off_ff: np.ndarray, yaw_only: bool, estimator: int, feedforward: bool, mem: np.ndarray,
                    G: np.ndarray, C: np.ndarray, P: np.ndarray, h: float, out: np.ndarray) -> None:
    """`formation_step` for runs flown side by side (a batched study): rows r * n_run to (r + 1) * n_run
    are run r's formation, `leader` its index within the run; the same reference for every run."""
    for r0 in range(0, meas.shape[0], n_run):
        r1 = r0 + n_run
        formation_step(meas[r0:r1], leader, p_ref, v_ref, a_ref, psi_ref, dpsi_ref, L_d[r0:r1], dL_d[r0:r1],
                       off_ff[r0:r1], yaw_only, estimator, feedforward, mem[r0:r1], G[r0:r1], C[r0:r1], P[r0:r1],
                       h, out[r0:r1])
