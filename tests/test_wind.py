"""The paper's wind (SPEC 3): sinusoidal mean, seeded noise held for 10 ms, options."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_plant.physics.turbulence import DrydenTurbulence
from sitl_plant.physics.wind import NoWind, PaperWind, WindParams

BETA0 = 7.0 * math.pi / 4.0
LEADER = WindParams(speed_mps=10.0, direction_rad=BETA0, omega_radps=0.1)
FOLLOWER = WindParams(speed_mps=5.0, direction_rad=BETA0, omega_radps=0.1)
POS = np.zeros((3, 3))


def mean_spec(t: float, w: WindParams, constant_direction: bool = False) -> np.ndarray:
    """SPEC 3: V_w(t) = V0 + 0.1 V0 sin(wt), beta(t) = b0 + 0.2 b0 sin(wt) (or b0 + 0.2 b0)."""
    v = w.speed_mps + 0.1 * w.speed_mps * math.sin(w.omega_radps * t)
    b = w.direction_rad + 0.2 * w.direction_rad * (1.0 if constant_direction else math.sin(w.omega_radps * t))
    return np.array([v * math.cos(b), v * math.sin(b), 0.0])


def times(n: int = 400, t_max: float = 60.0, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, t_max, n)


def test_mean_follows_the_spec_sinusoids():
    quiet = [WindParams(speed_mps=10.0, direction_rad=BETA0, noise_mps=0.0),
             WindParams(speed_mps=5.0, direction_rad=BETA0, noise_mps=0.0)]
    wind = PaperWind(quiet, seed=0)
    for t in np.linspace(0.0, 70.0, 141):
        got = wind.wind_enu(float(t), POS[:2])
        for i in range(2):
            np.testing.assert_allclose(got[i], mean_spec(float(t), quiet[i]), rtol=0, atol=1e-12)
    # Over a period the direction swings by +-0.2 beta0 (about +-63 deg) and the speed by +-10 %.
    speeds = [np.linalg.norm(wind.wind_enu(float(t), POS[:1])[0]) for t in np.linspace(0, 63, 200)]
    assert max(speeds) == pytest.approx(11.0, abs=1e-3) and min(speeds) == pytest.approx(9.0, abs=1e-3)


def test_noise_is_bounded_held_for_10ms_and_uniform():
    wind = PaperWind([LEADER, FOLLOWER], seed=3)
    n_bins = 3000
    noise = np.empty((n_bins, 2, 2))
    for k in range(n_bins):
        t0 = k * 0.01
        a = wind.wind_enu(t0, POS[:2])
        b = wind.wind_enu(t0 + 0.0099, POS[:2])
        for i, w in enumerate((LEADER, FOLLOWER)):
            na = a[i, :2] - mean_spec(t0, w)[:2]
            nb = b[i, :2] - mean_spec(t0 + 0.0099, w)[:2]
            np.testing.assert_allclose(na, nb, rtol=0, atol=1e-12)  # held within the bin
            noise[k, i] = na
        assert np.all(a[:, 2] == 0.0)
    assert np.max(np.abs(noise)) <= 0.025 + 1e-12
    assert np.all(np.abs(np.diff(noise, axis=0)) > 0.0)  # a fresh draw every bin, every component
    # Uniform on [-0.025, 0.025]: fills the range, mean 0, std 0.025 / sqrt(3).
    assert np.max(noise) > 0.0245 and np.min(noise) < -0.0245
    assert abs(np.mean(noise)) < 1e-3
    assert np.std(noise) == pytest.approx(0.025 / math.sqrt(3.0), rel=0.05)
    # N_x and N_y are independent draws, and so are the two vehicles'.
    assert abs(np.corrcoef(noise[:, 0, 0], noise[:, 0, 1])[0, 1]) < 0.1
    assert abs(np.corrcoef(noise[:, 0, 0], noise[:, 1, 0])[0, 1]) < 0.1


def test_bin_edges_land_on_multiples_of_the_period():
    quiet_mean = WindParams(speed_mps=0.0, noise_mps=1.0)
    wind = PaperWind([quiet_mean], seed=5)
    # t = k * 0.001 summed the way a 1 kHz plant computes it: bins change exactly at k = 10 m.
    vals = [wind.wind_enu(k * 0.001, POS[:1])[0, 0] for k in range(200)]
    changes = [k for k in range(1, 200) if vals[k] != vals[k - 1]]
    assert changes == list(range(10, 200, 10))


def test_deterministic_for_a_seed_and_independent_of_query_order():
    ts = times()
    a = PaperWind([LEADER, FOLLOWER, FOLLOWER], seed=11)
    fwd = np.array([a.wind_enu(float(t), POS) for t in np.sort(ts)])
    b = PaperWind([LEADER, FOLLOWER, FOLLOWER], seed=11)
    far = b.wind_enu(200.0, POS)  # jump far ahead first, then come back
    rev = np.array([b.wind_enu(float(t), POS) for t in np.sort(ts)[::-1]])[::-1]
    c = PaperWind([LEADER, FOLLOWER, FOLLOWER], seed=11)
    perm = np.random.default_rng(1).permutation(len(ts))
    shuffled = np.empty_like(fwd)
    for j in perm:
        shuffled[j] = c.wind_enu(float(np.sort(ts)[j]), POS)
    np.testing.assert_array_equal(fwd, rev)
    np.testing.assert_array_equal(fwd, shuffled)
    np.testing.assert_array_equal(far, a.wind_enu(200.0, POS))
    other = PaperWind([LEADER, FOLLOWER, FOLLOWER], seed=12)
    assert not np.array_equal(fwd[:, :, :2], np.array([other.wind_enu(float(t), POS) for t in np.sort(ts)])[:, :, :2])


def test_adding_a_vehicle_does_not_change_the_others():
    two = PaperWind([LEADER, FOLLOWER], seed=2)
    three = PaperWind([LEADER, FOLLOWER, WindParams(speed_mps=3.0)], seed=2)
    for t in times(50):
        np.testing.assert_array_equal(two.wind_enu(float(t), POS[:2]), three.wind_enu(float(t), POS)[:2])


def test_constant_direction_option():
    """The paper's literal cos(beta0 + dbeta0): the direction is fixed at 1.2 beta0, the speed still
    varies as V_w0 + dV_w sin(omega t)."""
    w = WindParams(speed_mps=10.0, direction_rad=BETA0, noise_mps=0.0, constant_direction=True)
    wind = PaperWind([w])
    dirs = []
    for t in np.linspace(0.0, 63.0, 64):
        got = wind.wind_enu(float(t), POS[:1])[0]
        np.testing.assert_allclose(got, mean_spec(float(t), w, constant_direction=True), atol=1e-12)
        dirs.append(math.atan2(got[1], got[0]) % (2 * math.pi))
    np.testing.assert_allclose(dirs, (1.2 * BETA0) % (2 * math.pi), atol=1e-12)
    speeds = [np.linalg.norm(wind.wind_enu(float(t), POS[:1])[0]) for t in (0.0, 5 * math.pi, 15 * math.pi)]
    np.testing.assert_allclose(speeds, [10.0, 11.0, 9.0], atol=1e-9)


def test_vertical_component_is_optional_and_off_by_default():
    assert WindParams().vertical_mps == 0.0
    wind = PaperWind([LEADER, WindParams(speed_mps=5.0, vertical_mps=-1.5)], seed=0)
    for t in times(20):
        got = wind.wind_enu(float(t), POS[:2])
        assert got[0, 2] == 0.0 and got[1, 2] == -1.5


def test_no_wind_and_empty_fleets():
    np.testing.assert_array_equal(NoWind().wind_enu(3.0, np.ones((4, 3))), np.zeros((4, 3)))
    assert PaperWind([]).wind_enu(1.0, np.zeros((0, 3))).shape == (0, 3)
    assert PaperWind([LEADER]).wind_enu(0.0, POS[:1]).shape == (1, 3)


@pytest.mark.parametrize("kwargs", [dict(speed_mps=-1.0), dict(noise_mps=-0.1), dict(noise_period_s=0.0),
                                    dict(direction_rad=float("nan")), dict(omega_radps=float("inf")),
                                    dict(turbulence_w20_mps=-0.5), dict(turbulence_altitude_m=0.0),
                                    dict(noise_period_s=-0.01), dict(vertical_mps="1"),
                                    dict(turbulence_altitude_m=-5.0)])
def test_wind_params_reject_bad_values(kwargs):
    with pytest.raises(ValueError):
        WindParams(**kwargs)


def test_wind_params_accept_the_edge_values():
    w = WindParams(speed_mps=0.0, noise_mps=0.0, turbulence_w20_mps=0.0, turbulence_altitude_m=1e-3,
                   noise_period_s=1e-6, vertical_mps=-2, direction_rad=-7.0)
    assert (w.speed_mps, w.noise_mps, w.turbulence_altitude_m, w.noise_period_s) == (0.0, 0.0, 1e-3, 1e-6)


def test_turbulence_is_added_to_the_gusts_of_the_vehicles_that_ask_for_it():
    """The gusts of SPEC 3 plus, where W20 > 0, the Dryden turbulence of that vehicle's W20, altitude
    and mean-wind direction, seeded by the wind's seed and the vehicle's key."""
    rough = WindParams(speed_mps=6.0, direction_rad=0.7, noise_mps=0.0, turbulence_w20_mps=0.5,
                       turbulence_altitude_m=30.0)
    calm = WindParams(speed_mps=3.0, direction_rad=-1.0, noise_mps=0.0)
    wind = PaperWind([calm, rough], seed=9, keys=[4, 2])
    dryden = DrydenTurbulence([0.0, 0.5], [10.0, 30.0], [-1.0, 0.7], 9, [4, 2])
    for t in (0.0, 0.37, 2.5, 11.0):
        gusts = np.array([mean_spec(t, calm), mean_spec(t, rough)])
        got = wind.wind_enu(t, POS[:2])
        np.testing.assert_allclose(got, dryden.add_to(t, gusts.copy()), rtol=0, atol=1e-12)
        np.testing.assert_allclose(got[0], gusts[0], rtol=0, atol=1e-12)  # W20 = 0: the gusts alone
        assert np.all(got[1] != gusts[1])
    alone = PaperWind([rough], seed=9, keys=[2])  # every vehicle of the fleet asks for it
    np.testing.assert_allclose(alone.wind_enu(2.5, POS[:1]), wind.wind_enu(2.5, POS[:2])[1:], rtol=0, atol=1e-12)


def test_the_noise_is_the_documented_draw():
    """N(t) = noise_mps * the draw of bin floor(t / period) from default_rng([seed, key]), uniform on
    [-1, 1], (N_x, N_y) pairs drawn bin after bin; times before 0 are bin 0. First asked at the last bin
    of a table block (2047), then further on."""
    ws = [WindParams(speed_mps=0.0, noise_mps=0.5), WindParams(speed_mps=0.0, noise_mps=2.0, noise_period_s=0.02)]
    wind = PaperWind(ws, seed=21, keys=[5, 8])
    draws = [np.random.default_rng([21, key]).uniform(-1.0, 1.0, size=(3000, 2)) for key in (5, 8)]
    for t in (2047 * 0.01 + 0.005, 0.0, 0.015, 25.0, 29.99):
        got = wind.wind_enu(t, POS[:2])
        for i, w in enumerate(ws):
            np.testing.assert_array_equal(got[i, :2], w.noise_mps * draws[i][int(t / w.noise_period_s + 1e-9)])
    np.testing.assert_array_equal(wind.wind_enu(-0.5, POS[:2])[:, :2], [0.5 * draws[0][0], 2.0 * draws[1][0]])


def test_noise_bins_follow_each_vehicles_own_period():
    """Noise periods 0.01 s and 0.003 s in one fleet: each vehicle's noise changes at multiples of its own."""
    fast = WindParams(speed_mps=0.0, noise_mps=1.0, noise_period_s=0.003)
    slow = WindParams(speed_mps=0.0, noise_mps=1.0, noise_period_s=0.01)
    wind = PaperWind([slow, fast], seed=1)
    vals = np.array([wind.wind_enu(k * 0.001, POS[:2])[:, 0] for k in range(7000)])  # past 2048 bins of 3 ms
    for i, period_ms in ((0, 10), (1, 3)):
        changes = [k for k in range(1, 7000) if vals[k, i] != vals[k - 1, i]]
        assert changes == list(range(period_ms, 7000, period_ms)), i


def test_noise_keys_follow_the_vehicle_not_its_index():
    """With system ids as keys, a vehicle meets the same gusts whichever fleet (process) hosts it."""
    fleet = PaperWind([LEADER, FOLLOWER], seed=4, keys=[7, 3])
    alone = PaperWind([FOLLOWER], seed=4, keys=[3])
    by_index = PaperWind([FOLLOWER, FOLLOWER], seed=4)
    for t in times(30):
        np.testing.assert_array_equal(fleet.wind_enu(float(t), POS[:2])[1], alone.wind_enu(float(t), POS[:1])[0])
    assert not np.array_equal(alone.wind_enu(1.0, POS[:1])[0], by_index.wind_enu(1.0, POS[:2])[0])
    with pytest.raises(ValueError):
        PaperWind([LEADER, FOLLOWER], keys=[1])
    with pytest.raises(ValueError):
        PaperWind([LEADER], keys=[1, 2])
    np.testing.assert_array_equal(PaperWind([LEADER]).wind_enu(0.3, POS[:1]),  # the default seed is 0
                                  PaperWind([LEADER], seed=0).wind_enu(0.3, POS[:1]))
