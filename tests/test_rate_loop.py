"""The backstepping rate loop's model inversion (Eq. 42-47, 54) with the rotors spinning, against its
closed form, and the nominal model f_bar (Eq. 4) the estimators use. One compiled call each.

The attitude loop is switched off (its gains and filter bandwidth zero in the raw gain row), so the
desired Euler rates are zero and the rate loop's demand is dd = -k e - k0 I_e, e = deta: then

    U2 l = Ixx dd_phi   - theta' psi' (Iyy - Izz) + I_r theta' Omega_r
    U3 l = Iyy dd_theta - phi' psi' (Izz - Ixx)   - I_r phi' Omega_r
    U4   = Izz dd_psi   - phi' theta' (Ixx - Iyy)
"""

from __future__ import annotations

import numpy as np
import pytest

from gcs_formation.control.backstepping import apply_wrench, inner_loops, nominal_accel
from gcs_formation.control.formation import euler_rates
from gcs_formation.control.gains import G_ATT_K, G_ATT_K0, G_RATE_K, G_RATE_K0, G_SIN_W, Gains, pack_gains
from gcs_formation.control.outputs import M_INIT, M_OMR, M_TAU, M_THRUST, N_MEM, N_OUT, O_FBAR, O_SAT, O_TAU
from gcs_formation.control.registry import EST_NONE
from sitl_plant.physics.params import VehicleParams, pack_params
from sitl_plant.physics.rotors import SPIN_SIGN, mix

H = 0.002
# Unequal inertias (every coupling term counts) and a heavy rotor (the gyroscopic term shows).
NOM = VehicleParams(ixx_kgm2=0.07, iyy_kgm2=0.09, izz_kgm2=0.15, rotor_inertia_kgm2=1e-2)
PROW = pack_params([NOM])[0]
K, K0 = np.array([30.0, 25.0, 10.0]), np.array([60.0, 50.0, 10.0])


def _inputs(omega_flu, om_r: float, eta=(0.0, 0.0, 0.4), k=K, k0=K0, tau_prev=(0.0, 0.0, 0.0)):
    """Airborne measurements, gains with the attitude loop off (the rate loop's demand is -k e - k0 I_e)
    and a memory holding the rotors' Omega_r, hover thrust and the previous torque."""
    meas = np.zeros(12)
    meas[2] = 5.0  # airborne: no ground holds
    meas[6:9] = eta
    meas[9:12] = omega_flu
    g = pack_gains(Gains(), leader=True)
    g[G_ATT_K:G_ATT_K + 3] = 0.0
    g[G_ATT_K0:G_ATT_K0 + 3] = 0.0
    g[G_SIN_W] = 0.0
    g[G_RATE_K:G_RATE_K + 3] = k
    g[G_RATE_K0:G_RATE_K0 + 3] = k0
    mem = np.zeros(N_MEM)
    mem[M_OMR] = om_r
    mem[M_THRUST] = NOM.hover_thrust_n
    mem[M_TAU:M_TAU + 3] = tau_prev
    return meas, g, mem


def _run(omega_flu, om_r: float, eta=(0.0, 0.0, 0.4), k=K, k0=K0, tau_prev=(0.0, 0.0, 0.0)):
    meas, g, mem = _inputs(omega_flu, om_r, eta, k, k0, tau_prev)
    out = np.zeros(N_OUT)
    inner_loops(meas, np.zeros(3), np.zeros(3), np.zeros(3), eta[2], 0.0, EST_NONE, mem, g, np.zeros(8), PROW, H, out)
    assert mem[M_INIT] == 1.0
    return meas, mem, out


def _closed_form(deta, om_r, k=K, k0=K0):
    ixx, iyy, izz, ir = NOM.ixx_kgm2, NOM.iyy_kgm2, NOM.izz_kgm2, NOM.rotor_inertia_kgm2
    dd = -k * deta - k0 * deta * H  # first step: the integrals are e h
    return np.array([ixx * dd[0] - deta[1] * deta[2] * (iyy - izz) + ir * deta[1] * om_r,
                     iyy * dd[1] - deta[0] * deta[2] * (izz - ixx) - ir * deta[0] * om_r,
                     izz * dd[2] - deta[0] * deta[1] * (ixx - iyy)])


@pytest.mark.parametrize("omega,om_r", [((0.06, -0.05, 0.02), 30.0), ((-0.05, 0.07, -0.03), -20.0),
                                        ((0.06, -0.05, 0.02), 0.0), ((0.04, 0.03, 0.0), 45.0)])
def test_rate_loop_inversion_with_spinning_rotors(omega, om_r):
    meas, _, out = _run(omega, om_r)
    deta = euler_rates(meas[6:9], meas[9:12])
    assert np.allclose(deta, omega)  # level: the Euler rates are the body rates
    assert out[O_SAT] == 0.0  # small enough that the allocation passes it through
    assert np.allclose(out[O_TAU:O_TAU + 3], _closed_form(deta, om_r), rtol=1e-12, atol=1e-15)


def test_gyroscopic_term_alone():
    """The difference a spinning rotor makes: (I_r theta' Omega_r, -I_r phi' Omega_r, 0)."""
    omega = (0.06, -0.05, 0.02)
    _, _, still = _run(omega, 0.0)
    _, _, spin = _run(omega, 40.0)
    assert still[O_SAT] == spin[O_SAT] == 0.0
    ir = NOM.rotor_inertia_kgm2
    d = spin[O_TAU:O_TAU + 3] - still[O_TAU:O_TAU + 3]
    assert d == pytest.approx([ir * -0.05 * 40.0, -ir * 0.06 * 40.0, 0.0], rel=1e-9, abs=1e-15)
    assert abs(d[0]) > 0.01


def test_rate_gains_enter_as_the_closed_form_says():
    omega = (0.04, -0.05, 0.01)
    for k, k0 in ((K, K0), (K * 2, K0 * 0), (K * 0, K0 * 3)):
        _, _, out = _run(omega, 25.0, k=k, k0=k0)
        assert out[O_SAT] == 0.0
        assert np.allclose(out[O_TAU:O_TAU + 3], _closed_form(np.array(omega), 25.0, k, k0), rtol=1e-12, atol=1e-15)


def test_nominal_accel_is_eq4_with_the_gyroscopic_term():
    meas = np.zeros(12)
    meas[6:9] = (0.1, -0.2, 0.7)
    deta = np.array([0.3, -0.4, 0.5])
    tau = np.array([0.2, -0.1, 0.05])
    thrust, om_r = 15.0, 33.0
    f = nominal_accel(meas, deta, thrust, tau, om_r, PROW)
    phi, th, psi = meas[6:9]
    m, ixx, iyy, izz, ir = NOM.mass_kg, NOM.ixx_kgm2, NOM.iyy_kgm2, NOM.izz_kgm2, NOM.rotor_inertia_kgm2
    c, s = np.cos, np.sin
    want = [(s(psi) * s(phi) + c(psi) * s(th) * c(phi)) * thrust / m,
            (-c(psi) * s(phi) + s(psi) * s(th) * c(phi)) * thrust / m,
            c(th) * c(phi) * thrust / m - NOM.gravity_mps2,
            (deta[1] * deta[2] * (iyy - izz) - ir * deta[1] * om_r + tau[0]) / ixx,
            (deta[0] * deta[2] * (izz - ixx) + ir * deta[0] * om_r + tau[1]) / iyy,
            (deta[0] * deta[1] * (ixx - iyy) + tau[2]) / izz]
    assert np.allclose(f, want, rtol=1e-12, atol=1e-14)


def test_inner_loops_f_bar_uses_the_held_rotor_speed():
    omega = (0.3, -0.2, 0.25)
    meas, _, out = _run(omega, 30.0, tau_prev=(0.01, 0.02, 0.0))
    deta = euler_rates(meas[6:9], meas[9:12])
    want = nominal_accel(meas, deta, NOM.hover_thrust_n, np.array([0.01, 0.02, 0.0]), 30.0, PROW)
    assert np.array_equal(out[O_FBAR:O_FBAR + 6], want)
    ir, ixx = NOM.rotor_inertia_kgm2, NOM.ixx_kgm2
    assert want[3] - nominal_accel(meas, deta, NOM.hover_thrust_n, np.array([0.01, 0.02, 0.0]), 0.0, PROW)[3] \
        == pytest.approx(-ir * deta[1] * 30.0 / ixx)


def test_apply_wrench_stores_the_net_rotor_speed_for_the_next_period():
    mem = np.zeros(N_MEM)
    out = np.zeros(N_OUT)
    tau = np.array([0.1, -0.05, 0.02])
    cut = apply_wrench(NOM.hover_thrust_n, tau, False, mem, PROW, out)
    assert not cut
    w = mix(NOM.hover_thrust_n, tau, PROW)
    assert mem[M_OMR] == pytest.approx(float(SPIN_SIGN @ w), rel=1e-12)
    assert mem[M_OMR] != 0.0  # a yaw torque makes the pairs spin differently
    assert mem[M_THRUST] == pytest.approx(NOM.hover_thrust_n) and np.allclose(mem[M_TAU:M_TAU + 3], tau)
    assert out[0] == mem[M_THRUST] and np.array_equal(out[O_TAU:O_TAU + 3], mem[M_TAU:M_TAU + 3])


def test_yaw_attitude_loop_feeds_the_yaw_rate_loop():
    """With the yaw-angle gains on: psi'_d = psi'_L - k_psi e_psi - k0_psi I_e_psi (e_psi wrapped), and
    U4 = Izz (-(k + k0 h) (psi' - psi'_d)) - phi' theta' (Ixx - Iyy) (rate filter bandwidth 0)."""
    from gcs_formation.control.gains import G_RATE_W
    from gcs_formation.control.outputs import M_IATT

    eta = (0.0, 0.0, 0.31)
    meas = np.zeros(12)
    meas[2] = 5.0
    meas[6:9] = eta
    meas[9:12] = (0.01, -0.02, 0.02)
    g = pack_gains(Gains(), leader=True)
    g[G_ATT_K:G_ATT_K + 2] = 0.0
    g[G_ATT_K0:G_ATT_K0 + 2] = 0.0
    g[G_SIN_W] = 0.0
    g[G_RATE_W] = 0.0
    k_psi, k0_psi = 3.0, 0.5
    g[G_ATT_K + 2], g[G_ATT_K0 + 2] = k_psi, k0_psi
    mem = np.zeros(N_MEM)
    mem[M_OMR] = 20.0
    mem[M_THRUST] = NOM.hover_thrust_n
    mem[M_IATT + 2] = 0.02  # an integral already built up
    out = np.zeros(N_OUT)
    psi_d, dpsi_d = 0.3 + 2 * np.pi, 0.01  # wrapped: the error is 0.01, not 0.01 - 2 pi
    inner_loops(meas, np.zeros(3), np.zeros(3), np.zeros(3), psi_d, dpsi_d, EST_NONE, mem, g, np.zeros(8), PROW, H,
                out)
    assert out[O_SAT] == 0.0
    e_psi = 0.01
    i_psi = 0.02 + e_psi * H
    rd = dpsi_d - k_psi * e_psi - k0_psi * i_psi
    deta = euler_rates(meas[6:9], meas[9:12])
    er = deta[2] - rd
    ixx, iyy, izz = NOM.ixx_kgm2, NOM.iyy_kgm2, NOM.izz_kgm2
    want = izz * (-K[2] * 0 - g[G_RATE_K + 2] * er - g[G_RATE_K0 + 2] * er * H) - deta[0] * deta[1] * (ixx - iyy)
    assert out[O_TAU + 2] == pytest.approx(want, rel=1e-10, abs=1e-14)
    assert mem[M_IATT + 2] == pytest.approx(i_psi, rel=1e-12)


def test_the_estimate_of_the_angular_disturbances_is_subtracted():
    """With the HOSM on, dd = -k e - k0 I_e - xi2 (the roll, pitch and yaw channels' estimates)."""
    from gcs_formation.control.gains import G_L1, G_L2
    from gcs_formation.control.hosm import hosm_step
    from gcs_formation.control.outputs import M_XI
    from gcs_formation.control.registry import EST_HOSM

    omega, om_r, eta = (0.03, -0.02, 0.01), 15.0, (0.0, 0.0, 0.4)
    meas, g, mem = _inputs(omega, om_r, eta)
    deta = euler_rates(meas[6:9], meas[9:12])
    f_bar = nominal_accel(meas, deta, NOM.hover_thrust_n, np.zeros(3), om_r, PROW)
    s = np.concatenate([meas[3:6], deta])
    xi2 = np.array([0.0, 0.0, 0.0, 0.3, -0.2, 0.1])
    xi1 = s - H * (xi2 + f_bar) + np.array([0.0, 0.0, 0.0, 1e-6, -2e-6, 1e-6])  # near the sliding set
    mem[M_XI:M_XI + 12] = np.concatenate([xi1, xi2])
    xi = mem[M_XI:M_XI + 12].copy()
    for j in range(6):
        hosm_step(xi, j, 6, s[j], f_bar[j], g[G_L1 + j], g[G_L2 + j], H)
    out = np.zeros(N_OUT)
    inner_loops(meas, np.zeros(3), np.zeros(3), np.zeros(3), eta[2], 0.0, EST_HOSM, mem, g, np.zeros(8), PROW, H, out)
    assert np.array_equal(mem[M_XI:M_XI + 12], xi)
    dhat = xi[9:12]
    assert np.all(np.abs(dhat) > 0.05)
    inertia = np.array([NOM.ixx_kgm2, NOM.iyy_kgm2, NOM.izz_kgm2])
    want = _closed_form(deta, om_r) - inertia * dhat
    assert out[O_SAT] == 0.0
    assert np.allclose(out[O_TAU:O_TAU + 3], want, rtol=1e-12, atol=1e-15)


def test_each_axis_reads_its_own_rate_filter_and_the_flags_clear():
    """d(rate_d)/dt comes from each axis's own filter state (M_FRATE + 2a); unsaturated, the cut and
    rate-saturation flags read 0 afterwards."""
    from gcs_formation.control.gains import G_RATE_W
    from gcs_formation.control.outputs import M_CUT, M_FRATE, M_RATESAT

    omega = (0.02, -0.03, 0.01)
    meas = np.zeros(12)
    meas[2] = 5.0
    meas[6:9] = (0.0, 0.0, 0.4)
    meas[9:12] = omega
    g = pack_gains(Gains(), leader=True)
    g[G_ATT_K:G_ATT_K + 3] = 0.0
    g[G_ATT_K0:G_ATT_K0 + 3] = 0.0
    g[G_SIN_W] = 0.0
    g[G_RATE_K:G_RATE_K + 3] = K
    g[G_RATE_K0:G_RATE_K0 + 3] = K0
    w = g[G_RATE_W]
    assert w > 0.0
    mem = np.zeros(N_MEM)
    mem[M_INIT] = 1.0  # filters already running: no reset
    mem[M_OMR] = 10.0
    mem[M_THRUST] = NOM.hover_thrust_n
    dy = np.array([0.3, -0.2, 0.1])
    for a in range(3):
        mem[M_FRATE + 2 * a + 1] = dy[a]
    mem[M_RATESAT] = 1.0
    mem[M_CUT] = 0.0
    out = np.zeros(N_OUT)
    inner_loops(meas, np.zeros(3), np.zeros(3), np.zeros(3), 0.4, 0.0, EST_NONE, mem, g, np.zeros(8), PROW, H, out)
    dd_d = dy * (1.0 - 2.0 * w * H)  # y = 0 and rates_d = 0: y'' = -2 w y'
    inertia = np.array([NOM.ixx_kgm2, NOM.iyy_kgm2, NOM.izz_kgm2])
    want = _closed_form(np.array(omega), 10.0) + inertia * dd_d
    assert out[O_SAT] == 0.0
    assert np.allclose(out[O_TAU:O_TAU + 3], want, rtol=1e-12, atol=1e-15)
    assert mem[M_RATESAT] == 0.0 and mem[M_CUT] == 0.0


@pytest.mark.parametrize("resting", [False, True])
def test_apply_wrench_sets_the_cut_flag_only_when_cut_in_flight(resting):
    from gcs_formation.control.outputs import M_CUT

    mem = np.zeros(N_MEM)
    out = np.zeros(N_OUT)
    assert apply_wrench(NOM.hover_thrust_n, np.array([5.0, 0.0, 0.0]), resting, mem, PROW, out)  # beyond reach
    assert mem[M_CUT] == (0.0 if resting else 1.0)
    assert not apply_wrench(NOM.hover_thrust_n, np.zeros(3), resting, mem, PROW, out)
    assert mem[M_CUT] == 0.0


def test_rate_integrators_hold_after_a_cut():
    from gcs_formation.control.outputs import M_CUT

    omega = (0.06, -0.05, 0.02)
    _, _, free = _run(omega, 30.0)
    assert free[O_SAT] == 0.0
    meas = np.zeros(12)
    meas[2] = 5.0
    meas[6:9] = (0.0, 0.0, 0.4)
    meas[9:12] = omega
    g = pack_gains(Gains(), leader=True)
    g[G_ATT_K:G_ATT_K + 3] = 0.0
    g[G_ATT_K0:G_ATT_K0 + 3] = 0.0
    g[G_SIN_W] = 0.0
    g[G_RATE_K:G_RATE_K + 3] = K
    g[G_RATE_K0:G_RATE_K0 + 3] = K0
    mem = np.zeros(N_MEM)
    mem[M_OMR] = 30.0
    mem[M_THRUST] = NOM.hover_thrust_n
    mem[M_CUT] = 1.0  # the last command was cut: the integrators hold (anti-windup)
    out = np.zeros(N_OUT)
    inner_loops(meas, np.zeros(3), np.zeros(3), np.zeros(3), 0.4, 0.0, EST_NONE, mem, g, np.zeros(8), PROW, H, out)
    assert np.allclose(out[O_TAU:O_TAU + 3], _closed_form(np.array(omega), 30.0, K, K0 * 0), rtol=1e-12, atol=1e-15)
