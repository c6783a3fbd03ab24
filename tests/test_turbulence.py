"""Dryden turbulence against MIL-F-8785C's low-altitude form, the vertical wind made real, and the wind
sampled at each RK4 stage."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import welch

from gcs_formation.log.metrics import summarize
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate
from sitl_plant.physics.dynamics import N_STATE, POS, ROT, VEL, rk4_stages
from sitl_plant.physics.params import VehicleParams, pack_params
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.turbulence import FT_M, SAMPLE_S, DrydenTurbulence, dryden_psd, dryden_scales
from sitl_plant.physics.wind import PaperWind, PureWind, WindParams

PAPER = load_scenario("paper")


def test_scales_are_the_specifications():
    s = dryden_scales(5.0, 10.0)
    h = 10.0 / FT_M  # 32.8 ft
    k = 0.177 + 0.000823 * h
    assert s.sigma_w == pytest.approx(0.5) and s.sigma_u == s.sigma_v == pytest.approx(0.5 / k**0.4)
    assert s.length_w_m == pytest.approx(10.0) and s.length_u_m == s.length_v_m == pytest.approx(h / k**1.2 * FT_M)
    assert s.speed_mps == 5.0 and dryden_scales(0.2, 10.0).speed_mps == 1.0  # Taylor's floor
    assert dryden_scales(5.0, 1.0).length_w_m == pytest.approx(10 * FT_M)  # clamped to 10 ft .. 1000 ft
    assert dryden_scales(5.0, 1e4).length_w_m == pytest.approx(1000 * FT_M)
    # The one-sided PSDs integrate to the variances.
    w = np.linspace(0.0, 2000.0, 2_000_001)
    for axis, sigma in (("u", s.sigma_u), ("v", s.sigma_v), ("w", s.sigma_w)):
        assert np.trapezoid(dryden_psd(axis, w, s), w) == pytest.approx(sigma**2, rel=2e-3)


def test_ten_minutes_of_turbulence_have_the_specified_spectra():
    """8 vehicles, 10 minutes each: the measured PSD (Welch, averaged over the vehicles) within 10 % of
    the transfer functions' in every octave from 1 to 32 rad/s (a quadrotor's position to attitude band)."""
    n_vehicles, n = 8, round(600.0 / SAMPLE_S)
    d = DrydenTurbulence([5.0] * n_vehicles, [10.0] * n_vehicles, [0.0] * n_vehicles, seed=0,
                         keys=list(range(n_vehicles)))
    t = np.arange(n) * SAMPLE_S
    samples = np.stack([d.add_to(float(ti), np.zeros((n_vehicles, 3))) for ti in t[:: n // 50]])  # sparse queries
    table = d._table[:, :n]  # the samples the queries interpolate
    np.testing.assert_allclose(samples, np.transpose(table[:, :: n // 50][:, : len(samples)], (1, 0, 2)),
                               atol=1e-12)
    scales = d.scales[0]
    for j, axis in enumerate("uvw"):
        f, p = welch(table[:, :, j], fs=1.0 / SAMPLE_S, nperseg=4096, axis=-1)
        omega, psd = 2.0 * np.pi * f, p.mean(axis=0) / (2.0 * np.pi)  # per Hz -> per rad/s
        want = dryden_psd(axis, omega, scales)
        for lo in (1.0, 2.0, 4.0, 8.0, 16.0):
            band = (omega >= lo) & (omega < 2.0 * lo)
            ratio = psd[band].mean() / want[band].mean()
            assert abs(ratio - 1.0) < 0.10, (axis, lo, ratio)
        assert table[:, :, j].std() == pytest.approx(getattr(scales, f"sigma_{axis}"), rel=0.15)


def test_turbulence_is_a_pure_function_of_seed_key_and_time():
    kw = dict(w20_mps=[4.0, 4.0], altitude_m=[20.0, 20.0], direction_rad=[0.3, 2.0], seed=7)
    a, b = DrydenTurbulence(keys=[1, 2], **kw), DrydenTurbulence(keys=[1, 2], **kw)
    times = [0.0, 0.005, 3.3, 41.0, 0.2]
    fwd = [a.add_to(t, np.zeros((2, 3))).copy() for t in times]
    back = [b.add_to(t, np.zeros((2, 3))).copy() for t in reversed(times)][::-1]
    np.testing.assert_array_equal(np.array(fwd), np.array(back))
    other = DrydenTurbulence(keys=[1, 3], **kw).add_to(3.3, np.zeros((2, 3)))
    np.testing.assert_array_equal(other[0], fwd[2][0])  # a vehicle's air is its own key's
    assert not np.array_equal(other[1], fwd[2][1])
    # u along the mean wind, v to its left, w up: turned by the mean direction.
    c = DrydenTurbulence([4.0], [20.0], [np.pi / 2], seed=7, keys=[1]).add_to(3.3, np.zeros((1, 3)))
    e = DrydenTurbulence([4.0], [20.0], [0.0], seed=7, keys=[1]).add_to(3.3, np.zeros((1, 3)))
    np.testing.assert_allclose(c[0], [-e[0, 1], e[0, 0], e[0, 2]], atol=1e-12)


def test_paper_wind_without_turbulence_is_unchanged_and_with_it_adds_it():
    params = [WindParams(speed_mps=10.0, direction_rad=1.0), WindParams(speed_mps=5.0)]
    plain = PaperWind(params, seed=3, keys=[1, 2])
    gusty = PaperWind([replace(p, turbulence_w20_mps=6.0) for p in params], seed=3, keys=[1, 2])
    assert plain._turbulence is None
    for t in (0.0, 1.234, 10.0):
        base = plain.wind_enu(t, np.zeros((2, 3)))
        turb = gusty._turbulence.add_to(t, np.zeros((2, 3)))
        np.testing.assert_allclose(gusty.wind_enu(t, np.zeros((2, 3))), base + turb, atol=1e-12)
        assert np.abs(turb).max() > 0.0


def test_a_vertical_wind_moves_the_vehicle_and_still_air_keeps_the_paper_model():
    def with_vertical(vz: float):
        sc = replace(PAPER, vehicles=tuple(replace(v, wind=replace(v.wind, vertical_mps=vz)) for v in PAPER.vehicles))
        rec, _ = simulate(sc, True, duration_s=8.0)
        return rec

    off, on = with_vertical(0.0), with_vertical(3.0)
    base, _ = simulate(PAPER, True, duration_s=8.0)
    np.testing.assert_array_equal(off.meas, base.meas)  # vertical_mps 0: the paper's model, bit for bit
    # 3 m/s of updraft on a 0.1 m^2 top view: 1/2 rho C_d A (3 - v_z)^2 up, on every vehicle (the
    # estimators then take it out, so the error moves only a little).
    window = off.t_s >= 3.0
    # What the estimators see (true minus nominal acceleration) grows by the lift over the nominal mass
    # (the thrust drops by about the lift, which the nominal model reads with its own mass).
    lift = 0.5 * 1.225 * 1.0 * 0.1 * (3.0 - on.meas[window][..., 5]) ** 2 / 1.3
    extra = (on.true_delta - off.true_delta)[window][..., 2]
    np.testing.assert_allclose(extra.mean(axis=0), lift.mean(axis=0), rtol=0.1)
    z_off = summarize(off, "paper", 0.0, 3.0)["vehicles"][0]["rms_error_m"][2]
    z_on = summarize(on, "paper", 0.0, 3.0)["vehicles"][0]["rms_error_m"][2]
    assert z_on != z_off
    assert VehicleParams().area_z_m2 == 0.0 and VehicleParams().area_z_wind_m2 == 0.1


class _SineWind:
    """A wind that varies fast in time: 5 sin(3 t) m/s east."""

    def wind_enu(self, t_s: float, pos_enu: np.ndarray) -> np.ndarray:
        out = np.zeros((len(pos_enu), 3))
        out[:, 0] = 5.0 * np.sin(3.0 * t_s)
        return out


def _fly(dt: float, staged: bool) -> np.ndarray:
    p = VehicleParams()
    plant = Plant([p], wind=_SineWind(), physics_dt_s=dt)
    plant.state[0, POS + 2] = 10.0
    hover = np.sqrt(p.hover_thrust_n / (4.0 * p.c_thrust))
    plant.rotor_cmd[0] = hover
    n = round(1.0 / dt)
    if staged:
        plant.step(n)
    else:  # the old way: the wind held over each step
        P = pack_params([p])
        for k in range(n):
            w = _SineWind().wind_enu(k * dt, plant.state[:, POS:POS + 3])
            plant.state[0] = rk4_stages(plant.state[0], plant.rotor_cmd[0], w[0], w[0], w[0], P[0], dt)
    return plant.state[0].copy()


def test_the_wind_is_sampled_at_each_rk4_stage():
    # One step equals rk4_stages with the wind at the step's start, middle and end.
    p = VehicleParams()
    plant = Plant([p], wind=_SineWind(), physics_dt_s=0.001)
    plant.state[0, POS + 2] = 5.0
    plant.rotor_cmd[0] = 20.0
    x0 = plant.state[0].copy()
    plant.step(1)
    w = [_SineWind().wind_enu(t, np.zeros((1, 3)))[0] for t in (0.0, 0.0005, 0.001)]
    np.testing.assert_array_equal(plant.state[0], rk4_stages(x0, plant.rotor_cmd[0], *w, pack_params([p])[0], 0.001))
    np.testing.assert_array_equal(plant.wind_now[0], w[0])
    # Against a fine reference, the staged wind is integrated to RK4's order, the held wind to first order.
    ref = _fly(1e-4, staged=True)
    staged, held = _fly(1e-3, staged=True), _fly(1e-3, staged=False)
    err_staged = np.abs(staged[VEL:VEL + 3] - ref[VEL:VEL + 3]).max()
    err_held = np.abs(held[VEL:VEL + 3] - ref[VEL:VEL + 3]).max()
    assert err_held > 1e-6 and err_staged < 1e-3 * err_held, (err_staged, err_held)
    assert N_STATE > ROT


def test_a_pure_winds_stretch_of_steps_in_one_call_gives_the_bits_of_one_step_at_a_time():
    # PaperWind (gusts, noise and turbulence) is a function of time alone: the plant asks it for every
    # stage of n steps at once and integrates them in one call; the steps' own wind, one at a time, as
    # a source that is not pure makes the plant do, gives the same state and wind bit for bit.
    winds = [WindParams(speed_mps=s, direction_rad=d, turbulence_w20_mps=w) for s, d, w in
             ((6.0, 0.3, 4.0), (0.0, 0.0, 0.0), (12.0, -2.0, 8.0))]
    made = PaperWind(winds, seed=[7, 8, 9], keys=[1, 2, 3])
    assert isinstance(made, PureWind)
    times = np.array([0.0, 0.0005, 0.001, 0.7, 19.9995])
    alone = PaperWind(winds, seed=[7, 8, 9], keys=[1, 2, 3])
    np.testing.assert_array_equal(made.winds_at(times), np.stack([alone.wind_enu(t, np.zeros((3, 3))) for t in times]))

    class Impure:  # the same air behind a source without winds_at
        def __init__(self) -> None:
            self.inner = PaperWind(winds, seed=[7, 8, 9], keys=[1, 2, 3])

        def wind_enu(self, t_s: float, pos_enu: np.ndarray) -> np.ndarray:
            return self.inner.wind_enu(t_s, pos_enu)

    plants = [Plant([VehicleParams()] * 3, wind=w, physics_dt_s=0.001) for w in (made, Impure())]
    assert not isinstance(plants[1].wind, PureWind)
    for plant in plants:
        plant.state[:, POS + 2] = [5.0, 0.0, 3.0]
        plant.rotor_cmd[:] = [[20.0, 21.0, 20.0, 19.0], [0.0] * 4, [25.0] * 4]
        for n in (2, 5, 1, 3):
            plant.step(n)
    np.testing.assert_array_equal(plants[0].state, plants[1].state)
    np.testing.assert_array_equal(plants[0].wind_now, plants[1].wind_now)
    assert plants[0].t_s == plants[1].t_s == 0.011
