"""`gcs-formation study` (issue 6): reproducible Monte Carlo over the in-process path, locally and on Dask."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.cli.main import main
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.study.config import StudyConfig, StudyError, apply_condition, parse_dist, plan
from gcs_formation.study.report import failure_speeds, read_results

# Short flights (take-off and the first leg; metrics over [3, 4] s) keep the file inside its time budget.
SMALL = ["study", "--scenario", "paper", "--controllers", "backstepping-hosm,pid", "--runs", "2", "--seed", "7",
         "--duration", "4", "--wind-speed", "0:12", "--wind-dir", "normal:315:20", "--mass", "0.95:1.15",
         "--inertia", "choice:0.9,1.0,1.1", "--json"]


def _study(capsys, out, *extra: str) -> dict:
    assert main([*SMALL, "--out", str(out), *extra]) == 0
    return json.loads(capsys.readouterr().out)


def test_distributions_parse_and_reject_bad_ranges():
    assert parse_dist("5", "--x").kind == "const"
    d = parse_dist("2:4", "--x")
    assert (d.kind, d.a, d.b) == ("uniform", 2.0, 4.0)
    assert parse_dist("normal:1:0.05", "--mass", lo=0.0, strict_lo=True).kind == "normal"
    assert parse_dist("choice:1,2,3", "--x").values == (1.0, 2.0, 3.0)
    assert np.array_equal(parse_dist("0:15", "--x").grid(16), np.arange(16.0))
    for text, msg in (("5:1", "need LO <= HI"), ("-1:3", "must be >= 0"), ("abc", "expected X, LO:HI"),
                      ("normal:1:-1", "standard deviation"), ("1:2:3", "expected")):
        with pytest.raises(StudyError, match=msg):
            parse_dist(text, "--wind-speed", lo=0.0)
    with pytest.raises(StudyError, match="mean - 4 std must be > 0"):
        parse_dist("normal:1:0.5", "--mass", lo=0.0, strict_lo=True)


def test_plan_draws_each_factor_from_its_own_stream():
    s = load_scenario("paper")
    a = plan(StudyConfig(("pid",), 5, seed=3, wind_speed=parse_dist("0:10", "w")), s)
    b = plan(StudyConfig(("pid",), 5, seed=3, wind_speed=parse_dist("0:10", "w"), mass=parse_dist("1:2", "m")), s)
    # Adding a factor leaves the others' draws as they were; each vehicle gets its own mass.
    assert [c.wind_speed for c in a] == [c.wind_speed for c in b] and [c.noise_seed for c in a] == \
        [c.noise_seed for c in b]
    assert all(c.mass is not None and len(set(c.mass)) == 3 for c in b)
    flown = apply_condition(s, b[0], "pid")
    assert flown.controller == "pid" and flown.seed == b[0].noise_seed
    assert [v.wind.speed_mps for v in flown.vehicles] == [b[0].wind_speed] * 3
    assert [v.true_params.mass_kg / v.nominal_params.mass_kg for v in flown.vehicles] == pytest.approx(b[0].mass)


@pytest.mark.slow
@pytest.mark.heavy
def test_study_is_reproducible_bit_for_bit_from_its_seed(tmp_path, capsys):
    first = _study(capsys, tmp_path / "a")
    serial = _study(capsys, tmp_path / "c", "--workers", "1")  # the same seed again, on one worker
    assert serial["runs"] == first["runs"]
    assert set(first) == {"runs", "wall_time_s", "results", "plots"}
    assert first["runs"] == 4 and first["results"].endswith("results.csv") and len(first["plots"]) == 3
    data = (tmp_path / "a" / "results.csv").read_bytes()
    assert data == (tmp_path / "c" / "results.csv").read_bytes()
    assert (tmp_path / "a" / "summary.txt").read_text() == (tmp_path / "c" / "summary.txt").read_text()
    rows = read_results(first["results"])
    assert [r["controller"] for r in rows] == ["backstepping-hosm", "pid"] * 2
    assert rows[0]["wind_speed_mps"] == rows[1]["wind_speed_mps"]  # paired: both fly the same condition
    assert rows[0]["estimator_rms"] is not None and rows[1]["estimator_rms"] is None
    assert {"formation_rms_m", "leader_rms_m", "disturbance_rate", "status", "v2_rms_x_m", "mass_factor_3"} <= set(
        rows[0])
    for p in first["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    other = _study(capsys, tmp_path / "d", "--seed", "8")
    assert (tmp_path / "d" / "results.csv").read_bytes() != data and other["runs"] == 4


@pytest.mark.slow
@pytest.mark.heavy
def test_study_on_a_dask_cluster_gives_the_same_results(tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    local = _study(capsys, tmp_path / "local", "--runs", "4")
    # Loopback only, no dashboard; a real scheduler here and two worker processes (stopped with it).
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = _study(capsys, tmp_path / "dask", "--runs", "4", "--scheduler", cluster.scheduler_address)
        # Batched: a Dask task is a batch of two runs of one controller (8 runs on 2 workers: 4 tasks).
        prefixes = cluster.scheduler.task_prefixes
        assert "fly_batch" in prefixes and "fly_task" not in prefixes
        assert prefixes["fly_batch"].state_counts["memory"] == 4  # each task came to memory once
    assert remote["runs"] == local["runs"] == 8
    assert (tmp_path / "dask" / "results.csv").read_bytes() == (tmp_path / "local" / "results.csv").read_bytes()


@pytest.mark.slow
def test_wind_sweep_reports_where_each_controller_fails(tmp_path, capsys):
    args = ["study", "--controllers", "backstepping,pid", "--sweep", "wind", "--wind-speed", "0:20", "--runs", "3",
            "--duration", "4", "--fail-error", "0.5", "--out", str(tmp_path), "--no-plots"]
    assert main(args) == 0
    text = capsys.readouterr().out
    rows = read_results(tmp_path / "results.csv")
    assert sorted({r["wind_speed_mps"] for r in rows}) == [0.0, 10.0, 20.0]
    assert len({r["noise_seed"] for r in rows}) == 1  # a sweep keeps one air
    calm = [r for r in rows if r["wind_speed_mps"] == 0.0]
    assert all(r["status"] == "ok" for r in calm)
    # 20 m/s is beyond what the tilt limit can hold (about 17 m/s): every controller loses the formation.
    assert [r["status"] != "ok" for r in rows if r["wind_speed_mps"] == 20.0] == [True, True]
    # Plain backstepping (no estimator) already loses it at 10 m/s; PID holds it there (seeded: exact).
    assert failure_speeds(rows) == {"backstepping": 10.0, "pid": 20.0}
    assert "| wind (m/s) | backstepping | pid |" in text and "| fails at | 10 m/s | 20 m/s |" in text


@pytest.mark.slow
@pytest.mark.parametrize(("extra", "message"), [
    (["--wind-speed", "10:2"], "--wind-speed: bad range '10:2': need LO <= HI"),
    (["--mass", "0:1.2"], "--mass: bad range '0:1.2': every value must be > 0"),
    (["--controllers", "pid,lqr"], "--controllers: unknown controller 'lqr'"),
    (["--runs", "zero"], "--runs: expected an integer"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, extra, message):
    out = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "study", "--runs", "1", "--out", str(tmp_path),
                          *extra], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert out.stdout == "" and "Traceback" not in out.stderr
    assert out.stderr.count("\n") == 1 and message in out.stderr, out.stderr
    assert not (tmp_path / "results.csv").exists()
