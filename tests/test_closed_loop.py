"""The paper's result as numbers (issue 3), in-process, full 20 s runs (each about 0.5 s)."""

import json
import subprocess
import sys

import pytest

from gcs_formation.log.metrics import summarize
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate

pytestmark = pytest.mark.slow  # full 20 s flights (the paper's numbers) and simulate processes


@pytest.fixture(scope="module")
def paper():
    s = load_scenario("paper")
    with_est = summarize(*simulate(s, True)[:1], s.name, 0.0)
    without = summarize(*simulate(s, False)[:1], s.name, 0.0)
    return with_est, without


def test_paper_with_estimation_meets_the_papers_accuracy(paper):
    with_est, _ = paper
    lead, *followers = with_est["vehicles"]
    assert lead["role"] == "leader" and max(lead["rms_error_m"]) <= 0.045
    for f in followers:
        assert max(f["rms_error_m"]) <= 0.075, f
        assert max(abs(x) for x in f["final_error_m"]) <= 0.025, f
    for v in with_est["vehicles"]:
        assert max(v["estimator_rms_error"]) <= 0.05, v
        assert v["peak_tilt_deg"] < 35.0


def test_estimators_buy_at_least_a_factor_two_for_the_leader(paper):
    with_est, without = paper
    worst_with = max(with_est["vehicles"][0]["rms_error_m"])
    worst_without = max(without["vehicles"][0]["rms_error_m"])
    assert worst_without >= 2.0 * worst_with, (worst_with, worst_without)
    assert all(v["estimator_rms_error"] is None for v in without["vehicles"])


def test_yaw_frame_holds_the_formation_within_5cm():
    s = load_scenario("paper").with_frame("yaw")
    summary = summarize(simulate(s, True)[0], s.name, 0.0)
    for f in summary["vehicles"][1:]:
        assert max(f["rms_error_m"]) <= 0.05, f


@pytest.mark.slow
def test_twenty_followers_fly_stably_in_rows():
    s = load_scenario("swarm21")
    summary = summarize(simulate(s, True)[0], s.name, 0.0)
    assert len(summary["vehicles"]) == 21
    for f in summary["vehicles"][1:]:
        assert max(f["rms_error_m"]) <= 0.05, f


@pytest.mark.slow
def test_simulate_cli_json_schema():
    out = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "simulate", "--scenario", "paper",
                          "--duration", "4", "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert set(summary) == {"scenario", "estimation", "sim_time_s", "wall_time_s", "metrics_from_s", "vehicles"}
    assert summary["sim_time_s"] == pytest.approx(4.0)
    v = summary["vehicles"][1]
    assert set(v) == {"sysid", "role", "rms_error_m", "max_error_m", "final_error_m", "estimator_rms_error",
                      "peak_tilt_deg", "saturated"}
    assert v["role"] == "follower" and len(v["rms_error_m"]) == 3


@pytest.mark.slow
def test_cli_bad_scenario_is_one_clear_line(tmp_path):
    bad = tmp_path / "s.toml"
    bad.write_text('duration_s = "long"\n')
    out = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "simulate", "--scenario", str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and "error:" in out.stderr and out.stdout == ""
