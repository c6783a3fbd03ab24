"""The 6-DOF plant (SPEC 1-3) against closed forms: hover, free fall, torques, the gyroscopic term,
ground contact, drag, RK4 order, Euler accelerations, ENU signs, and the `Plant` system class.

Every expectation here is computed from the SPEC's formulas in the test itself (R(eta), W(eta), rotor
positions, r_c x F), never by calling the code under test a second time.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from sitl_plant.physics.dynamics import (
    EUL,
    N_STATE,
    OMG,
    POS,
    ROT,
    VEL,
    aero_force_torque,
    derivatives,
    euler_accel,
    rk4_step,
    step_fleet_stages,
    true_outputs,
)
from sitl_plant.physics.params import InitialState, VehicleParams, pack_params
from sitl_plant.physics.plant import T_ACCEL, T_EULER_ACCEL, T_FORCE_AERO, T_THRUST, T_TORQUE_AERO, Plant
from sitl_plant.physics.rotors import mix
from sitl_plant.physics.wind import NoWind, PaperWind, WindParams

G = 9.81
TRUE = VehicleParams().varied(1.05, 1.05)
"""The paper's plant: true mass and inertias 1.05 times nominal (Table 1)."""
NO_WIND = np.zeros(3)


def packed(vp: VehicleParams = TRUE) -> np.ndarray:
    return pack_params([vp])[0]


def state(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), eul=(0.0, 0.0, 0.0), omg=(0.0, 0.0, 0.0),
          rot=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    x = np.zeros(N_STATE)
    x[POS:POS + 3] = pos
    x[VEL:VEL + 3] = vel
    x[EUL:EUL + 3] = eul
    x[OMG:OMG + 3] = omg
    x[ROT:ROT + 4] = rot
    return x


def rot_spec(phi: float, th: float, psi: float) -> np.ndarray:
    """SPEC 1, Eq. 1: body to world, ZYX."""
    cf, sf, ct, st, cp, sp = (math.cos(phi), math.sin(phi), math.cos(th), math.sin(th), math.cos(psi),
                              math.sin(psi))
    return np.array([[cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
                     [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
                     [-st, ct * sf, ct * cf]])


def euler_rate_matrix_spec(phi: float, th: float) -> np.ndarray:
    """SPEC 1, Eq. 2: body rates to Euler rates."""
    cf, sf, ct, tt = math.cos(phi), math.sin(phi), math.cos(th), math.tan(th)
    return np.array([[1.0, sf * tt, cf * tt], [0.0, cf, -sf], [0.0, sf / ct, cf / ct]])


def rotor_wrench_spec(w: np.ndarray, vp: VehicleParams) -> tuple[float, np.ndarray]:
    """Thrust and torque from rotor positions (quad-X as PX4 numbers it: 1 FR, 2 RL, 3 FL, 4 RR) as sum
    r_i x F_i, plus the reaction torques (1, 2 counter-clockwise: -z on the body)."""
    d = vp.arm_m / math.sqrt(2.0)
    pos = np.array([[d, -d, 0.0], [-d, d, 0.0], [d, d, 0.0], [-d, -d, 0.0]])
    react = np.array([-1.0, -1.0, 1.0, 1.0])
    f = vp.c_thrust * w**2
    tau = sum(np.cross(pos[i], [0.0, 0.0, f[i]]) for i in range(4))
    tau = tau + np.array([0.0, 0.0, float(np.sum(react * vp.c_rotor_drag * w**2))])
    return float(f.sum()), tau


def hover_rotors(vp: VehicleParams = TRUE, thrust: float | None = None) -> np.ndarray:
    t = vp.mass_kg * G if thrust is None else thrust
    return np.full(4, math.sqrt(t / 4.0 / vp.c_thrust))


def integrate(x: np.ndarray, w: np.ndarray, wind: np.ndarray, p: np.ndarray, h: float, n: int) -> np.ndarray:
    for _ in range(n):
        x = rk4_step(x, w, wind, p, h)
    return x


# --- hover, climb, free fall --------------------------------------------------------------------------


def test_hover_at_true_weight_stays_put_and_nominal_weight_sinks():
    p = packed()
    w = hover_rotors()
    assert np.all(w < TRUE.rotor_speed_max)
    x0 = state(pos=(0.5, -0.3, 1.0), eul=(0.0, 0.0, 0.4), rot=w)
    x = integrate(x0, w, NO_WIND, p, 0.001, 2000)
    assert np.max(np.abs(x[POS:POS + 3] - x0[POS:POS + 3])) < 1e-9
    assert np.max(np.abs(x[VEL:EUL + 3] - x0[VEL:EUL + 3])) < 1e-9
    # The controller's nominal mass is 5 % short: that thrust sinks at g (1 - 1/1.05).
    w_nom = hover_rotors(thrust=VehicleParams().mass_kg * G)
    x = integrate(state(pos=(0.0, 0.0, 10.0), rot=w_nom), w_nom, NO_WIND, p, 0.001, 1000)
    a = G * (1.0 / 1.05 - 1.0)
    assert x[POS + 2] == pytest.approx(10.0 + 0.5 * a * 1.0**2, abs=1e-9)
    assert x[VEL + 2] == pytest.approx(a * 1.0, abs=1e-9)


def test_climb_at_constant_excess_thrust_is_a_parabola():
    p = packed()
    w = hover_rotors(thrust=1.2 * TRUE.mass_kg * G)
    x = integrate(state(pos=(0.0, 0.0, 1.0), rot=w), w, NO_WIND, p, 0.001, 1500)
    a = 0.2 * G
    assert x[POS + 2] == pytest.approx(1.0 + 0.5 * a * 1.5**2, abs=1e-9)
    assert x[VEL + 2] == pytest.approx(a * 1.5, abs=1e-9)
    assert np.max(np.abs(x[POS:POS + 2])) < 1e-12


def test_free_fall_follows_z0_minus_half_g_t2():
    p = packed()
    z0 = 50.0
    w = np.zeros(4)
    x = state(pos=(1.0, 2.0, z0))
    for k in range(1, 3):
        x = integrate(x, w, NO_WIND, p, 0.001, 1000)
        t = float(k)
        assert x[POS + 2] == pytest.approx(z0 - 0.5 * G * t * t, abs=1e-9)
        assert x[VEL + 2] == pytest.approx(-G * t, abs=1e-9)
        assert x[POS] == 1.0 and x[POS + 1] == 2.0
        assert np.all(x[EUL:OMG + 3] == 0.0)


# --- torques --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_pure_body_torque_from_rest_gives_tau_over_inertia(axis):
    p = packed()
    tau = np.zeros(3)
    tau[axis] = (0.15, -0.12, 0.03)[axis]
    thrust = TRUE.mass_kg * G
    w = mix(thrust, tau, p)
    assert np.all((w > 0.0) & (w < TRUE.rotor_speed_max))
    x = state(pos=(0.0, 0.0, 5.0), rot=w)
    dx = derivatives(x, w, NO_WIND, p)
    inertia = np.array([TRUE.ixx_kgm2, TRUE.iyy_kgm2, TRUE.izz_kgm2])
    np.testing.assert_allclose(dx[OMG:OMG + 3], tau / inertia, rtol=0, atol=1e-9)
    # A torque alone does not push: still hovering, no Euler rates yet.
    np.testing.assert_allclose(dx[VEL:VEL + 3], 0.0, atol=1e-9)
    np.testing.assert_allclose(dx[EUL:EUL + 3], 0.0, atol=0.0)
    assert dx[OMG + axis] * tau[axis] > 0.0


def _expected_omega_dot(omega: np.ndarray, w: np.ndarray, vp: VehicleParams) -> np.ndarray:
    inertia = np.diag([vp.ixx_kgm2, vp.iyy_kgm2, vp.izz_kgm2])
    _, tau = rotor_wrench_spec(w, vp)
    omega_r = w[0] + w[1] - w[2] - w[3]
    p_, q_, _r = omega
    tau_gyro = np.array([-vp.rotor_inertia_kgm2 * q_ * omega_r, vp.rotor_inertia_kgm2 * p_ * omega_r, 0.0])
    return np.linalg.solve(inertia, -np.cross(omega, inertia @ omega) + tau + tau_gyro)


def test_gyroscopic_term_has_the_spec_sign():
    w = np.array([31.0, 29.0, 24.0, 20.0])  # Omega_r = 31 + 29 - 24 - 20 = 16
    omega = np.array([1.3, -2.1, 0.7])
    x = state(pos=(0.0, 0.0, 5.0), eul=(0.1, -0.2, 0.3), omg=omega, rot=w)
    no_ir = replace(TRUE, rotor_inertia_kgm2=0.0)
    got = derivatives(x, w, NO_WIND, packed(TRUE))[OMG:OMG + 3]
    got_no_ir = derivatives(x, w, NO_WIND, packed(no_ir))[OMG:OMG + 3]
    np.testing.assert_allclose(got, _expected_omega_dot(omega, w, TRUE), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got_no_ir, _expected_omega_dot(omega, w, no_ir), rtol=1e-12, atol=1e-12)
    # The difference is tau_gyro / I = [-I_r q Omega_r / Ixx, I_r p Omega_r / Iyy, 0], both nonzero.
    ir, om_r = TRUE.rotor_inertia_kgm2, 16.0
    gyro = np.array([-ir * omega[1] * om_r / TRUE.ixx_kgm2, ir * omega[0] * om_r / TRUE.iyy_kgm2, 0.0])
    np.testing.assert_allclose(got - got_no_ir, gyro, rtol=1e-9, atol=1e-14)
    assert gyro[0] > 0.0 and gyro[1] > 0.0  # q < 0, p > 0, Omega_r > 0


def test_rigid_body_coupling_without_torque():
    """Rotors at equal speed with zero net spin and no rotor inertia: only -omega x I omega is left."""
    vp = replace(TRUE, rotor_inertia_kgm2=0.0, izz_kgm2=0.2)
    omega = np.array([0.9, -1.7, 2.3])
    w = np.zeros(4)
    x = state(pos=(0.0, 0.0, 50.0), omg=omega)
    got = derivatives(x, w, NO_WIND, packed(vp))[OMG:OMG + 3]
    i = np.array([vp.ixx_kgm2, vp.iyy_kgm2, vp.izz_kgm2])
    exp = np.array([(i[1] - i[2]) * omega[1] * omega[2] / i[0], (i[2] - i[0]) * omega[0] * omega[2] / i[1],
                    (i[0] - i[1]) * omega[0] * omega[1] / i[2]])
    np.testing.assert_allclose(got, exp, rtol=1e-12)
    assert abs(got[0]) > 1.0 and abs(got[1]) > 1.0


# --- frames: R(eta), W(eta), ENU signs ----------------------------------------------------------------


def test_translational_acceleration_is_r_times_thrust_minus_g():
    rng = np.random.default_rng(3)
    p = packed()
    for _ in range(20):
        eta = rng.uniform([-1.0, -1.0, -math.pi], [1.0, 1.0, math.pi])
        w = rng.uniform(5.0, 35.0, 4)
        thrust, _ = rotor_wrench_spec(w, TRUE)
        x = state(pos=(0.0, 0.0, 10.0), eul=eta, rot=w)
        dx = derivatives(x, w, NO_WIND, p)
        exp = rot_spec(*eta) @ np.array([0.0, 0.0, thrust]) / TRUE.mass_kg - np.array([0.0, 0.0, G])
        np.testing.assert_allclose(dx[VEL:VEL + 3], exp, rtol=1e-12, atol=1e-12)


def test_euler_rates_are_w_times_omega():
    rng = np.random.default_rng(4)
    p = packed()
    for _ in range(20):
        eta = rng.uniform([-1.2, -1.2, -math.pi], [1.2, 1.2, math.pi])
        omega = rng.uniform(-3.0, 3.0, 3)
        dx = derivatives(state(pos=(0.0, 0.0, 10.0), eul=eta, omg=omega), np.zeros(4), NO_WIND, p)
        exp = euler_rate_matrix_spec(eta[0], eta[1]) @ omega
        np.testing.assert_allclose(dx[EUL:EUL + 3], exp, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(dx[POS:POS + 3], 0.0)


def test_enu_signs_of_a_tilted_thrust():
    """From R(eta): the body up axis is R e3 = (cψ sθ cφ + sψ sφ, sψ sθ cφ - cψ sφ, cθ cφ).
    Facing east (yaw 0), positive roll (right-hand about x forward, left side up, bank right) gives
    (0, -sin φ, cos φ): toward -y (south). Positive pitch (about y left: nose down) gives (sin θ, 0, cos θ):
    toward +x, forward. Facing north (yaw pi/2), positive roll pushes toward +x (east, the vehicle's right)."""
    p = packed()
    w = hover_rotors()
    a = TRUE.mass_kg * G / TRUE.mass_kg
    ang = 0.2
    dv = derivatives(state(pos=(0, 0, 5), eul=(ang, 0, 0), rot=w), w, NO_WIND, p)[VEL:VEL + 3]
    np.testing.assert_allclose(dv, [0.0, -a * math.sin(ang), a * math.cos(ang) - G], atol=1e-12)
    assert dv[1] < 0.0
    dv = derivatives(state(pos=(0, 0, 5), eul=(0, ang, 0), rot=w), w, NO_WIND, p)[VEL:VEL + 3]
    np.testing.assert_allclose(dv, [a * math.sin(ang), 0.0, a * math.cos(ang) - G], atol=1e-12)
    assert dv[0] > 0.0
    dv = derivatives(state(pos=(0, 0, 5), eul=(ang, 0, math.pi / 2), rot=w), w, NO_WIND, p)[VEL:VEL + 3]
    np.testing.assert_allclose(dv, [a * math.sin(ang), 0.0, a * math.cos(ang) - G], atol=1e-12)
    # And a positive roll torque makes the roll grow (p > 0, phi' > 0): left side up.
    w = mix(TRUE.mass_kg * G, np.array([0.1, 0.0, 0.0]), p)
    x = integrate(state(pos=(0, 0, 5), rot=w), w, NO_WIND, p, 0.001, 100)
    assert x[EUL] > 0.0 and x[OMG] > 0.0 and x[VEL + 1] < 0.0


# --- ground contact -----------------------------------------------------------------------------------


def test_on_the_ground_below_weight_nothing_moves_even_with_torque_and_wind():
    wind = PaperWind([WindParams(speed_mps=10.0, direction_rad=7 * math.pi / 4)], seed=1)
    init = InitialState(pos_enu_m=(2.0, -1.0, 0.0), yaw_rad=0.7)
    plant = Plant([TRUE], [init], wind=wind)
    plant.set_command(0, 0.9 * TRUE.mass_kg * G, np.array([0.05, -0.05, 0.02]))
    assert plant.applied(0)[0] < TRUE.mass_kg * G
    x0 = plant.state[0].copy()
    plant.step(1000)
    x = plant.state[0]
    assert np.array_equal(x[POS:POS + 3], x0[POS:POS + 3])
    assert np.array_equal(x[EUL:EUL + 3], x0[EUL:EUL + 3])
    assert np.all(x[VEL:VEL + 3] == 0.0) and np.all(x[OMG:OMG + 3] == 0.0)
    assert np.linalg.norm(plant.wind_now[0, :2]) > 9.0
    # Just under the weight still rests; just over it leaves the ground.
    plant.set_command(0, 0.999 * TRUE.mass_kg * G, np.zeros(3))
    plant.step(100)
    assert plant.state[0, POS + 2] == 0.0
    plant.set_command(0, 1.001 * TRUE.mass_kg * G, np.zeros(3))
    plant.step(100)
    assert plant.state[0, POS + 2] > 0.0


def test_nominal_weight_thrust_does_not_lift_the_heavier_true_vehicle():
    plant = Plant([TRUE])
    plant.set_command(0, VehicleParams().mass_kg * G, np.zeros(3))
    plant.step(500)
    assert plant.state[0, POS + 2] == 0.0


def test_lift_off_above_weight_is_a_parabola_from_the_ground():
    plant = Plant([TRUE], [InitialState(pos_enu_m=(1.0, 1.0, 0.0))])
    plant.set_command(0, 1.2 * TRUE.mass_kg * G, np.zeros(3))
    plant.step(1000)
    a = 0.2 * G
    assert plant.state[0, POS + 2] == pytest.approx(0.5 * a * 1.0**2, abs=1e-9)
    assert plant.state[0, VEL + 2] == pytest.approx(a, abs=1e-9)


def test_a_falling_vehicle_lands_and_stops_level():
    p = packed()
    x = state(pos=(3.0, 4.0, 0.5), vel=(0.0, 0.0, -1.0), eul=(0.1, -0.1, 0.2), omg=(0.5, 0.5, 0.5))
    x = integrate(x, np.zeros(4), NO_WIND, p, 0.001, 1500)
    assert x[POS + 2] == 0.0
    assert np.all(x[VEL:VEL + 3] == 0.0) and np.all(x[OMG:OMG + 3] == 0.0)
    assert x[EUL] == 0.0 and x[EUL + 1] == 0.0


# --- drag -----------------------------------------------------------------------------------------------


DRAG = replace(TRUE, area_x_m2=0.05, area_y_m2=0.08)
"""Distinct frontal and lateral areas, so a swapped axis shows."""


def _q(vp: VehicleParams) -> float:
    return 0.5 * vp.air_density_kgm3 * vp.drag_coeff


def test_drag_at_rest_in_a_wind_pushes_along_the_wind():
    p = packed(DRAG)
    q = _q(DRAG)
    x = state(pos=(0.0, 0.0, 5.0))
    f, _ = aero_force_torque(x, np.array([7.0, 0.0, 0.0]), p)
    np.testing.assert_allclose(f, [q * DRAG.area_x_m2 * 49.0, 0.0, 0.0], rtol=1e-12)
    f, _ = aero_force_torque(x, np.array([0.0, -6.0, 0.0]), p)
    np.testing.assert_allclose(f, [0.0, -q * DRAG.area_y_m2 * 36.0, 0.0], rtol=1e-12)
    wind = np.array([4.0, -3.0, 0.0])
    f, _ = aero_force_torque(x, wind, p)
    np.testing.assert_allclose(f, [q * DRAG.area_x_m2 * 16.0, -q * DRAG.area_y_m2 * 9.0, 0.0], rtol=1e-12)
    assert f @ wind > 0.0
    # Facing north, a wind toward north meets the frontal area and pushes north.
    x = state(pos=(0.0, 0.0, 5.0), eul=(0.0, 0.0, math.pi / 2))
    f, _ = aero_force_torque(x, np.array([0.0, 5.0, 0.0]), p)
    np.testing.assert_allclose(f, [0.0, q * DRAG.area_x_m2 * 25.0, 0.0], atol=1e-12)


def test_drag_in_still_air_opposes_the_velocity_in_the_yaw_frame():
    p = packed(DRAG)
    q = _q(DRAG)
    for psi in (0.0, 0.6, -2.4):
        v = np.array([3.0, -2.0, 1.5])
        x = state(pos=(0.0, 0.0, 5.0), vel=v, eul=(0.0, 0.0, psi))
        f, _ = aero_force_torque(x, NO_WIND, p)
        c, s = math.cos(psi), math.sin(psi)
        vb = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1]])
        fb = -q * np.array([DRAG.area_x_m2, DRAG.area_y_m2]) * vb * np.abs(vb)
        exp = np.array([c * fb[0] - s * fb[1], s * fb[0] + c * fb[1], 0.0])  # no vertical area
        np.testing.assert_allclose(f, exp, rtol=1e-12, atol=1e-15)
        assert f @ v < 0.0
    # Apparent wind = own velocity minus wind: moving with the wind feels nothing.
    x = state(pos=(0.0, 0.0, 5.0), vel=(2.0, -1.0, 0.0), eul=(0.0, 0.0, 0.3))
    f, t = aero_force_torque(x, np.array([2.0, -1.0, 0.0]), p)
    assert np.all(np.abs(f) < 1e-15) and np.all(np.abs(t) < 1e-15)


def test_aero_torque_is_rc_cross_f_and_the_spec_components():
    p = packed(DRAG)
    x = state(pos=(0.0, 0.0, 5.0))
    f, t = aero_force_torque(x, np.array([6.0, -4.0, 0.0]), p)
    fx, fy = f[0], f[1]
    # SPEC 3 with r_c = (0.01, 0.01, -0.02), at yaw 0 (force in B = force in W).
    np.testing.assert_allclose(t, [0.02 * fy, -0.02 * fx, 0.01 * fy - 0.01 * fx], rtol=1e-12)
    assert abs(fx) > 0.5 and abs(fy) > 0.5
    # General r_c, yaw, and a vertical drag area: the full cross product in the yaw frame.
    vp = replace(DRAG, area_z_m2=0.03, aero_centre_flu_m=(0.03, -0.02, -0.05))
    psi = 1.1
    x = state(pos=(0.0, 0.0, 5.0), vel=(1.0, 2.0, -3.0), eul=(0.0, 0.0, psi))
    f, t = aero_force_torque(x, np.array([-4.0, 5.0, 1.0]), packed(vp))
    c, s = math.cos(psi), math.sin(psi)
    f_body = np.array([c * f[0] + s * f[1], -s * f[0] + c * f[1], f[2]])
    az = -3.0 - 1.0
    assert f[2] == pytest.approx(-_q(vp) * 0.03 * az * abs(az), rel=1e-12)
    np.testing.assert_allclose(t, np.cross(vp.aero_centre_flu_m, f_body), rtol=1e-12, atol=1e-15)


def test_aero_enters_the_equations_of_motion():
    p = packed(DRAG)
    wind = np.array([6.0, -4.0, 0.0])
    x = state(pos=(0.0, 0.0, 5.0), eul=(0.0, 0.0, 0.5))
    f, t = aero_force_torque(x, wind, p)
    dx = derivatives(x, np.zeros(4), wind, p)
    np.testing.assert_allclose(dx[VEL:VEL + 3], f / DRAG.mass_kg - np.array([0.0, 0.0, G]), rtol=1e-12)
    inertia = np.array([DRAG.ixx_kgm2, DRAG.iyy_kgm2, DRAG.izz_kgm2])
    np.testing.assert_allclose(dx[OMG:OMG + 3], t / inertia, rtol=1e-12)
    assert np.all(np.abs(t) > 1e-3)


# --- integrator -----------------------------------------------------------------------------------------


def test_rk4_converges_at_fourth_order():
    """A tumbling, translating, flying vehicle with unequal rotors and a wind: halving h divides the
    error (against a 32x finer step) by about 2^4."""
    p = packed(replace(TRUE, area_z_m2=0.02))
    x0 = state(pos=(1.0, 2.0, 20.0), vel=(3.0, -2.0, 1.0), eul=(0.3, -0.2, 1.0), omg=(2.5, -3.0, 1.8))
    w = np.array([30.0, 22.0, 27.0, 18.0])
    x0[ROT:ROT + 4] = w
    wind = np.array([6.0, -4.0, 0.5])
    t_end, h = 0.4, 0.02

    def run(step: float) -> np.ndarray:
        return integrate(x0.copy(), w, wind, p, step, round(t_end / step))

    ref = run(h / 32)
    e1 = np.linalg.norm(run(h) - ref)
    e2 = np.linalg.norm(run(h / 2) - ref)
    assert ref[POS + 2] > 1.0  # never touched the ground
    assert np.linalg.norm(ref[EUL:EUL + 3] - x0[EUL:EUL + 3]) > 0.5  # really tumbled
    assert e2 > 1e-10  # well above rounding
    assert 10.0 < e1 / e2 < 22.0, (e1, e2)


def test_euler_accel_matches_a_finite_difference_of_w_omega():
    vp = replace(TRUE, area_z_m2=0.02)
    p = packed(vp)
    w = np.array([30.0, 22.0, 27.0, 18.0])
    wind = np.array([6.0, -4.0, 0.5])
    x = state(pos=(1.0, 2.0, 20.0), vel=(3.0, -2.0, 1.0), eul=(0.3, -0.2, 1.0), omg=(2.5, -3.0, 1.8), rot=w)
    h = 1e-4
    xs = [x]
    for _ in range(600):
        xs.append(rk4_step(xs[-1], w, wind, p, h))
    rates = np.array([euler_rate_matrix_spec(xk[EUL], xk[EUL + 1]) @ xk[OMG:OMG + 3] for xk in xs])
    worst = 0.0
    for k in range(1, len(xs) - 1, 50):
        fd = (rates[k + 1] - rates[k - 1]) / (2 * h)
        got = euler_accel(xs[k], derivatives(xs[k], w, wind, p))
        worst = max(worst, float(np.max(np.abs(got - fd))))
        assert np.max(np.abs(fd)) > 1.0
    assert worst < 1e-5


def test_true_outputs_match_the_model():
    vp = replace(TRUE, area_z_m2=0.02)
    P = pack_params([vp, vp])
    w = np.array([[30.0, 22.0, 27.0, 18.0], [0.0, 0.0, 0.0, 0.0]])
    X = np.array([state(pos=(0, 0, 10), vel=(1, 2, 3), eul=(0.2, -0.3, 0.4), omg=(1, -1, 0.5), rot=w[0]),
                  state(pos=(0, 0, 0))])  # the second rests on the ground
    wind = np.array([[5.0, -2.0, 0.3], [8.0, 0.0, 0.0]])
    out = true_outputs(X, w, wind, P)
    dx = derivatives(X[0], w[0], wind[0], P[0])
    f, t = aero_force_torque(X[0], wind[0], P[0])
    np.testing.assert_allclose(out[0, T_ACCEL:T_ACCEL + 3], dx[VEL:VEL + 3])
    np.testing.assert_allclose(out[0, T_EULER_ACCEL:T_EULER_ACCEL + 3], euler_accel(X[0], dx))
    np.testing.assert_allclose(out[0, T_FORCE_AERO:T_FORCE_AERO + 3], f)
    np.testing.assert_allclose(out[0, T_TORQUE_AERO:T_TORQUE_AERO + 3], t)
    assert out[0, T_THRUST] == pytest.approx(rotor_wrench_spec(w[0], vp)[0], rel=1e-12)
    assert np.all(out[1, T_ACCEL:T_EULER_ACCEL + 3] == 0.0)
    assert out[1, T_FORCE_AERO] > 0.0  # the resting vehicle still feels the wind


# --- Plant ----------------------------------------------------------------------------------------------


def test_plant_reset_and_place():
    inits = [InitialState(pos_enu_m=(0.0, 0.0, 0.0), yaw_rad=0.3), InitialState(pos_enu_m=(2.0, 0.0, 1.0))]
    plant = Plant([TRUE, VehicleParams()], inits)
    assert plant.n == 2 and plant.t_s == 0.0
    assert plant.state[0, EUL + 2] == 0.3 and plant.state[1, POS] == 2.0 and plant.state[1, POS + 2] == 1.0
    plant.set_command(0, 1.5 * TRUE.mass_kg * G, np.zeros(3))
    plant.step(200)
    assert plant.state[0, POS + 2] > 0.0 and plant.state[1, POS + 2] < 1.0  # climbed, fell
    plant.reset()
    assert plant.steps == 0 and plant.t_s == 0.0
    assert np.all(plant.rotor_cmd == 0.0)
    assert plant.state[0, POS + 2] == 0.0 and plant.state[0, EUL + 2] == 0.3 and plant.state[1, POS + 2] == 1.0
    assert np.all(plant.state[:, VEL:VEL + 3] == 0.0)
    # place: vehicle 1 put elsewhere at rest, rotors stopped, and reset goes back there.
    plant.set_command(1, 20.0, np.zeros(3))
    plant.step(50)
    plant.place(1, InitialState(pos_enu_m=(-3.0, 4.0, 2.0), yaw_rad=-1.0, vel_enu_mps=(0.5, 0.0, 0.0)))
    np.testing.assert_array_equal(plant.state[1, POS:POS + 3], [-3.0, 4.0, 2.0])
    np.testing.assert_array_equal(plant.state[1, VEL:VEL + 3], [0.5, 0.0, 0.0])
    np.testing.assert_array_equal(plant.state[1, EUL:EUL + 3], [0.0, 0.0, -1.0])
    assert np.all(plant.state[1, OMG:ROT + 4] == 0.0) and np.all(plant.rotor_cmd[1] == 0.0)
    plant.reset()
    np.testing.assert_array_equal(plant.state[1, POS:POS + 3], [-3.0, 4.0, 2.0])


def test_plant_command_applied_and_saturation():
    plant = Plant([TRUE])
    d = TRUE.arm_m / math.sqrt(2.0)
    hover = TRUE.mass_kg * G
    plant.set_command(0, hover, np.array([0.05, -0.04, 0.01]))
    thrust, tau = plant.applied(0)
    assert thrust == pytest.approx(hover, rel=1e-12)
    np.testing.assert_allclose(tau, [0.05, -0.04, 0.01], atol=1e-12)
    assert plant.saturated_rotors(0) == 0
    # 2 N per rotor and a roll torque of 3 N per rotor: rotors 1, 4 (right) would go negative -> 0,
    # rotors 2, 3 reach 5 N, below the 6.39 N limit.
    plant.set_command(0, 8.0, np.array([4.0 * 3.0 * d, 0.0, 0.0]))
    assert plant.saturated_rotors(0) == 0b1001
    thrust, tau = plant.applied(0)
    assert thrust == pytest.approx(10.0, rel=1e-12)
    np.testing.assert_allclose(tau, [2.0 * 5.0 * d, 0.0, 0.0], rtol=1e-12, atol=1e-12)
    plant.set_command(0, 100.0, np.zeros(3))
    assert plant.saturated_rotors(0) == 0b1111
    assert plant.applied(0)[0] == pytest.approx(TRUE.thrust_max_n, rel=1e-12)
    plant.set_command(0, -5.0, np.zeros(3))
    assert plant.saturated_rotors(0) == 0b1111 and plant.applied(0)[0] == 0.0
    plant.set_command(0, 5.0, np.zeros(3))
    plant.stop_rotors(0)
    assert plant.applied(0)[0] == 0.0


def test_plant_set_commands_is_set_command_per_vehicle():
    plant = Plant([TRUE, VehicleParams(), TRUE])
    roll = 4.0 * 3.0 * TRUE.arm_m / math.sqrt(2.0)  # rotors 1, 4 (right) to zero at 2 N per rotor
    wrenches = np.array([[13.0, 0.05, -0.02, 0.01], [100.0, 0.0, 0.0, 0.0], [8.0, roll, 0.0, 0.0]])
    plant.set_commands(wrenches)
    cmd = plant.rotor_cmd.copy()
    for i, row in enumerate(wrenches):
        plant.set_command(i, row[0], row[1:])
    np.testing.assert_array_equal(cmd, plant.rotor_cmd)
    assert [plant.saturated_rotors(i) for i in range(3)] == [0, 0b1111, 0b1001]


def test_plant_step_advances_time_exactly_and_matches_the_kernel():
    wind = PaperWind([WindParams(speed_mps=5.0, direction_rad=1.0)] * 2, seed=7)
    dt = 0.001
    plant = Plant([TRUE, TRUE], [InitialState((0.0, 0.0, 1.0)), InitialState((3.0, 0.0, 1.0), yaw_rad=1.0)],
                  wind=wind, physics_dt_s=dt)
    for i in range(2):
        plant.set_command(i, TRUE.mass_kg * G, np.array([0.01 * (i + 1), 0.0, 0.0]))
    X = plant.state.copy()
    total = 0
    for n in (1, 7, 250, 1000):
        plant.step(n)
        total += n
        assert plant.steps == total
        assert plant.t_s == total * dt
    assert plant.t_s == pytest.approx(1.258, abs=1e-15)
    # Same as the raw kernel, the wind sampled at each RK4 stage: the step's start, middle and end.
    for k in range(total):
        w = [wind.wind_enu(t, X[:, POS:POS + 3]) for t in (k * dt, k * dt + 0.5 * dt, (k + 1) * dt)]
        step_fleet_stages(X, plant.rotor_cmd, *w, pack_params([TRUE, TRUE]), dt)
    np.testing.assert_array_equal(plant.state, X)
    np.testing.assert_array_equal(plant.wind_now, wind.wind_enu((total - 1) * dt, X[:, POS:POS + 3]))
    # truth() is the model at the current state.
    tr = plant.truth()
    dx = derivatives(plant.state[1], plant.rotor_cmd[1], plant.wind_now[1], plant._P[1])
    np.testing.assert_allclose(tr[1, T_ACCEL:T_ACCEL + 3], dx[VEL:VEL + 3])


def test_plant_rejects_bad_setup():
    with pytest.raises(ValueError):
        Plant([])
    with pytest.raises(ValueError):
        Plant([TRUE], physics_dt_s=0.0)
    with pytest.raises(ValueError):
        Plant([TRUE], [InitialState(), InitialState()])
    with pytest.raises(ValueError):
        InitialState(pos_enu_m=(0.0, 0.0, -1.0))
    assert isinstance(Plant([TRUE]).wind, NoWind)
