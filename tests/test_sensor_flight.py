"""Sensors between the plant and the controller in a flight (`simulate`, `simulate_batch`, the log): the
controller flies on what they measure, the record keeps the true state beside it, and the formation is
scored on the true state."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gcs_formation.log.metrics import summarize
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate, simulate_batch
from gcs_formation.study.config import sensors_at
from sitl_plant.physics.sensors import SensorParams

PAPER = load_scenario("paper")


def _with(sensors: SensorParams, scenario=PAPER, seed: int | None = None):
    s = replace(scenario, vehicles=tuple(replace(v, sensors=sensors) for v in scenario.vehicles))
    return s if seed is None else replace(s, seed=seed)


def test_without_sensors_the_record_has_no_second_state():
    rec, _ = simulate(PAPER, duration_s=0.5)
    assert np.isnan(rec.true_state).all() and rec.flown is rec.meas


def test_the_controller_flies_on_noisy_measurements_and_the_record_keeps_the_truth():
    rec, _ = simulate(_with(SensorParams(pos_std_m=0.05, rate_std_radps=0.01)), duration_s=4.0)
    assert np.isfinite(rec.true_state).all() and rec.flown is rec.true_state
    err = rec.meas - rec.true_state
    assert np.std(err[:, :, 0:3]) == pytest.approx(0.05, rel=0.05)
    assert np.std(err[:, :, 9:12]) == pytest.approx(0.01, rel=0.05)
    assert np.array_equal(err[:, :, 3:9], np.zeros_like(err[:, :, 3:9]))  # velocity and attitude exact
    # The errors are scored on the true state: the noise does not count as formation error.
    summary = summarize(rec, "paper", 0.0, 3.0)
    assert max(summary["vehicles"][1]["rms_error_m"]) < 0.2


def test_the_estimator_error_grows_with_the_noise_level():
    est = []
    for level in (0.0, 0.5, 2.0):
        rec, _ = simulate(_with(sensors_at(level)), duration_s=6.0)
        est.append(max(max(v["estimator_rms_error"]) for v in summarize(rec, "paper", 0.0, 3.0)["vehicles"]))
    assert est[0] < 0.02 < est[1] < est[2], est


def test_a_delay_delivers_the_state_of_whole_periods_before_and_a_drop_holds_the_last():
    rec, _ = simulate(_with(SensorParams(delay_s=0.01)), duration_s=3.0)  # 5 control periods of 2 ms
    np.testing.assert_array_equal(rec.meas[5:], rec.true_state[:-5])
    np.testing.assert_array_equal(rec.meas[:5], np.broadcast_to(rec.true_state[0], rec.meas[:5].shape))
    rec, _ = simulate(_with(SensorParams(drop_prob=0.3)), duration_s=3.0)
    fresh = np.all(rec.meas == rec.true_state, axis=2)
    held = np.all(rec.meas[1:] == rec.meas[:-1], axis=2) & ~fresh[1:]
    assert np.all(fresh[1:] | held)  # every row is the truth or the one before it, held
    moving = np.any(rec.true_state[1:] != rec.true_state[:-1], axis=2)
    assert np.mean(~fresh[1:][moving]) == pytest.approx(0.3, abs=0.05)


def test_a_batch_with_sensors_records_what_each_run_records_alone():
    runs = [_with(sensors_at(level), seed=seed) for level, seed in ((0.0, 3), (1.0, 4), (2.0, 5))]
    batched, _ = simulate_batch(runs, duration_s=2.0)
    for s, rec in zip(runs, batched, strict=True):
        alone, _ = simulate(s, duration_s=2.0)
        assert np.array_equal(alone.meas, rec.meas) and np.array_equal(alone.true_state, rec.true_state,
                                                                       equal_nan=True)
        assert np.array_equal(alone.cmd, rec.cmd)


def test_the_log_keeps_the_true_state_beside_the_telemetry(tmp_path):
    from gcs_formation.log.reader import read_log
    from gcs_formation.log.writer import McapLogger, run_metadata

    s = _with(sensors_at(1.0))
    path = tmp_path / "noisy.mcap"
    with McapLogger(path, run_metadata(s, True, "simulate", duration_s=1.0)) as logger:
        rec, wall = simulate(s, duration_s=1.0, sink=logger)
        logger.finish(wall, {"scenario": s.name})
    back = read_log(path).record
    assert np.array_equal(back.true_state, rec.true_state) and np.array_equal(back.meas, rec.meas)
    assert not np.array_equal(back.meas, back.true_state)


def test_review_shows_the_true_state_beside_the_measured_one(tmp_path):
    from gcs_formation.log.review import csv_columns

    rec, _ = simulate(_with(sensors_at(1.0)), duration_s=1.0)
    names, data = csv_columns(rec, 1)
    assert "true_pos_enu_x" in names and "pos_enu_x" in names
    np.testing.assert_array_equal(data[:, names.index("true_pos_enu_x")], rec.true_state[:, 1, 0])
    np.testing.assert_array_equal(data[:, names.index("pos_enu_x")], rec.meas[:, 1, 0])
    plain, _ = simulate(PAPER, duration_s=0.2)
    assert "true_pos_enu_x" not in csv_columns(plain, 1)[0]
