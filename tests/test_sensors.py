"""The vehicle sensor model (issue 17, sitl_plant/physics/sensors.py): noise, bias, bias walk,
quantisation, delay, jitter, drops, seeding, and the scenario's `sensors` tables. Pure numpy, fast."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from gcs_formation.scenario.model import ScenarioError
from gcs_formation.scenario.parse import load_scenario, parse_scenario
from sitl_plant.physics.sensors import N_MEAS, YAW, SensorParams, Sensors, delay_samples

PERIOD_S = 0.002


def truth_rows(n_samples: int, n_veh: int, seed: int = 0) -> np.ndarray:
    """(n_samples, n_veh, 12) true rows: smooth, bounded (yaw inside (-pi, pi)), never repeating."""
    t = np.arange(n_samples)[:, None, None] * PERIOD_S
    phase = np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi, (1, n_veh, N_MEAS))
    return np.sin(3.0 * t + phase) + 0.5 * np.sin(17.0 * t + 2.0 * phase)


def fly(sensors: Sensors, truth: np.ndarray) -> np.ndarray:
    """The measured rows of every sample of `truth` (n_samples, N, 12), one call per period from t = 0."""
    return np.stack([sensors.measure(k * PERIOD_S, truth[k]) for k in range(len(truth))])


def errors(params: SensorParams, n_samples: int, n_veh: int = 1, seed: int = 1) -> np.ndarray:
    """(n_samples, n_veh, 12) measured minus true, on a zero truth, keys 1..n_veh."""
    s = Sensors([params] * n_veh, seed, list(range(1, n_veh + 1)), PERIOD_S)
    return fly(s, np.zeros((n_samples, n_veh, N_MEAS)))


NOISY = SensorParams(pos_std_m=0.05, vel_std_mps=0.02, att_std_rad=0.01, rate_std_radps=0.03, accel_std_mps2=0.2,
                     pos_bias_m=0.01, rate_walk_radps_per_sqrt_s=0.01, delay_s=0.004, delay_jitter_s=0.006,
                     drop_prob=0.1, pos_quant_m=0.001)


def test_params_validate_every_field_by_name():
    assert SensorParams().off and not SensorParams(delay_s=0.01).off and not SensorParams(drop_prob=0.1).off
    for name in ("pos_std_m", "att_walk_rad_per_sqrt_s", "accel_quant_mps2", "delay_jitter_s", "drop_prob"):
        for bad, what in ((-1.0, "must be >= 0"), (math.nan, "must be a finite"), (math.inf, "must be a finite"),
                          (True, "must be a finite")):
            with pytest.raises(ValueError, match=f"^{name}: {what}"):
                SensorParams(**{name: bad})
    with pytest.raises(ValueError, match=r"^drop_prob: must be <= 1"):
        SensorParams(drop_prob=1.5)


def test_off_is_the_identity_bit_for_bit():
    truth = truth_rows(300, 3)
    truth[:, :, YAW] += 7.0  # even an unwrapped yaw is left as it is
    s = Sensors([SensorParams()] * 3, 5, [1, 2, 3], PERIOD_S)
    assert not s.active
    for k in range(len(truth)):
        assert s.measure(k * PERIOD_S, truth[k]).tobytes() == truth[k].tobytes()
    accel = truth[0, :, :3] * 9.0
    out, accel_out = Sensors([SensorParams()] * 3, 5, [1, 2, 3], PERIOD_S).measure_with_accel(0.0, truth[0], accel)
    assert out.tobytes() == truth[0].tobytes() and accel_out.tobytes() == accel.tobytes()
    # In a mixed fleet, the vehicles that are off still get their truth, bit for bit.
    mixed = Sensors([SensorParams(), NOISY, SensorParams()], 5, [1, 2, 3], PERIOD_S)
    got = fly(mixed, truth)
    assert got[:, [0, 2]].tobytes() == truth[:, [0, 2]].tobytes()
    assert not np.array_equal(got[:, 1], truth[:, 1])


def test_white_noise_std_matches_per_channel():
    p = SensorParams(pos_std_m=0.05, vel_std_mps=0.02, att_std_rad=0.01, rate_std_radps=0.03, accel_std_mps2=0.2)
    s = Sensors([p], 2, [7], PERIOD_S)
    n = 20_000
    meas = np.empty((n, N_MEAS))
    accel = np.empty((n, 3))
    for k in range(n):
        m, a = s.measure_with_accel(k * PERIOD_S, np.zeros((1, N_MEAS)), np.zeros((1, 3)))
        meas[k], accel[k] = m[0], a[0]
    want = np.repeat([0.05, 0.02, 0.01, 0.03], 3)
    np.testing.assert_allclose(meas.std(axis=0), want, rtol=0.03)
    np.testing.assert_allclose(accel.std(axis=0), 0.2, rtol=0.03)
    np.testing.assert_allclose(meas.mean(axis=0), 0.0, atol=4.0 * want.max() / math.sqrt(n))
    # White: successive samples uncorrelated; channels independent.
    assert abs(np.corrcoef(meas[1:, 0], meas[:-1, 0])[0, 1]) < 0.03
    assert np.max(np.abs(np.corrcoef(meas.T) - np.eye(N_MEAS))) < 0.03


def test_constant_bias_shows_as_the_mean():
    p = SensorParams(vel_bias_mps=0.1, vel_std_mps=0.01)
    e = errors(p, 2000, n_veh=300)
    mean = e[:, :, 3:6].mean(axis=0)  # (300 vehicles, 3 channels): each run's own bias
    # Constant over the run: the first and second halves agree to the white noise's precision.
    np.testing.assert_allclose(e[:1000, :, 3:6].mean(axis=0), e[1000:, :, 3:6].mean(axis=0),
                               atol=7.0 * 0.01 * math.sqrt(2.0 / 1000))
    # The biases are N(0, 0.1) over runs and channels; the other channels have none.
    assert mean.std() == pytest.approx(0.1, rel=0.1) and abs(mean.mean()) < 0.02
    assert np.all(e[:, :, [0, 1, 2, 6, 7, 8, 9, 10, 11]] == 0.0)


def test_bias_walk_variance_grows_linearly_with_time():
    sigma = 0.05
    p = SensorParams(pos_walk_m_per_sqrt_s=sigma, vel_walk_mps_per_sqrt_s=sigma, att_walk_rad_per_sqrt_s=sigma,
                     rate_walk_radps_per_sqrt_s=sigma)
    n = 1500  # 3 s, across two of the draws' blocks
    e = errors(p, n, n_veh=200)
    var = e.reshape(n, -1).var(axis=1)  # per sample, over 200 runs x 12 channels
    t = np.arange(n) * PERIOD_S
    assert var[0] == 0.0  # no step in the first sample
    slope = float(t @ var / (t @ t))  # least squares through the origin
    assert slope == pytest.approx(sigma**2, rel=0.15)
    # Linear, not just on average: the first and second halves' slopes agree as well.
    h = n // 2
    assert float(t[:h] @ var[:h] / (t[:h] @ t[:h])) == pytest.approx(sigma**2, rel=0.15)
    assert float(t[h:] @ var[h:] / (t[h:] @ t[h:])) == pytest.approx(sigma**2, rel=0.15)
    # A random walk: its steps are white, with variance sigma² per second.
    steps = np.diff(e, axis=0)
    assert steps.var() == pytest.approx(sigma**2 * PERIOD_S, rel=0.05)


def test_quantisation_rounds_to_multiples():
    p = SensorParams(pos_quant_m=0.01, vel_quant_mps=0.05, att_quant_rad=0.001, rate_quant_radps=0.02)
    truth = truth_rows(500, 2)
    got = fly(Sensors([p, p], 3, [1, 2], PERIOD_S), truth)
    q = np.repeat([0.01, 0.05, 0.001, 0.02], 3)
    units = got / q
    np.testing.assert_allclose(units, np.round(units), rtol=0, atol=1e-6)
    assert np.all(np.abs(got - truth) <= q / 2 + 1e-12)  # the nearest multiple
    np.testing.assert_array_equal(got, np.round(truth / q) * q)


def test_fixed_delay_delivers_the_truth_from_k_periods_before():
    truth = truth_rows(200, 2)
    for delay_s, k in ((3 * PERIOD_S, 3), (0.01, 5), (2.5 * PERIOD_S, 3)):  # 2.5 periods: rounded up
        assert delay_samples(delay_s, PERIOD_S) == k
        got = fly(Sensors([SensorParams(delay_s=delay_s)] * 2, 0, [1, 2], PERIOD_S), truth)
        np.testing.assert_array_equal(got[k:], truth[:-k])
        np.testing.assert_array_equal(got[:k], np.broadcast_to(truth[0], got[:k].shape))  # the oldest available


def test_jitter_never_makes_time_go_back():
    n, delay_s, jitter_s = 3000, 0.004, 0.01
    t = np.arange(n) * PERIOD_S
    truth = np.zeros((n, 4, N_MEAS))
    truth[:, :, 0] = t[:, None]  # each row carries its own sample time
    got = fly(Sensors([SensorParams(delay_s=delay_s, delay_jitter_s=jitter_s)] * 4, 9, [1, 2, 3, 4], PERIOD_S),
              truth)
    stamp = got[:, :, 0]
    assert np.all(np.diff(stamp, axis=0) >= 0.0)
    age = t[:, None] - stamp
    late = t >= delay_s + jitter_s + PERIOD_S  # past the start, where the oldest available is the first
    assert np.all(age[late] >= delay_s - 1e-12) and np.all(age[late] <= delay_s + jitter_s + PERIOD_S + 1e-12)
    assert len(np.unique(np.round(age[late] / PERIOD_S))) >= 4  # it does jitter
    assert np.mean(np.diff(stamp, axis=0) == 0.0) > 0.05  # and holds a sample at times


def test_drop_prob_repeats_the_previous_row():
    n = 10_000
    for delay_s in (0.0, 0.01):  # delivered as measured, or through the delay's buffer
        e = errors(SensorParams(pos_std_m=0.1, drop_prob=0.3, delay_s=delay_s), n, n_veh=2)[10:]
        repeated = np.all(e[1:] == e[:-1], axis=2)  # (samples, 2); white noise never repeats by itself
        assert np.mean(repeated) == pytest.approx(0.3, abs=0.02)
        assert np.mean(repeated[:, 0] & repeated[:, 1]) == pytest.approx(0.09, abs=0.015)  # independent vehicles


def test_same_seed_same_sequence_and_other_key_or_seed_another():
    truth = truth_rows(2500, 2)  # past the first block of draws
    a = fly(Sensors([NOISY] * 2, 4, [1, 2], PERIOD_S), truth)
    b_sensors = Sensors([NOISY] * 2, 4, [1, 2], PERIOD_S)
    assert fly(b_sensors, truth).tobytes() == a.tobytes()
    b_sensors.reset()
    assert fly(b_sensors, truth).tobytes() == a.tobytes()
    other_key = fly(Sensors([NOISY] * 2, 4, [1, 3], PERIOD_S), truth)
    assert other_key[:, 0].tobytes() == a[:, 0].tobytes() and np.mean(other_key[:, 1] != a[:, 1]) > 0.9
    other_seed = fly(Sensors([NOISY] * 2, 5, [1, 2], PERIOD_S), truth)
    assert np.mean(other_seed != a) > 0.9
    assert not np.array_equal(a[:, 0], a[:, 1])  # two vehicles, two streams
    # A seed per vehicle (runs batched as one fleet): each vehicle as with its own seed alone.
    batched = fly(Sensors([NOISY] * 2, [4, 5], [1, 2], PERIOD_S), truth)
    assert batched[:, 0].tobytes() == a[:, 0].tobytes() and batched[:, 1].tobytes() == other_seed[:, 1].tobytes()


def test_a_vehicle_measures_the_same_alone_or_in_a_fleet():
    truth = truth_rows(2200, 4)
    fleet_params = [replace(NOISY, vel_std_mps=0.5), NOISY, SensorParams(), replace(NOISY, delay_s=0.02)]
    fleet = fly(Sensors(fleet_params, 8, [3, 7, 9, 11], PERIOD_S), truth)
    alone = fly(Sensors([NOISY], 8, [7], PERIOD_S), truth[:, 1:2])
    assert alone.tobytes() == fleet[:, 1:2].tobytes()
    # Its own other settings change only their own channels' numbers, not the streams.
    quieter = fly(Sensors([replace(NOISY, att_std_rad=0.0)], 8, [7], PERIOD_S), truth[:, 1:2])
    np.testing.assert_array_equal(quieter[..., :6], alone[..., :6])


def test_yaw_is_wrapped_after_noise():
    truth = np.zeros((4000, 2, N_MEAS))
    truth[:, 0, YAW] = math.pi - 1e-4  # noise pushes it across pi
    truth[:, 1, YAW] = 3.0 * math.pi + 0.5  # an unwrapped true yaw
    got = fly(Sensors([SensorParams(att_std_rad=0.01)] * 2, 1, [1, 2], PERIOD_S), truth)
    yaw = got[:, :, YAW]
    assert np.all(yaw > -math.pi) and np.all(yaw <= math.pi)
    assert np.mean(yaw[:, 0] < 0.0) > 0.3  # it did cross
    assert np.mean(yaw[:, 1]) == pytest.approx(-math.pi + 0.5, abs=1e-3)


def test_sample_index_comes_from_the_time():
    p = SensorParams(pos_std_m=0.1, delay_s=2 * PERIOD_S)
    truth = truth_rows(40, 1)
    full = fly(Sensors([p], 1, [1], PERIOD_S), truth)
    late = Sensors([p], 1, [1], PERIOD_S)
    # Calls that start late (sample 30) get the draws of their sample times: from sample 32 on, when
    # sample 30 is delay old, the same rows as a run from t = 0; before, the oldest available.
    got = np.stack([late.measure(k * PERIOD_S, truth[k]) for k in range(30, 40)])
    np.testing.assert_array_equal(got[2:], full[32:])
    np.testing.assert_array_equal(got[:2], full[32:33].repeat(2, axis=0))
    with pytest.raises(ValueError, match="not after the last one"):
        late.measure(39 * PERIOD_S, truth[39])
    with pytest.raises(ValueError, match="shape"):
        late.measure(41 * PERIOD_S, truth[0, :, :6])


def test_skipped_samples_hold_the_last_measurement():
    truth = np.zeros((21, 1, N_MEAS))
    truth[:, 0, 0] = np.arange(21)  # each row carries its sample index
    s = Sensors([SensorParams(delay_s=3 * PERIOD_S)], 0, [1], PERIOD_S)
    got = {k: s.measure(k * PERIOD_S, truth[k])[0, 0] for k in (*range(10), *range(12, 21))}  # 10, 11 skipped
    assert [got[k] for k in (9, 12, 13, 14, 15, 16)] == [6.0, 9.0, 9.0, 9.0, 12.0, 13.0]


PARSED = """
duration_s = 5.0
[trajectory]
waypoints = [{ t = 0.0, p = [0.0, 0.0, 0.0] }, { t = 2.0, p = [0.0, 0.0, 1.0] }]
[defaults.sensors]
pos_std_m = 0.02
att_std_rad = 0.002
delay_s = 0.01
[[vehicles]]
sysid = 1
role = "leader"
[[vehicles]]
sysid = 2
role = "follower"
offset_m = [1.0, 0.0, 0.0]
sensors = { pos_std_m = 0.2, drop_prob = 0.05 }
[[vehicles]]
sysid = 3
role = "follower"
offset_m = [2.0, 0.0, 0.0]
"""


def test_scenario_sensors_merge_defaults_and_vehicle_key_by_key():
    lead, f1, f2 = parse_scenario(PARSED).vehicles
    assert lead.sensors == SensorParams(pos_std_m=0.02, att_std_rad=0.002, delay_s=0.01) == f2.sensors
    assert f1.sensors == SensorParams(pos_std_m=0.2, att_std_rad=0.002, delay_s=0.01, drop_prob=0.05)
    bare = parse_scenario(PARSED.replace("[defaults.sensors]\npos_std_m = 0.02\natt_std_rad = 0.002\ndelay_s = 0.01\n",
                                         ""))
    assert bare.vehicles[0].sensors.off and bare.vehicles[1].sensors == SensorParams(pos_std_m=0.2, drop_prob=0.05)


@pytest.mark.parametrize("edit,message", [
    (("pos_std_m = 0.2", "pos_sdt_m = 0.2"), "vehicles[1].sensors.pos_sdt_m: unknown key (known: "),
    (("pos_std_m = 0.2", "pos_std_m = -1"), "vehicles[1].sensors.pos_std_m: must be >= 0, got -1"),
    (("drop_prob = 0.05", "drop_prob = 1.5"), "vehicles[1].sensors.drop_prob: must be <= 1, got 1.5"),
    (("delay_s = 0.01", "delay_s = true"), "vehicles[0].sensors.delay_s: must be a finite number, got True"),
    (("delay_s = 0.01", "delay_z = 0.01"), "vehicles[0].sensors.delay_z: unknown key"),  # defaults: merged in
    (("sensors = { pos_std_m = 0.2, drop_prob = 0.05 }", "sensors = 3"), "vehicles[1].sensors: must be a table"),
])
def test_scenario_sensor_errors_name_the_key(edit, message):
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(PARSED.replace(*edit))
    assert str(ei.value).startswith(message), str(ei.value)


@pytest.mark.parametrize("name", ["paper", "paper-yaw", "paper-tuned", "swarm21"])
def test_builtin_scenarios_are_sensor_free(name):
    assert all(v.sensors.off for v in load_scenario(name).vehicles)
