"""The first-order motor lag (P_TAU_M, SPEC 2: an option, off in the paper) pinned to its response.

    dw/dt = (w_cmd - w) / tau_m

Airborne it is integrated by RK4 with the rest of the state (decoupled from it, so one step is the
RK4 polynomial of the linear ODE); resting on the ground the rotors follow the exact exponential."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_plant.physics.dynamics import N_STATE, OMG, POS, ROT, VEL, derivatives, rk4_step
from sitl_plant.physics.params import P_TAU_M, InitialState, VehicleParams, pack_params
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.rotors import wrench

TAU = 0.04
H = 0.001
NOWIND = np.zeros(3)


def _row(tau: float = TAU) -> np.ndarray:
    p = pack_params([VehicleParams(motor_time_constant_s=tau)])[0]
    assert p[P_TAU_M] == tau
    return p


def _rk4_factor(k: float) -> float:
    """One RK4 step of dy/dt = -y / tau multiplies y by this (k = h / tau)."""
    return 1.0 - k + k**2 / 2.0 - k**3 / 6.0 + k**4 / 24.0


def _airborne(w: np.ndarray) -> np.ndarray:
    x = np.zeros(N_STATE)
    x[POS + 2] = 10.0
    x[ROT:ROT + 4] = w
    return x


def test_derivative_of_the_rotor_speed_is_first_order():
    p = _row()
    w = np.array([10.0, 20.0, 25.0, 0.0])
    cmd = np.array([30.0, 20.0, 5.0, 36.0])
    dx = derivatives(_airborne(w), cmd, NOWIND, p)
    assert np.allclose(dx[ROT:ROT + 4], (cmd - w) / TAU, rtol=1e-14, atol=0)
    # Without the lag the state's rotor speeds do not move (rk4_step sets them to the command).
    dx0 = derivatives(_airborne(w), cmd, NOWIND, _row(0.0))
    assert np.array_equal(dx0[ROT:ROT + 4], np.zeros(4))


def test_airborne_step_is_the_rk4_polynomial_of_the_lag():
    p = _row()
    w = np.array([10.0, 20.0, 25.0, 0.0])
    cmd = np.array([30.0, 20.0, 5.0, 36.0])
    for h in (H, 0.004, 0.01):
        out = rk4_step(_airborne(w), cmd, NOWIND, p, h)
        want = cmd + (w - cmd) * _rk4_factor(h / TAU)
        assert np.allclose(out[ROT:ROT + 4], want, rtol=1e-13, atol=1e-12), h


def test_thrust_comes_from_the_lagged_rotor_speeds_not_the_command():
    p = _row()
    hover = math.sqrt(VehicleParams().hover_thrust_n / 4.0 / VehicleParams().c_thrust)
    cmd = np.full(4, hover)
    dx = derivatives(_airborne(np.zeros(4)), cmd, NOWIND, p)
    assert dx[VEL + 2] == pytest.approx(-VehicleParams().gravity_mps2, abs=1e-12)  # not spun up yet: falls
    out = rk4_step(_airborne(np.zeros(4)), cmd, NOWIND, p, H)
    assert out[VEL + 2] < 0.0
    # Without the lag the same command holds it at once.
    out0 = rk4_step(_airborne(np.zeros(4)), cmd, NOWIND, _row(0.0), H)
    assert out0[VEL + 2] == pytest.approx(0.0, abs=1e-9)
    assert np.array_equal(out0[ROT:ROT + 4], cmd)


def test_resting_rotors_follow_the_exact_exponential():
    p = _row()
    x = np.zeros(N_STATE)  # on the ground, at rest
    w = np.array([0.0, 5.0, 10.0, 2.0])
    x[ROT:ROT + 4] = w
    cmd = np.array([20.0, 20.0, 0.0, 15.0])  # below the weight: stays on the ground
    assert wrench(cmd, p)[0] < VehicleParams().hover_thrust_n
    for h in (H, 0.02):
        out = rk4_step(x, cmd, NOWIND, p, h)
        want = w + (cmd - w) * (1.0 - math.exp(-h / TAU))
        assert np.allclose(out[ROT:ROT + 4], want, rtol=1e-14, atol=1e-14), h
        assert out[POS + 2] == 0.0 and np.array_equal(out[VEL:VEL + 3], np.zeros(3))
        assert np.array_equal(out[OMG:OMG + 3], np.zeros(3))
    assert np.array_equal(x[ROT:ROT + 4], w)  # the input row is not written


def test_step_response_reaches_63_percent_after_one_time_constant():
    """Many steps of either branch: the response of a first-order lag, w(t) = w_cmd (1 - exp(-t / tau))."""
    p = _row()
    cmd_air = np.full(4, 20.0)
    x = _airborne(np.zeros(4))
    xg = np.zeros(N_STATE)
    cmd_ground = np.full(4, 15.0)
    n = round(TAU / H)
    for _ in range(n):
        x = rk4_step(x, cmd_air, NOWIND, p, H)
        xg = rk4_step(xg, cmd_ground, NOWIND, p, H)
    assert np.allclose(x[ROT:ROT + 4], 20.0 * (1.0 - math.exp(-1.0)), rtol=1e-7)
    assert np.allclose(xg[ROT:ROT + 4], 15.0 * (1.0 - math.exp(-1.0)), rtol=1e-12)


def test_plant_with_motor_lag_spins_up_and_lifts_off_later():
    lag = VehicleParams(motor_time_constant_s=TAU)
    plant = Plant([lag, VehicleParams()], [InitialState(), InitialState((3.0, 0.0, 0.0))])
    for i in range(2):
        plant.set_command(i, 1.2 * VehicleParams().hover_thrust_n, np.zeros(3))
    cmd = plant.rotor_cmd[0].copy()
    plant.step(1)
    assert np.allclose(plant.state[0, ROT:ROT + 4], cmd * (1.0 - math.exp(-H / TAU)), rtol=1e-12)
    assert np.array_equal(plant.state[1, ROT:ROT + 4], plant.rotor_cmd[1])
    plant.step(round(0.1 / H))
    assert plant.state[1, POS + 2] > plant.state[0, POS + 2] > 0.0  # the lagged one lifts off later
