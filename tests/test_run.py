"""`gcs-formation run`: the whole SITL run as separate processes (plants, wind service, ground station).

Loopback only, free ports, every process started here stopped here, each wait bounded.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from gcs_formation import bus
from gcs_formation.log import read_log
from gcs_formation.metrics import summarize, tracking_errors
from gcs_formation.scenario import load_scenario
from gcs_formation.simulate import simulate
from tests.sitl_helpers import alive, child_pids, cmdline, free_tcp_port

PAPER = load_scenario("paper")


def gcs(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs_formation.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_run_flies_logs_and_agrees_with_simulate(tmp_path):
    log = tmp_path / "run.mcap"
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    r = gcs("run", "--scenario", "paper", "--duration", "3", "--json", "--log", str(log), "--zenoh-listen", ep,
            "--run-id", f"t{os.getpid()}a")
    assert r.returncode == 0, r.stderr
    printed = json.loads(r.stdout)
    assert printed["scenario"] == "paper" and printed["sim_time_s"] == 3.0 and r.stderr == ""  # --json: quiet
    # The numbers are the in-process path's to 1 mm RMS: the wire (float32), the broadcast wind, the
    # bus polled every period change nothing that matters.
    sim, _ = simulate(PAPER, True, duration_s=3.0)
    logged = read_log(log)
    rec = logged.record
    assert not logged.truncated and logged.status == "ok" and len(rec.t_s) == len(sim.t_s)
    diff = tracking_errors(rec) - tracking_errors(sim)
    assert np.sqrt(np.mean(diff**2, axis=0)).max() < 1e-3
    assert np.abs(rec.meas - sim.meas).max() > 0.0  # a real wire (float32) was in the loop
    for a, b in zip(printed["vehicles"], summarize(sim, "paper", 0.0, PAPER.metrics_from_s)["vehicles"],
                    strict=True):
        np.testing.assert_allclose(a["rms_error_m"], b["rms_error_m"], rtol=0, atol=1e-3)
    # The plants flew the broadcast and the log holds it; the run went through the separate processes.
    texts = [e.text for e in logged.events]
    assert sum("wind broadcast for system id" in t for t in texts) == 3
    assert any("disarmed" in t for t in texts) and logged.meta["command"] == "fly"
    # The log alone gives the very numbers the run printed.
    rv = gcs("review", str(log), "--json")
    assert rv.returncode == 0, rv.stderr
    assert json.loads(rv.stdout) == printed


@contextmanager
def long_run(tmp_path: Path, *extra: str) -> Iterator[tuple[subprocess.Popen, list[int]]]:
    """A 20 s `run` in the background, flying; yields it and its children's pids. Always reaped."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    run_id = f"t{os.getpid()}-{time.monotonic_ns()}"
    proc = subprocess.Popen([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "paper", "--log",
                             str(tmp_path / "long.mcap"), "--zenoh-listen", ep, "--run-id", run_id, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # Flying: the station's status says so (then every child is up).
        seen = bus.watch_status(run_id, config=bus.zenoh_config(connect=[ep]), idle_timeout_s=40.0)
        for status in seen:
            if status["state"] == "flying" and status["t_s"] > 0.2:
                break
        seen.close()
        kids = child_pids(proc.pid)
        assert len(kids) >= 3, kids
        yield proc, kids
    finally:
        if proc.poll() is None:
            proc.kill()  # the test failed: the children die with it (PR_SET_PDEATHSIG)
        proc.communicate(timeout=30)


def assert_all_gone(kids: list[int], lines: dict[int, str]) -> None:
    deadline = time.monotonic() + 5.0
    while any(alive(k) and cmdline(k) == lines[k] for k in kids) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = [k for k in kids if alive(k) and cmdline(k) == lines[k]]
    assert not left, [lines[k] for k in left]


def test_ctrl_c_stops_every_process_and_closes_the_log(tmp_path):
    with long_run(tmp_path) as (proc, kids):
        lines = {k: cmdline(k) for k in kids}
        assert sum("sitl_plant.cli" in c for c in lines.values()) == 3  # one plant process per vehicle
        assert any(" wind " in c for c in lines.values()) and any(" fly " in c for c in lines.values())
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130 and "interrupted" in err
        assert_all_gone(kids, lines)
    logged = read_log(tmp_path / "long.mcap")  # the station closed its log when stopped
    assert not logged.truncated and logged.status == "error: interrupted" and len(logged.record.t_s) > 0


def test_a_child_that_dies_stops_the_run_which_names_it(tmp_path):
    with long_run(tmp_path, "--vehicles-per-plant", "2") as (proc, kids):
        lines = {k: cmdline(k) for k in kids}
        plants = [k for k in kids if "sitl_plant.cli" in lines[k]]
        assert len(plants) == 2  # system ids 1, 2 and system id 3
        victim = next(k for k in plants if "--sysid 3" in lines[k])
        os.kill(victim, signal.SIGKILL)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 1, err
        assert "plant (system id 3) killed by SIGKILL" in err
        assert_all_gone(kids, lines)


def test_even_a_killed_run_leaves_no_process_behind(tmp_path):
    with long_run(tmp_path) as (proc, kids):
        lines = {k: cmdline(k) for k in kids}
        proc.kill()  # no clean-up of its own: the kernel tells each child (PR_SET_PDEATHSIG)
        proc.wait(timeout=10)
        assert_all_gone(kids, lines)


def test_the_plan_spins_the_plants_only_when_every_process_has_a_core():
    from gcs_formation.launcher import plan_run

    many = plan_run("paper", PAPER, cores=2, log=None)
    assert len(many.plants) == 3 and many.plant_config == "lockstep_spin_s = 0.0\n"
    assert plan_run("paper", PAPER, cores=8).plant_config == ""
    assert plan_run("paper", PAPER, cores=2, vehicles_per_plant=3).plant_config == ""  # 2 processes, 2 cores
    one = plan_run("paper", PAPER, cores=2, vehicles_per_plant=2, router="tcp/127.0.0.1:7446")
    assert [p.name for p in one.plants] == ["plant (system ids 1, 2)", "plant (system id 3)"]
    assert one.station_endpoint is None and all("--zenoh-router" in c.args for c in one.children)
    assert not any("--zenoh-listen" in c.args for c in one.children)
