"""`gcs-formation review`: the summary from a log alone equals the run's, figures, CSV, overlays, bad files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.log.reader import read_log
from gcs_formation.log.review import csv_columns

DURATION = "4"


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs_formation.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("review")
    out = {}
    for name, extra in (("with", []), ("without", ["--no-estimation"])):
        path = d / f"{name}.mcap"
        r = cli("simulate", "--scenario", "paper", "--duration", DURATION, "--json", "--log", str(path), *extra)
        assert r.returncode == 0, r.stderr
        out[name] = (path, json.loads(r.stdout))
    out["dir"] = d
    return out


def assert_same_summary(a: dict, b: dict, tol: float = 1e-6) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if key == "vehicles":
            assert len(a[key]) == len(b[key])
            for va, vb in zip(a[key], b[key], strict=True):
                assert va.keys() == vb.keys()
                for k in va:
                    if isinstance(va[k], list):
                        np.testing.assert_allclose(va[k], vb[k], rtol=0, atol=tol, err_msg=k)
                    elif isinstance(va[k], float):
                        assert abs(va[k] - vb[k]) <= tol, k
                    else:
                        assert va[k] == vb[k], k
        elif isinstance(a[key], float):
            assert abs(a[key] - b[key]) <= tol, key
        else:
            assert a[key] == b[key], key


@pytest.mark.slow
def test_review_json_prints_the_numbers_the_run_printed(logs):
    path, printed = logs["with"]
    r = cli("review", str(path), "--json")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    reviewed = json.loads(r.stdout)
    assert_same_summary(printed, reviewed)
    assert reviewed["estimation"] is True and reviewed["sim_time_s"] == float(DURATION)
    # The numbers are a real flight's, not zeros that would also agree.
    assert max(v["rms_error_m"][0] for v in reviewed["vehicles"]) > 1e-3


@pytest.mark.slow
def test_review_writes_figures_and_csv_and_overlays_two_runs(logs, tmp_path):
    (a, pa), (b, pb) = logs["with"], logs["without"]
    plots, csv = tmp_path / "plots", tmp_path / "csv"
    r = cli("review", str(a), str(b), "--plots", str(plots), "--csv", str(csv))
    assert r.returncode == 0, r.stderr
    assert "RMS error" in r.stdout and "with (HOSM)" in r.stdout and "without (no HOSM)" in r.stdout
    names = ["fig3_paths", "fig4_positions", "fig5_formation_errors", "fig6_attitude", "fig7_estimator_x",
             "fig8_estimator_y", "fig9_estimator_z"]
    for name in names:
        png = plots / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert png.stat().st_size > 30_000, name  # drawn lines, not an empty canvas
    # One CSV per vehicle per run, exact to the last bit (17 significant digits).
    rec = read_log(a).record
    for i, sysid in enumerate(rec.sysids):
        f = csv / f"with_sysid{sysid}.csv"
        header = f.read_text().split("\n", 1)[0].split(",")
        data = np.loadtxt(f, delimiter=",", skiprows=1)
        names_i, expected = csv_columns(rec, i)
        assert header == names_i and data.shape == expected.shape == (len(rec.t_s), len(names_i))
        assert np.array_equal(data, expected, equal_nan=True)
        assert (csv / f"without_sysid{sysid}.csv").exists()
    # --json with two logs: the list of both summaries, each the run's own.
    r = cli("review", str(a), str(b), "--json")
    assert r.returncode == 0, r.stderr
    both = json.loads(r.stdout)
    assert isinstance(both, list) and len(both) == 2
    assert_same_summary(pa, both[0])
    assert_same_summary(pb, both[1])
    assert both[1]["estimation"] is False


@pytest.mark.slow
def test_truncated_log_is_reviewed_as_far_as_it_goes_with_a_warning(logs, tmp_path):
    path, _ = logs["with"]
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[:int(len(data) * 0.9)])
    r = cli("review", str(cut), "--json")
    assert r.returncode == 0, r.stderr
    assert "warning" in r.stderr and "truncated" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    s = json.loads(r.stdout)
    assert 3.0 < s["sim_time_s"] < float(DURATION)
    assert [v["sysid"] for v in s["vehicles"]] == [1, 2, 3]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["random", "missing", "text", "empty"])
def test_foreign_or_missing_file_exits_2_with_one_line(tmp_path, kind):
    path = tmp_path / "x.mcap"
    if kind == "random":
        path.write_bytes(os.urandom(10_000))
    elif kind == "text":
        path.write_text("[scenario]\nname = 'not a log'\n")
    elif kind == "empty":
        path.write_bytes(b"")
    r = cli("review", str(path))
    assert r.returncode == 2
    assert r.stdout == "" and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gcs-formation: error:") and str(path) in lines[0]


@pytest.mark.slow
def test_log_option_with_an_unwritable_path_exits_2(tmp_path):
    r = cli("simulate", "--scenario", "paper", "--duration", "0.1", "--log", str(tmp_path / "no" / "x.mcap"))
    assert r.returncode == 2 and "cannot write" in r.stderr and "Traceback" not in r.stderr


def test_a_run_that_fails_still_closes_its_log(tmp_path):
    """An exception inside the logged block: the file is complete, with the error as status and event."""
    from gcs_formation.log.writer import McapLogger, run_metadata
    from gcs_formation.scenario.parse import load_scenario
    from gcs_formation.simulate import simulate

    s = load_scenario("paper")
    path = Path(tmp_path / "failed.mcap")

    class BoomError(RuntimeError):
        pass

    class Failing(McapLogger):
        def step(self, rec, k):
            super().step(rec, k)
            if k == 300:
                raise BoomError("at period 300")

    with pytest.raises(BoomError), Failing(path, run_metadata(s, True, "simulate")) as logger:
        simulate(s, True, duration_s=1.0, sink=logger)
    log = read_log(path)
    assert not log.truncated and log.status == "error: BoomError: at period 300"
    assert len(log.record.t_s) == 301 and log.events[-1].text.startswith("run stopped: BoomError")
