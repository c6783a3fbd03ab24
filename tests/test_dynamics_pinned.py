"""The plant's derivative (SPEC 2, Eq. 3) against an independent transcription of the equations, at
random states, with wind, unequal inertias, a spinning rotor and vertical drag: every term counts.
Plus the RK4 step's combination and ground handling. Pure function calls: fast."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_plant.physics.dynamics import EUL, N_STATE, OMG, POS, ROT, VEL, aero_force_torque, derivatives, rk4_step
from sitl_plant.physics.params import VehicleParams, pack_params

PAR = VehicleParams(ixx_kgm2=0.07, iyy_kgm2=0.09, izz_kgm2=0.15, rotor_inertia_kgm2=2e-3, area_z_m2=0.03,
                    aero_centre_flu_m=(0.02, -0.015, -0.03), motor_time_constant_s=0.03, mass_kg=1.4)
PROW = pack_params([PAR])[0]
D = PAR.arm_m / math.sqrt(2.0)


def _rot(phi: float, th: float, psi: float) -> np.ndarray:
    c, s = math.cos, math.sin
    rz = np.array([[c(psi), -s(psi), 0], [s(psi), c(psi), 0], [0, 0, 1]])
    ry = np.array([[c(th), 0, s(th)], [0, 1, 0], [-s(th), 0, c(th)]])
    rx = np.array([[1, 0, 0], [0, c(phi), -s(phi)], [0, s(phi), c(phi)]])
    return rz @ ry @ rx


def _reference(x: np.ndarray, w_cmd: np.ndarray, wind: np.ndarray) -> np.ndarray:
    p = PAR
    phi, th, psi = x[EUL:EUL + 3]
    om = x[OMG:OMG + 3]
    w = x[ROT:ROT + 4]
    f = p.c_thrust * w**2
    T = f.sum()
    # X configuration numbered as PX4 and ArduPilot do: rotor 1 front-right (FLU (+D, -D)), 2 rear-left
    # (-D, +D), 3 front-left (+D, +D), 4 rear-right (-D, -D); 1 and 2 turn counter-clockwise seen from
    # above, so their reaction torques turn the body clockwise. tau = r x (0, 0, f): (y f, -x f).
    tau = np.array([D * (-f[0] + f[1] + f[2] - f[3]), D * (-f[0] + f[1] - f[2] + f[3]),
                    p.c_rotor_drag * (-w[0] ** 2 - w[1] ** 2 + w[2] ** 2 + w[3] ** 2)])
    # Drag on the apparent wind in the yaw frame (horizontal) and vertically.
    va = x[VEL:VEL + 3] - wind
    cy, sy = math.cos(psi), math.sin(psi)
    ax, ay = cy * va[0] + sy * va[1], -sy * va[0] + cy * va[1]
    q = 0.5 * p.air_density_kgm3 * p.drag_coeff
    fyaw = np.array([-q * p.area_x_m2 * ax * abs(ax), -q * p.area_y_m2 * ay * abs(ay),
                     -q * p.area_z_m2 * va[2] * abs(va[2])])
    f_aero = np.array([cy * fyaw[0] - sy * fyaw[1], sy * fyaw[0] + cy * fyaw[1], fyaw[2]])
    t_aero = np.cross(np.array(p.aero_centre_flu_m), fyaw)
    inertia = np.array([p.ixx_kgm2, p.iyy_kgm2, p.izz_kgm2])
    om_r = w[0] + w[1] - w[2] - w[3]  # the counter-clockwise rotors count positive
    tau_gyro = -p.rotor_inertia_kgm2 * np.cross(om, [0.0, 0.0, om_r])
    dx = np.zeros(N_STATE)
    dx[POS:POS + 3] = x[VEL:VEL + 3]
    dx[VEL:VEL + 3] = _rot(phi, th, psi) @ [0.0, 0.0, T] / p.mass_kg - [0.0, 0.0, p.gravity_mps2] + f_aero / p.mass_kg
    W = np.array([[1, math.sin(phi) * math.tan(th), math.cos(phi) * math.tan(th)],
                  [0, math.cos(phi), -math.sin(phi)],
                  [0, math.sin(phi) / math.cos(th), math.cos(phi) / math.cos(th)]])
    dx[EUL:EUL + 3] = W @ om
    dx[OMG:OMG + 3] = (-np.cross(om, inertia * om) + tau + tau_gyro + t_aero) / inertia
    dx[ROT:ROT + 4] = (w_cmd - w) / p.motor_time_constant_s
    return dx


def _random_state(rng: np.random.Generator) -> np.ndarray:
    x = np.zeros(N_STATE)
    x[POS:POS + 3] = rng.uniform(-5, 5, 3) + np.array([0.0, 0.0, 10.0])
    x[VEL:VEL + 3] = rng.uniform(-4, 4, 3)
    x[EUL:EUL + 3] = rng.uniform(-0.7, 0.7, 3) * np.array([1.0, 1.0, 4.0])
    x[OMG:OMG + 3] = rng.uniform(-2, 2, 3)
    x[ROT:ROT + 4] = rng.uniform(5, 36, 4)
    return x


def test_derivatives_equal_eq3_term_by_term():
    rng = np.random.default_rng(7)
    for _ in range(50):
        x = _random_state(rng)
        w_cmd = rng.uniform(0, 36, 4)
        wind = rng.uniform(-8, 8, 3)
        got = derivatives(x, w_cmd, wind, PROW)
        want = _reference(x, w_cmd, wind)
        assert np.allclose(got, want, rtol=1e-11, atol=1e-11), np.abs(got - want).max()


def test_aero_force_and_torque():
    rng = np.random.default_rng(8)
    for _ in range(20):
        x = _random_state(rng)
        wind = rng.uniform(-8, 8, 3)
        f, t = aero_force_torque(x, wind, PROW)
        want = _reference(x, np.zeros(4), wind)
        base = _reference(x, np.zeros(4), x[VEL:VEL + 3])  # no apparent wind: no drag
        assert np.allclose(f / PAR.mass_kg, want[VEL:VEL + 3] - base[VEL:VEL + 3], rtol=1e-10, atol=1e-12)
        inertia = np.array([PAR.ixx_kgm2, PAR.iyy_kgm2, PAR.izz_kgm2])
        assert np.allclose(t / inertia, want[OMG:OMG + 3] - base[OMG:OMG + 3], rtol=1e-10, atol=1e-12)


def test_rk4_step_airborne_is_the_classical_combination():
    rng = np.random.default_rng(9)
    x = _random_state(rng)
    w_cmd, wind, h = rng.uniform(0, 36, 4), rng.uniform(-5, 5, 3), 0.004

    def f(y):
        return _reference(y, w_cmd, wind)

    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    want = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert np.allclose(rk4_step(x, w_cmd, wind, PROW, h), want, rtol=1e-11, atol=1e-12)


def test_rk4_step_without_lag_uses_the_command_as_rotor_speed():
    rng = np.random.default_rng(10)
    x = _random_state(rng)
    p0 = pack_params([VehicleParams()])[0]
    w_cmd = rng.uniform(0, 36, 4)
    out = rk4_step(x, w_cmd, np.zeros(3), p0, 0.001)
    assert np.array_equal(out[ROT:ROT + 4], w_cmd)
    x2 = x.copy()
    x2[ROT:ROT + 4] = w_cmd
    assert np.array_equal(out, rk4_step(x2, w_cmd, np.zeros(3), p0, 0.001))


def test_touchdown_settles_level_on_the_ground():
    x = np.zeros(N_STATE)
    x[POS + 2] = 0.001
    x[VEL:VEL + 3] = (1.0, -0.5, -2.0)
    x[EUL:EUL + 3] = (0.1, -0.1, 0.5)
    x[OMG:OMG + 3] = (0.3, 0.2, 0.1)
    p0 = pack_params([VehicleParams()])[0]
    out = rk4_step(x, np.zeros(4), np.zeros(3), p0, 0.001)
    assert out[POS + 2] == 0.0 and np.array_equal(out[VEL:VEL + 3], np.zeros(3))
    assert out[EUL] == 0.0 and out[EUL + 1] == 0.0 and out[EUL + 2] == pytest.approx(0.5, abs=1e-3)
    assert np.array_equal(out[OMG:OMG + 3], np.zeros(3))
    assert out[POS] == pytest.approx(0.001, abs=1e-6)  # x moved with its velocity before touching down
