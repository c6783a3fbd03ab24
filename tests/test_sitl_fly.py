"""The SITL path: `fly --lockstep` against a real plant process agrees with `simulate`."""

import json
import subprocess
import sys

import numpy as np
import pytest

from gcs_formation.log.metrics import summarize, tracking_errors
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate
from tests.sitl_helpers import fly_station, free_udp_ports, plant_process

pytestmark = pytest.mark.slow  # every test runs sitl-plant (and gcs-formation) processes


@pytest.mark.heavy
def test_lockstep_sitl_agrees_with_in_process_within_1mm():
    s = load_scenario("paper")
    duration = 4.0
    with plant_process([1, 2, 3]) as addresses:
        rec, station = fly_station(s, addresses, duration)
    # The station's pacing took the period's frames as rows (`FleetIO.rows`), to the last period; the
    # reference runs (`tests/test_reference_runs.py`) hold those to the per-frame stacks' bits.
    assert station._io.rows_served > 0.9 * len(rec.t_s)
    sim, _ = simulate(s, True, duration_s=duration)
    assert len(rec.t_s) == len(sim.t_s)
    win = rec.t_s >= 3.0
    diff = tracking_errors(rec)[win] - tracking_errors(sim)[win]
    rms = np.sqrt(np.mean(diff**2, axis=0))
    assert rms.max() < 1e-3, rms
    # The wire really was in the loop: float32 rounding leaves a trace, a bypass would not.
    assert np.abs(rec.meas - sim.meas).max() > 0.0
    # The vehicles climbed and flew the path.
    assert rec.meas[-1, 0, 2] > 0.9
    a, b = summarize(rec, s.name, 0.0), summarize(sim, s.name, 0.0)
    for va, vb in zip(a["vehicles"], b["vehicles"], strict=True):
        np.testing.assert_allclose(va["rms_error_m"], vb["rms_error_m"], atol=1e-3)


def test_fly_names_the_vehicles_that_do_not_answer():
    ports = free_udp_ports(3)
    args = [sys.executable, "-m", "gcs_formation.cli", "fly", "--scenario", "paper", "--lockstep",
            "--connect-timeout", "6"]
    for sysid, port in zip((1, 2, 3), ports, strict=True):
        args += ["--vehicle", f"{sysid}=127.0.0.1:{port}"]
    with plant_process([2]) as addr:
        args += ["--vehicle", f"2=127.0.0.1:{addr[2][1]}"]
        out = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "system id 1, 3" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.heavy
def test_fly_cli_json_short_flight():
    with plant_process([1, 2, 3]) as addresses:
        args = [sys.executable, "-m", "gcs_formation.cli", "fly", "--scenario", "paper", "--lockstep",
                "--duration", "2", "--json"]
        for sysid, (host, port) in addresses.items():
            args += ["--vehicle", f"{sysid}={host}:{port}"]
        out = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["sim_time_s"] == 2.0 and [v["sysid"] for v in summary["vehicles"]] == [1, 2, 3]
