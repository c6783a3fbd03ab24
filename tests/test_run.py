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
import pytest

from gcs_formation.bus import operator
from gcs_formation.log.metrics import summarize, tracking_errors
from gcs_formation.log.reader import read_log
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate
from sitl_plant.bus import session
from sitl_plant.bus.envelope import BusTimeoutError
from tests.log_helpers import all_log_bytes
from tests.sitl_helpers import alive, child_pids, cmdline
from tests.zenoh_helpers import loopback_endpoint

PAPER = load_scenario("paper")


def gcs(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs_formation.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
@pytest.mark.heavy
def test_run_flies_logs_and_agrees_with_simulate(tmp_path):
    log = tmp_path / "run.mcap"
    ep = loopback_endpoint()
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


def _sigint_ignored() -> None:
    """Started with SIGINT ignored, as a non-interactive shell starts a background job (and as a test
    worker once left it): `run` must stop on Ctrl-C all the same."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextmanager
def long_run(tmp_path: Path, *extra: str) -> Iterator[tuple[subprocess.Popen, list[int]]]:
    """A 60 s `run` in the background, flying; yields it and its children's pids. Always reaped. (The
    tests stop it early; 60 s, not the scenario's 20, so that a loaded machine's slow status watch
    still finds it flying: a CI run once sent its SIGINT to a run that had already ended.)"""
    ep = loopback_endpoint()
    run_id = f"t{os.getpid()}-{time.monotonic_ns()}"
    proc = subprocess.Popen([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "paper",
                             "--duration", "60", "--log", str(tmp_path / "long.mcap"), "--zenoh-listen", ep,
                             "--run-id", run_id, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_sigint_ignored)
    try:
        _wait_flying(proc, run_id, ep)
        kids = child_pids(proc.pid)
        assert len(kids) >= 3, kids
        yield proc, kids
    finally:
        if proc.poll() is None:
            proc.kill()  # the test failed: the children die with it (PR_SET_PDEATHSIG)
        proc.communicate(timeout=30)


def _wait_flying(proc: subprocess.Popen, run_id: str, ep: str, within_s: float = 240.0) -> None:
    """Until the station's status says it flies (then every child is up). A run that ends first fails
    the test at once, with its stderr; a live one is waited for up to `within_s`, not a fixed idle
    time: beside a real-time test (a higher priority) five processes starting may get a tenth of a
    core, and a CI run once took over 40 s to its first status."""
    deadline = time.monotonic() + within_s
    with session.open_session(session.zenoh_config(connect=[ep])) as s:
        while True:
            try:
                for status in operator.watch_status(run_id, session=s, idle_timeout_s=2.0):
                    if status["state"] == "flying" and status["t_s"] > 0.2:
                        return
            except BusTimeoutError:
                pass
            if proc.poll() is not None:
                pytest.fail(f"the run ended (exit {proc.returncode}) before it flew: {proc.communicate()[1]}")
            if time.monotonic() > deadline:
                pytest.fail(f"the run was not flying within {within_s:g} s")


def assert_all_gone(kids: list[int], lines: dict[int, str]) -> None:
    deadline = time.monotonic() + 5.0
    while any(alive(k) and cmdline(k) == lines[k] for k in kids) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = [k for k in kids if alive(k) and cmdline(k) == lines[k]]
    assert not left, [lines[k] for k in left]


@pytest.mark.slow
@pytest.mark.heavy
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


@pytest.mark.slow
@pytest.mark.heavy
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


@pytest.mark.slow
def test_even_a_killed_run_leaves_no_process_behind(tmp_path):
    with long_run(tmp_path) as (proc, kids):
        lines = {k: cmdline(k) for k in kids}
        proc.kill()  # no clean-up of its own: the kernel tells each child (PR_SET_PDEATHSIG)
        proc.wait(timeout=10)
        assert_all_gone(kids, lines)


def test_the_plan_spins_the_plants_only_when_every_process_has_a_core():
    from gcs_formation.run.launcher import plan_run

    many = plan_run("paper", PAPER, cores=2, log=None)
    assert len(many.plants) == 3 and many.plant_config == "lockstep_spin_s = 0.0\n"
    assert plan_run("paper", PAPER, cores=8).plant_config == ""
    assert plan_run("paper", PAPER, cores=2, vehicles_per_plant=3).plant_config == ""  # 2 processes, 2 cores
    one = plan_run("paper", PAPER, cores=2, vehicles_per_plant=2, router="tcp/127.0.0.1:7446")
    assert [p.name for p in one.plants] == ["plant (system ids 1, 2)", "plant (system id 3)"]
    assert one.station_endpoint is None and all("--zenoh-router" in c.args for c in one.children)
    assert not any("--zenoh-listen" in c.args for c in one.children)


# --- signed links in a run ------------------------------------------------------------------------------


def _keys(tmp_path: Path) -> dict[int, Path]:
    from mavlink_dialect.signing import write_key_file

    keys = {}
    for sysid in (1, 2, 3):
        keys[sysid] = tmp_path / f"v{sysid}.key"
        write_key_file(keys[sysid])
    return keys


@pytest.mark.slow
@pytest.mark.heavy
def test_a_signed_run_flies_as_simulate_does_and_never_shows_a_key(tmp_path):
    from mavlink_dialect.signing import key_id, load_key

    keys = _keys(tmp_path)
    log = tmp_path / "signed.mcap"
    ep = loopback_endpoint()
    specs = [a for s, p in keys.items() for a in ("--signing-key-file", f"{s}={p}")]
    # Two plant processes: one vehicle's key is the process's, the other's comes with its --vehicle.
    r = gcs("run", "--scenario", "paper", "--duration", "3", "--json", "--log", str(log), "--zenoh-listen", ep,
            "--run-id", f"t{os.getpid()}s", "--vehicles-per-plant", "2", *specs)
    assert r.returncode == 0, r.stderr
    printed = json.loads(r.stdout)
    # Signing changes nothing in the numbers: the in-process path's to 1 mm RMS, as unsigned.
    sim, _ = simulate(PAPER, True, duration_s=3.0)
    for a, b in zip(printed["vehicles"], summarize(sim, "paper", 0.0, PAPER.metrics_from_s)["vehicles"],
                    strict=True):
        np.testing.assert_allclose(a["rms_error_m"], b["rms_error_m"], rtol=0, atol=1e-3)
    logged = read_log(log)
    assert logged.status == "ok" and len(logged.record.t_s) == len(sim.t_s)
    texts = [e.text for e in logged.events]
    for sysid, path in keys.items():  # the log names each key by its id
        assert f"signed link to system id {sysid} (key id {key_id(load_key(path))})" in texts
    # Never a key: not printed, not in the log (any record, decompressed).
    everything = r.stdout.encode() + r.stderr.encode() + all_log_bytes(log) + log.read_bytes()
    for path in keys.values():
        key = load_key(path)
        assert key.hex().encode() not in everything and key.hex().upper().encode() not in everything
        assert key not in everything


def test_the_plan_passes_key_files_never_keys():
    import tempfile

    from gcs_formation.run.launcher import plan_run
    from mavlink_dialect.signing import write_key_file

    with tempfile.TemporaryDirectory() as d:
        keys = {}
        for sysid in (1, 2, 3):
            keys[sysid] = Path(d) / f"v{sysid}.key"
            write_key_file(keys[sysid])
        plan = plan_run("paper", PAPER, vehicles_per_plant=2, signing_keys=keys)
        hexes = [p.read_text().strip() for p in keys.values()]
    lines = [" ".join(c.args) for c in plan.children]
    assert not any(h in line for h in hexes for line in lines)
    assert f"--signing-key-file {keys[1]}" in lines[0] and f"signing_key_file={keys[2]}" in lines[0]
    assert f"--signing-key-file {keys[3]}" in lines[1]
    station = " ".join(plan.station.args)
    assert all(f"--signing-key-file {s}={p}" in station for s, p in keys.items())


def test_fresh_keys_are_private_and_deleted(tmp_path, monkeypatch):
    import stat
    import tempfile

    from gcs_formation.run.launcher import fresh_keys
    from mavlink_dialect.signing import load_key

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with fresh_keys([1, 2, 3]) as keys:
        directory = keys[1].parent
        assert directory.parent == tmp_path and stat.S_IMODE(directory.stat().st_mode) == 0o700
        assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in keys.values())
        assert len({load_key(p) for p in keys.values()}) == 3  # one key each
    assert not directory.exists()
    with pytest.raises(RuntimeError), fresh_keys([1]) as keys:
        raise RuntimeError("the run failed")
    assert not keys[1].parent.exists()


@pytest.mark.slow
@pytest.mark.heavy
def test_run_sign_flies_with_fresh_keys_shows_their_ids_and_deletes_them(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    ep = loopback_endpoint()
    r = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "paper", "--duration", "1",
                        "--no-log", "--sign", "--vehicles-per-plant", "3", "--zenoh-listen", ep,
                        "--run-id", f"t{os.getpid()}f"], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "TMPDIR": str(tmp)})
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stderr.splitlines() if ln.startswith("signed links"))
    assert [f"system id {s} key id" in line for s in (1, 2, 3)] == [True] * 3 and "fresh keys" in line
    assert not list(tmp.glob("skein-keys-*"))  # deleted at the end


@pytest.mark.slow
@pytest.mark.parametrize("which, expected", [
    ("one", "no key for system id 2, 3"),
    ("stranger", "system id 9 is not a vehicle of the scenario"),
    ("bad", "expected a 32-byte key"),
])
def test_bad_run_signing_options_exit_2_with_one_line(tmp_path, which, expected):
    keys = _keys(tmp_path)
    bad = tmp_path / "bad.key"
    bad.write_text("abc\n")
    specs = {"one": [f"1={keys[1]}"], "stranger": [f"{s}={p}" for s, p in keys.items()] + [f"9={keys[1]}"],
             "bad": [f"1={bad}", f"2={keys[2]}", f"3={keys[3]}"]}[which]
    r = gcs("run", "--scenario", "paper", "--no-log", *[a for s in specs for a in ("--signing-key-file", s)],
            timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and expected in lines[0], r.stderr
    assert not any(p.read_text().strip() in r.stderr for p in keys.values())
