"""A cascaded PID formation controller in the style of PX4's multicopter stack, compiled with numba.

Below the shared formation law (`backstepping.position_setpoint`: the leader tracks P_ref, the
followers get the exact V_F,d desired velocity) every vehicle runs:

    velocity PID, world (mc_pos_control):   a_sp = dV_d/dt + Kp e_v + Ki int(e_v) - Kd dv/dt
    thrust vector and attitude set-point:   body z along a_sp + g (tilt limited), collective thrust
                                            with vertical priority m (a_z + g) / cos(tilt), yaw psi_d
    attitude P on the quaternion error (mc_att_control): reduced attitude first, yaw weighted,
                                            yaw-rate feed-forward, rate limits
    body-rate PID (mc_rate_control):        tau = J (Kp e_w + Ki int(e_w) - Kd dw/dt)
    prioritised allocation (`sitl_plant.rotors.allocate`), as the backstepping

The reference enters by feed-forward: the reference (or leader) velocity inside V_d and the filtered
dV_d/dt as acceleration set-point, as PX4 feeds its trajectory set-points forward. It knows only the
nominal mass and inertia, and it has no model inversion and no disturbance estimator: xi1 is the
measured state and xi2 zero, as for the backstepping without estimation. The output has the
`outputs.O_*` layout; f_bar is still the nominal model's acceleration (so that the true delta
can be recorded and judged).
"""

from __future__ import annotations

import math

import numpy as np

from gcs_formation.control.backstepping import (
    N_WORK,
    apply_wrench,
    feedforward_accel,
    is_resting,
    limit_horizontal,
    nominal_accel,
    position_setpoint,
)
from gcs_formation.control.filters import filter2_reset, filter2_step
from gcs_formation.control.formation import euler_rates, leader_frame
from gcs_formation.control.gains import G_AMAX, G_FZMIN, G_RAMP, G_TILT, G_TMAX, G_TMIN, G_VD_W
from gcs_formation.control.kernels import clamp as _clamp
from gcs_formation.control.kernels import copy_into, fill
from gcs_formation.control.kernels import integrate as _integrate
from gcs_formation.control.kernels import saturated_before as _saturated_before
from gcs_formation.control.outputs import (
    M_CUT,
    M_FVD,
    M_INIT,
    M_IRATE,
    M_IVEL,
    M_OMR,
    M_RATESAT,
    M_TAU,
    M_THRSAT,
    M_THRUST,
    M_TILTSAT,
    O_FBAR,
    O_REST,
    O_SAT,
    O_SIN_D,
    O_VD,
    O_XI1,
    O_XI2,
)
from gcs_formation.control.outputs import N_MEM as N_MEM_BACKSTEPPING
from gcs_formation.control.registry import (
    C_ATT_P,
    C_RATE_D,
    C_RATE_DW,
    C_RATE_I,
    C_RATE_IMAX,
    C_RATE_MAX,
    C_RATE_P,
    C_VEL_D,
    C_VEL_DW,
    C_VEL_I,
    C_VEL_P,
    C_YAW_W,
)
from mavlink_dialect.compiled import kernel
from sitl_plant.physics.params import P_CT, P_G, P_IXX, P_IYY, P_IZZ, P_MASS, P_WMAX

# Memory beyond the backstepping's layout (whose integrator, dV_d-filter and held-input slots it shares).
M_FVEL = N_MEM_BACKSTEPPING          # derivative filters of the measured velocity (3 x 2)
M_FOMEGA = N_MEM_BACKSTEPPING + 6    # and of the body rates (3 x 2)
N_MEM = N_MEM_BACKSTEPPING + 12


# Quaternions (w, x, y, z), body to world, Hamilton product.
@kernel
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                     a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                     a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                     a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]])


@kernel
def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


@kernel
def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Same rotation as `formation.rotation_zyx` (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


@kernel
def quat_from_dcm(R: np.ndarray) -> np.ndarray:
    """Shepperd's method: numerically safe for every rotation."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    q = np.empty(4)
    if tr > 0.0:
        t = math.sqrt(tr + 1.0) * 2.0
        q[0], q[1], q[2], q[3] = 0.25 * t, (R[2, 1] - R[1, 2]) / t, (R[0, 2] - R[2, 0]) / t, (R[1, 0] - R[0, 1]) / t
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        t = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        q[0], q[1], q[2], q[3] = (R[2, 1] - R[1, 2]) / t, 0.25 * t, (R[0, 1] + R[1, 0]) / t, (R[0, 2] + R[2, 0]) / t
    elif R[1, 1] > R[2, 2]:
        t = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        q[0], q[1], q[2], q[3] = (R[0, 2] - R[2, 0]) / t, (R[0, 1] + R[1, 0]) / t, 0.25 * t, (R[1, 2] + R[2, 1]) / t
    else:
        t = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        q[0], q[1], q[2], q[3] = (R[1, 0] - R[0, 1]) / t, (R[0, 2] + R[2, 0]) / t, (R[1, 2] + R[2, 1]) / t, 0.25 * t
    return q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)


@kernel
def dcm_z(q: np.ndarray) -> np.ndarray:
    """Third column of R(q): the body z axis in the world frame."""
    return np.array([2.0 * (q[1] * q[3] + q[0] * q[2]), 2.0 * (q[2] * q[3] - q[0] * q[1]),
                     q[0] ** 2 - q[1] ** 2 - q[2] ** 2 + q[3] ** 2])


@kernel
def quat_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The shortest rotation taking direction u to direction v (PX4's Quaternion(src, dst))."""
    cr = np.cross(u, v)
    dt = u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
    q = np.empty(4)
    if math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < 1e-5 and dt < 0.0:
        # Opposite directions: half a turn about any axis normal to u.
        a = np.abs(u)
        axis = np.zeros(3)
        axis[0 if a[0] <= a[1] and a[0] <= a[2] else (1 if a[1] <= a[2] else 2)] = 1.0
        n = np.cross(u, axis)
        q[0], q[1], q[2], q[3] = 0.0, n[0], n[1], n[2]
    else:
        q[0] = dt + math.sqrt((u[0] ** 2 + u[1] ** 2 + u[2] ** 2) * (v[0] ** 2 + v[1] ** 2 + v[2] ** 2))
        q[1], q[2], q[3] = cr[0], cr[1], cr[2]
    return q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)


@kernel
def attitude_setpoint(body_z: np.ndarray, yaw: float) -> np.ndarray:
    """R_d with third column body_z (unit) and the heading yaw (PX4's bodyzToAttitude), ENU/FLU."""
    y_c = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    bx = np.cross(y_c, body_z)
    n = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    if n < 1e-6:  # body z horizontal: any heading will do
        bx = np.array([0.0, 0.0, 1.0])
    else:
        bx /= n
    by = np.cross(body_z, bx)
    R = np.empty((3, 3))
    R[:, 0], R[:, 1], R[:, 2] = bx, by, body_z
    return R


@kernel
def attitude_rates(q: np.ndarray, qd: np.ndarray, k: np.ndarray, yaw_w: float, yawspeed: float,
                   rate_max: np.ndarray) -> tuple[np.ndarray, bool]:
    """PX4's quaternion attitude controller: correct the thrust axis first, the yaw with weight yaw_w,
    rate set-point P x error (body FLU) plus the yaw-rate feed-forward, limited per axis."""
    e_z, e_zd = dcm_z(q), dcm_z(qd)
    qd_red = quat_between(e_z, e_zd)
    # Thrust axes opposite: the full attitude at once; otherwise the reduced attitude in the world frame.
    opposite = abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5
    qd_red = qd.copy() if opposite else quat_mul(qd_red, q)
    q_mix = quat_mul(quat_conj(qd_red), qd)
    if q_mix[0] < 0.0:
        q_mix = -q_mix
    qm0 = min(max(q_mix[0], -1.0), 1.0)
    qm3 = min(max(q_mix[3], -1.0), 1.0)
    qd_w = quat_mul(qd_red, np.array([math.cos(yaw_w * math.acos(qm0)), 0.0, 0.0,
                                      math.sin(yaw_w * math.asin(qm3))]))
    qe = quat_mul(quat_conj(q), qd_w)
    if qe[0] < 0.0:
        qe = -qe
    zb = dcm_z(quat_conj(q))  # the world z axis in the body frame
    rates = np.empty(3)
    sat = False
    for a in range(3):
        gain = k[a] / yaw_w if a == 2 else k[a]  # PX4 rescales the yaw gain by its weight
        rates[a], s = _clamp(2.0 * qe[1 + a] * gain + zb[a] * yawspeed, -rate_max[a], rate_max[a])
        sat = sat or s
    return rates, sat


@kernel
def pid_inner_loops(meas: np.ndarray, V_d: np.ndarray, v_base: np.ndarray, a_base: np.ndarray, psi_d: float,
                    dpsi_d: float, mem: np.ndarray, g: np.ndarray, c: np.ndarray, p: np.ndarray, h: float,
                    out: np.ndarray) -> None:
    """Velocity PID, thrust vector, attitude P, rate PID and allocation for one vehicle."""
    vel, eta, omega = meas[3:6], meas[6:9], meas[9:12]
    deta = euler_rates(eta, omega)
    resting = is_resting(meas)
    if mem[M_INIT] < 0.5:
        for a in range(3):
            filter2_reset(mem, M_FVD + 2 * a, V_d[a] - v_base[a])
            filter2_reset(mem, M_FVEL + 2 * a, vel[a])
            filter2_reset(mem, M_FOMEGA + 2 * a, omega[a])
        mem[M_INIT] = 1.0
    # Not used by the law: kept so that the record's true delta means what it means for the others.
    f_bar = nominal_accel(meas, deta, mem[M_THRUST], mem[M_TAU:M_TAU + 3], mem[M_OMR], p)
    sat_before = _saturated_before(mem)

    # Velocity PID with the acceleration feed-forward dV_d/dt (as the backstepping builds it).
    grav = p[P_G]
    acc = np.empty(3)
    for a in range(3):
        ff = a_base[a] + filter2_step(mem, M_FVD + 2 * a, V_d[a] - v_base[a], g[G_VD_W], h)
        dv = filter2_step(mem, M_FVEL + 2 * a, vel[a], c[C_VEL_DW], h)
        ev = V_d[a] - vel[a]
        # The ground rules of the backstepping (SPEC 5a): integrators hold at rest, except the optional
        # upward thrust ramp.
        ramp = resting and a == 2 and ev > 0.0 and g[G_RAMP] > 0.0 and c[C_VEL_I + a] > 0.0
        iev = _integrate(mem, M_IVEL + a, g[G_RAMP] / c[C_VEL_I + a] if ramp else ev, h,
                         (resting and not ramp) or sat_before)
        acc[a] = ff + c[C_VEL_P + a] * ev + c[C_VEL_I + a] * iev - c[C_VEL_D + a] * dv

    # Thrust vector: body z along a_sp + g, tilt limited; collective thrust with vertical priority.
    m = p[P_MASS]
    full = 4.0 * p[P_CT] * p[P_WMAX] ** 2
    acc_sat = limit_horizontal(acc, g[G_AMAX])
    fz = max(acc[2] + grav, g[G_FZMIN] * grav)
    bz = np.array([acc[0], acc[1], fz])
    bz /= math.sqrt(bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2)
    tilt_sat = bz[2] < math.cos(g[G_TILT])
    if tilt_sat:
        s_h = math.sqrt(bz[0] ** 2 + bz[1] ** 2)
        bz[0] *= math.sin(g[G_TILT]) / s_h
        bz[1] *= math.sin(g[G_TILT]) / s_h
        bz[2] = math.cos(g[G_TILT])
    if resting:
        bz[0], bz[1], bz[2] = 0.0, 0.0, 1.0
    u1, thr_sat = _clamp(m * fz / bz[2], g[G_TMIN] * full, g[G_TMAX] * full)
    R_d = attitude_setpoint(bz, psi_d)
    mem[M_TILTSAT] = 1.0 if (tilt_sat or acc_sat) and not resting else 0.0
    mem[M_THRSAT] = 1.0 if thr_sat and not resting else 0.0

    # Attitude P (quaternion error), then the body-rate PID in angular-acceleration units.
    q = quat_from_euler(eta[0], eta[1], eta[2])
    rates_d, rate_sat = attitude_rates(q, quat_from_dcm(R_d), c[C_ATT_P:C_ATT_P + 3], c[C_YAW_W], dpsi_d,
                                       c[C_RATE_MAX:C_RATE_MAX + 3])
    mem[M_RATESAT] = 1.0 if rate_sat and not resting else 0.0
    inertia = (p[P_IXX], p[P_IYY], p[P_IZZ])
    tau = np.empty(3)
    for a in range(3):
        dw = filter2_step(mem, M_FOMEGA + 2 * a, omega[a], c[C_RATE_DW], h)
        er = rates_d[a] - omega[a]
        ier = _integrate(mem, M_IRATE + a, c[C_RATE_I + a] * er, h, resting or mem[M_CUT] > 0.5)
        ier, _ = _clamp(ier, -c[C_RATE_IMAX + a], c[C_RATE_IMAX + a])
        mem[M_IRATE + a] = ier
        tau[a] = inertia[a] * (c[C_RATE_P + a] * er + ier - c[C_RATE_D + a] * dw)

    cut = apply_wrench(u1, tau, resting, mem, p, out)
    copy_into(out, O_XI1, vel, 0, 3)
    copy_into(out, O_XI1 + 3, deta, 0, 3)
    fill(out, O_XI2, 6, 0.0)
    copy_into(out, O_FBAR, f_bar, 0, 6)
    copy_into(out, O_VD, V_d, 0, 3)
    out[O_SIN_D] = R_d[2, 1] / math.sqrt(R_d[2, 1] ** 2 + R_d[2, 2] ** 2)  # sin(roll_d)
    out[O_SIN_D + 1] = -R_d[2, 0]  # sin(pitch_d)
    out[O_SAT] = 1.0 if (cut or thr_sat or tilt_sat or acc_sat) and not resting else 0.0
    out[O_REST] = 1.0 if resting else 0.0


@kernel
def formation_step(meas: np.ndarray, leader: int, p_ref: np.ndarray, v_ref: np.ndarray, a_ref: np.ndarray,
                   psi_ref: float, dpsi_ref: float, L_d: np.ndarray, dL_d: np.ndarray, off_ff: np.ndarray,
                   yaw_only: bool, estimator: int, feedforward: bool, mem: np.ndarray, G: np.ndarray, C: np.ndarray,
                   P: np.ndarray, h: float, out: np.ndarray) -> None:
    """`backstepping.formation_step` with the PID cascade below the same formation law (estimator unused)."""
    lead = meas[leader]
    dpsi_L = euler_rates(lead[6:9], lead[9:12])[2]
    R_L, w_L = leader_frame(lead[6:9], lead[9:12], yaw_only)
    work = np.empty(N_WORK)
    for i in range(meas.shape[0]):
        V_d, v_base, psi_d, dpsi_d = position_setpoint(meas, i, leader, dpsi_L, R_L, w_L, p_ref, v_ref, psi_ref,
                                                       dpsi_ref, L_d[i], dL_d[i], off_ff[i, 0:3], feedforward,
                                                       mem[i], G[i], h, out[i], work)
        a_base = feedforward_accel(a_ref, feedforward, off_ff[i, 3:6], work)
        pid_inner_loops(meas[i], V_d, v_base, a_base, psi_d, dpsi_d, mem[i], G[i], C[i], P[i], h, out[i])


@kernel
def formation_steps(meas: np.ndarray, n_run: int, leader: int, p_ref: np.ndarray, v_ref: np.ndarray,
                    a_ref: np.ndarray, psi_ref: float, dpsi_ref: float, L_d: np.ndarray, dL_d: np.ndarray,
                    off_ff: np.ndarray, yaw_only: bool, estimator: int, feedforward: bool, mem: np.ndarray,
                    G: np.ndarray, C: np.ndarray, P: np.ndarray, h: float, out: np.ndarray) -> None:
    """`backstepping.formation_steps` for this law."""
    for r0 in range(0, meas.shape[0], n_run):
        r1 = r0 + n_run
        formation_step(meas[r0:r1], leader, p_ref, v_ref, a_ref, psi_ref, dpsi_ref, L_d[r0:r1], dL_d[r0:r1],
                       off_ff[r0:r1], yaw_only, estimator, feedforward, mem[r0:r1], G[r0:r1], C[r0:r1], P[r0:r1],
                       h, out[r0:r1])
