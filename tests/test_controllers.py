"""The controllers behind one interface (issue 6): each flies the paper scenario, selected by name."""

import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from gcs_formation.control.eso import LinearESO
from gcs_formation.control.formation import rotation_zyx
from gcs_formation.control.pid import attitude_rates, quat_from_dcm, quat_from_euler
from gcs_formation.control.registry import CONTROLLERS, PidGains, resolve_controller
from gcs_formation.formation_controller import FormationController
from gcs_formation.log.metrics import summarize
from gcs_formation.log.record import ARRAYS
from gcs_formation.scenario.model import ScenarioError
from gcs_formation.scenario.parse import load_scenario, parse_scenario
from gcs_formation.simulate import simulate
from gcs_formation.station.flight import Station
from tests.sitl_helpers import plant_process


def still_air(name: str = "paper"):
    s = load_scenario(name)
    return replace(s, vehicles=tuple(replace(v, wind=replace(v.wind, speed_mps=0.0)) for v in s.vehicles))


@pytest.mark.slow
@pytest.mark.parametrize("controller", list(CONTROLLERS))
def test_each_controller_flies_the_paper_scenario_in_still_air(controller):
    s = still_air().with_controller(controller)
    rec, _ = simulate(s)
    summary = summarize(rec, s.name, 0.0)
    assert np.all(np.isfinite(rec.meas)) and np.all(np.isfinite(rec.cmd))
    lead = summary["vehicles"][0]
    assert max(lead["rms_error_m"]) < 0.06, lead
    for v in summary["vehicles"]:
        assert max(v["rms_error_m"]) < 0.08, v  # the paper's own figure in wind: <= 7.5 cm
        assert max(v["max_error_m"]) < 0.25, v  # no divergence anywhere after 3 s
        assert max(abs(x) for x in v["final_error_m"]) < 0.03, v  # and settled at the end
        assert v["peak_tilt_deg"] < 35.0
    # The estimate is null exactly for the controllers without an estimator.
    est = CONTROLLERS[controller].estimates
    assert summary["estimation"] is est
    assert all((v["estimator_rms_error"] is not None) is est for v in summary["vehicles"])
    if est:
        assert max(max(v["estimator_rms_error"]) for v in summary["vehicles"]) < 0.1
    else:
        assert not np.any(rec.xi2)


@pytest.mark.slow
def test_default_and_named_paths_are_the_same_flight():
    s = load_scenario("paper")
    runs = {
        "default": simulate(s, duration_s=3.0)[0],
        "named": simulate(s, duration_s=3.0, controller=FormationController(s, controller="backstepping-hosm"))[0],
        "no-estimation": simulate(s, False, duration_s=3.0)[0],
        "backstepping": simulate(s.with_controller("backstepping"), duration_s=3.0)[0],
    }
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(runs["default"], name), getattr(runs["named"], name), err_msg=name)
        np.testing.assert_array_equal(getattr(runs["no-estimation"], name), getattr(runs["backstepping"], name),
                                      err_msg=name)
    assert runs["backstepping"].estimation is False and runs["default"].estimation is True
    assert not np.array_equal(runs["default"].cmd, runs["backstepping"].cmd)


def test_no_estimation_maps_each_controller_to_its_plain_variant():
    assert resolve_controller("backstepping-hosm", False).name == "backstepping"
    assert resolve_controller("backstepping-eso", False).name == "backstepping"
    assert resolve_controller("pid", False).name == "pid"
    with pytest.raises(ValueError, match="unknown controller 'lqr'"):
        resolve_controller("lqr")


def test_eso_recovers_a_constant_and_a_slow_disturbance():
    h = 0.002
    for omega in (20.0, 160.0):
        eso = LinearESO(1, omega, h)
        s, errs = 0.0, []
        eso.reset(np.array([s]))
        for k in range(1, 3001):
            t = k * h
            delta = 1.5 + 0.5 * math.sin(0.5 * t)
            s += h * (math.cos(t) + delta)
            _, z2 = eso.update(np.array([s]), np.array([math.cos(t)]))
            errs.append(z2[0] - delta)
        # Lag of a double pole at -omega on a 0.5 rad/s sine, plus the O(h) step of the discretisation.
        assert abs(errs[-1]) < 3.0 / omega, (omega, errs[-1])
        assert max(abs(e) for e in errs[1500:]) < 3.0 / omega


def test_pid_attitude_helpers_agree_with_the_plant_rotation():
    for eta in ((0.1, -0.2, 0.3), (0.5, 0.3, -2.5), (-0.4, 0.2, 3.0)):
        q = quat_from_euler(*eta)
        q_r = quat_from_dcm(rotation_zyx(*eta))
        np.testing.assert_allclose(q_r * np.sign(q_r @ q), q, atol=1e-12)  # q and -q: the same rotation
        # At the set-point the rate demand is the yaw feed-forward alone, along the world z axis.
        rates, sat = attitude_rates(q, q.copy(), np.array([8.0, 8.0, 2.8]), 0.4, 0.0, np.full(3, 4.0))
        np.testing.assert_allclose(rates, 0.0, atol=1e-12)
        assert not sat
    # A small roll error asks for a roll rate of P x error, towards the set-point.
    rates, _ = attitude_rates(quat_from_euler(0.0, 0.0, 0.0), quat_from_euler(0.05, 0.0, 0.0),
                              np.array([8.0, 8.0, 2.8]), 0.4, 0.0, np.full(3, 4.0))
    assert rates[0] == pytest.approx(8.0 * 0.05, rel=1e-3) and abs(rates[1]) < 1e-9


def test_scenario_selects_the_controller_and_its_gains():
    base = load_scenario("paper").source
    s = parse_scenario('controller = "pid"\n' + base.replace("[rates]", "[pid]\nvel_p = [2.0, 2.0, 3.0]\n\n[rates]"))
    assert s.controller == "pid" and s.pid.vel_p == (2.0, 2.0, 3.0) and s.pid.att_p == PidGains().att_p
    assert FormationController(s).controller == "pid" and not FormationController(s).estimation
    s = parse_scenario('controller = "backstepping-eso"\n'
                       + base.replace("[rates]", "[eso]\nbandwidth_radps = [10, 10, 10, 50, 50, 50]\n\n[rates]"))
    assert FormationController(s).controller == "backstepping-eso" and s.eso.bandwidth_radps[3] == 50.0
    with pytest.raises(ScenarioError, match=r"^controller: unknown controller 'mpc'"):
        parse_scenario('controller = "mpc"\n' + base)
    with pytest.raises(ScenarioError, match=r"pid\.yaw_weight"):
        parse_scenario(base.replace("[rates]", "[pid]\nyaw_weight = 2.0\n\n[rates]"))
    with pytest.raises(ScenarioError, match=r"^controller: unknown controller"):
        load_scenario("paper").with_controller("nope")


@pytest.mark.slow
def test_simulate_cli_controller_option():
    out = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "simulate", "--controller", "backstepping-eso",
                          "--duration", "2", "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert '"estimation": true' in out.stdout
    bad = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "simulate", "--controller", "lqr"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.count("\n") == 1 and "unknown controller 'lqr'" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.slow
@pytest.mark.heavy
def test_sitl_lockstep_flies_the_scenarios_controller():
    s = load_scenario("paper").with_controller("pid")
    with plant_process([1, 2, 3]) as addresses:
        station = Station(s, addresses)
        try:
            station.connect(10.0)
            station.configure()
            station.arm()
            ctrl = FormationController(s)
            rec = station.fly(ctrl, lockstep=True, duration_s=2.0)
        finally:
            station.close()
    assert ctrl.controller == "pid" and rec.estimation is False
    sim, _ = simulate(s, duration_s=2.0)
    assert len(rec.t_s) == len(sim.t_s)
    # The same controller on both paths: only the wire's float32 rounding separates them.
    assert np.abs(rec.meas[:, :, 0:3] - sim.meas[:, :, 0:3]).max() < 1e-3
    assert rec.meas[-1, 0, 2] > 0.3
