"""Sensors between the plant and the controller in a flight (`simulate`, `simulate_batch`, the log): the
controller flies on what they measure, the record keeps the true state beside it, and the formation is
scored on the true state."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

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


PAPER_TOML = Path(__file__).resolve().parents[1] / "gcs_formation" / "scenario" / "builtin" / "paper.toml"
NOISY_TOML = PAPER_TOML.read_text().replace(
    "[defaults]\n", "[defaults]\nsensors = { pos_std_m = 0.02, rate_std_radps = 0.005, delay_s = 0.004 }\n", 1)


@pytest.mark.slow
@pytest.mark.heavy
def test_a_sitl_vehicle_reports_what_its_sensors_measure_as_in_process(tmp_path):
    """On the wire as in-process: the station sets SIM_SNS_*, the plant's telemetry is the measured state
    (the same draws: seed and system id), and the lockstep run flies as `simulate` does to float32."""
    import json
    import subprocess
    import sys

    from gcs_formation.log.metrics import tracking_errors
    from gcs_formation.log.reader import read_log
    from gcs_formation.scenario.parse import parse_scenario
    from tests.zenoh_helpers import loopback_endpoint

    path = tmp_path / "noisy.toml"
    path.write_text(NOISY_TOML)
    s = parse_scenario(NOISY_TOML, "noisy")
    assert s.vehicles[1].sensors.pos_std_m == 0.02
    log = tmp_path / "run.mcap"
    r = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", str(path), "--lockstep",
                        "--duration", "3", "--json", "--log", str(log), "--zenoh-listen", loopback_endpoint(),
                        "--run-id", f"sns{tmp_path.name[-6:]}"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["sim_time_s"] == 3.0
    wire = read_log(log).record
    sim, _ = simulate(s, duration_s=3.0)
    assert len(wire.t_s) == len(sim.t_s)
    # The same draws on both paths: until the state first moves (the same on both while every vehicle
    # rests; in flight the noisy loop soon magnifies the float32 wire's differences) the telemetry is the
    # in-process measurement to float32, noisy by the configured 2 cm; the noise is not the wind's.
    k0 = int(np.argmax(np.any(sim.true_state != sim.true_state[0], axis=(1, 2))))
    assert k0 >= 3, k0
    assert np.abs(wire.meas[:k0] - sim.meas[:k0]).max() < 1e-6
    noise = wire.meas[:k0, :, 0:3] - sim.true_state[:k0, :, 0:3]
    assert 0.005 < np.std(noise) < 0.04 and np.abs(noise).max() < 0.1  # a few samples of 2 cm noise
    assert np.array_equal(np.isnan(wire.true_state), np.ones_like(wire.true_state, bool))  # truth unknown there
    assert np.abs(tracking_errors(wire)[-500:]).max() < 0.5  # and it flew the formation, on noisy telemetry


def test_every_sensor_error_but_the_accelerations_goes_on_the_wire_and_that_one_is_refused_by_name():
    from gcs_formation.station.links import StationError, param_table

    noisy = _with(SensorParams(pos_std_m=0.01, accel_std_mps2=0.1))
    with pytest.raises(StationError, match=r"system id 1: sensors.accel_std_mps2 is flown in-process only"):
        param_table(noisy.vehicles[0], 0)
    every = param_table(_with(SensorParams(vel_bias_mps=0.1, att_walk_rad_per_sqrt_s=0.01, rate_quant_radps=0.001,
                                           delay_jitter_s=0.004)).vehicles[0], 0)
    assert (every["SIM_SNS_VEL_B"], every["SIM_SNS_ATT_W"], every["SIM_SNS_RATE_Q"], every["SIM_SNS_JITTER"]) == (
        0.1, 0.01, 0.001, 0.004)
    from sitl_plant.physics.sensors import delay_samples

    assert int(delay_samples(float(np.float32(0.004)), 0.002)) == 2  # the wire's float32 keeps whole periods
    assert "SIM_SNS_POS" not in param_table(PAPER.vehicles[0], 0)  # perfect sensors: no sensor parameter sent
    assert param_table(_with(SensorParams(pos_std_m=0.01)).vehicles[0], 0)["SIM_SNS_POS"] == 0.01
