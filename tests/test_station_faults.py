"""The station under faults (issue 5): signing on the station's side, and lost links in real time.

Every plant is a real process on loopback (free ports), stopped by its pid; every run is bounded in time.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.control.formation_controller import FormationController
from gcs_formation.metrics import formation_errors
from gcs_formation.record import FlightRecord
from gcs_formation.scenario import load_scenario
from gcs_formation.station import LEADER_HOLD_S, LOST_LINK_S, Station
from mavlink_dialect.signing import write_key_file
from tests.sitl_helpers import free_udp_ports, plant_process

ROOT = Path(__file__).resolve().parents[1]
FLY = [sys.executable, "-m", "gcs_formation.cli", "fly", "--scenario", "paper"]


def _vehicles(addresses: dict[int, tuple[str, int]]) -> list[str]:
    out = []
    for sysid, (host, port) in addresses.items():
        out += ["--vehicle", f"{sysid}={host}:{port}"]
    return out


# --- signing on the station's side --------------------------------------------------------------------


def test_signed_lockstep_flight_agrees_with_simulate_and_needs_the_key(tmp_path: Path) -> None:
    key_file = tmp_path / "fleet.key"
    write_key_file(key_file)
    keys = [a for s in (1, 2, 3) for a in ("--signing-key-file", f"{s}={key_file}")]
    with plant_process([1, 2, 3], extra=["--signing-key-file", str(key_file)]) as addresses:
        base = [*FLY, "--lockstep", "--duration", "2", "--json", *_vehicles(addresses)]
        signed = subprocess.run([*base, *keys], capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert signed.returncode == 0, signed.stderr
        # Without the key: the plant refuses every unsigned command, so nothing is configured or flown.
        unsigned = subprocess.run([*base, "--connect-timeout", "3"], capture_output=True, text=True,
                                  timeout=60, cwd=ROOT)
    assert unsigned.returncode != 0 and "system id 1" in unsigned.stderr and "Traceback" not in unsigned.stderr
    assert unsigned.stdout == ""
    sim = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "simulate", "--scenario", "paper",
                          "--duration", "2", "--json"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    a, b = json.loads(signed.stdout), json.loads(sim.stdout)
    assert a["sim_time_s"] == b["sim_time_s"] == 2.0
    for va, vb in zip(a["vehicles"], b["vehicles"], strict=True):
        assert va["sysid"] == vb["sysid"]
        np.testing.assert_allclose(va["final_error_m"], vb["final_error_m"], atol=1e-3)


@pytest.mark.parametrize("content, spec", [("abc\n", "1={path}"), (None, "1={path}"), ("ok", "0={path}"),
                                           ("ok", "9={path}")])
def test_bad_station_key_file_exits_2_with_one_line(tmp_path: Path, content: str | None, spec: str) -> None:
    path = tmp_path / "v.key"
    if content == "ok":
        write_key_file(path)
    elif content is not None:
        path.write_text(content)
    secret = path.read_text().strip() if path.exists() else "no such key"
    args = [*FLY, "--lockstep", "--vehicle", "1=127.0.0.1:9", "--vehicle", "2=127.0.0.1:9",
            "--vehicle", "3=127.0.0.1:9", "--signing-key-file", spec.format(path=path)]
    r = subprocess.run(args, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--signing-key-file" in lines[0], r.stderr
    assert secret not in r.stderr + r.stdout


# --- lost links in real time --------------------------------------------------------------------------


@contextlib.contextmanager
def plants_one_per_vehicle(sysids: list[int]) -> Iterator[tuple[dict[int, tuple[str, int]], dict[int, int]]]:
    """A real-time plant process per vehicle; yields ({sysid: address}, {sysid: pid}); all stopped by pid."""
    ports = free_udp_ports(len(sysids))
    procs: dict[int, subprocess.Popen[bytes]] = {}
    try:
        for sysid, port in zip(sysids, ports, strict=True):
            procs[sysid] = subprocess.Popen([sys.executable, "-m", "sitl_plant.cli", "--listen", f"127.0.0.1:{port}",
                                             "--sysid", str(sysid)], cwd=ROOT, stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL)
        yield ({s: ("127.0.0.1", p) for s, p in zip(sysids, ports, strict=True)},
               {s: p.pid for s, p in procs.items()})
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.terminate()
        for proc in procs.values():
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


def _fly_and_kill(victim: int, duration_s: float, kill_at_s: float = 2.0
                  ) -> tuple[Station, FlightRecord, list[tuple[float, str]], float]:
    """Fly the paper scenario in real time, one plant per vehicle; SIGKILL `victim`'s plant at `kill_at_s`
    of flight. Returns the station, its record, its (t_s, text) log and the flight time of the kill."""
    s = load_scenario("paper")
    events: list[tuple[float, str]] = []
    killed: list[float] = []
    with plants_one_per_vehicle([1, 2, 3]) as (addresses, pids):
        station = Station(s, addresses, log=lambda text: events.append((station.t_s, text)))
        flying = threading.Event()

        def killer() -> None:
            deadline = time.monotonic() + 25.0
            while time.monotonic() < deadline and not flying.is_set():
                if station.state == "flying" and station.t_s >= kill_at_s:
                    os.kill(pids[victim], signal.SIGKILL)
                    killed.append(station.t_s)
                    return
                time.sleep(0.005)

        thread = threading.Thread(target=killer, daemon=True)
        try:
            station.connect(10.0)
            station.configure()
            station.arm()
            thread.start()
            rec = station.fly(FormationController(s), lockstep=False, duration_s=duration_s)
        finally:
            flying.set()
            thread.join(5.0)
            station.close()
    assert killed, "the plant was never killed"
    return station, rec, events, killed[0]


def _lost_report(events: list[tuple[float, str]], sysid: int, kill_t: float) -> float:
    lost = [(t, text) for t, text in events if text.startswith("lost link")]
    assert [text for _, text in lost] == [f"lost link: system id {sysid}"], events  # once, by system id
    delay = lost[0][0] - kill_t
    # Reported when the silence passes LOST_LINK_S (1 s): within a second of it, with scheduling margin.
    assert LOST_LINK_S - 0.01 <= delay < LOST_LINK_S + 0.25, delay
    return lost[0][0]


def test_a_follower_lost_in_flight_is_reported_and_the_rest_fly_on() -> None:
    station, rec, events, kill_t = _fly_and_kill(victim=3, duration_s=8.0)
    _lost_report(events, 3, kill_t)
    assert station.lost == {3}
    # The leader flew the path to its waypoint at t = 8 s, (1, 1, 1), and the other follower kept formation.
    assert rec.t_s[-1] == pytest.approx(8.0, abs=0.01)
    np.testing.assert_allclose(rec.meas[-1, 0, 0:3], [1.0, 1.0, 1.0], atol=0.3)
    err = formation_errors(rec.meas[-1], 0, rec.offsets[-1], False)
    assert err[1] < 0.3, err
    # Then the live vehicles landed and were disarmed.
    assert [lk.armed for lk in station.links[:2]] == [False, False]
    assert all(lk.frame is not None and lk.frame.on_ground for lk in station.links[:2])


def test_the_leader_lost_in_flight_followers_hold_then_land() -> None:
    station, rec, events, kill_t = _fly_and_kill(victim=1, duration_s=10.0)
    lost_t = _lost_report(events, 1, kill_t)
    assert any("followers hold formation" in text for _, text in events), events
    assert station.lost == {1}
    # The scenario part ends after the hold, not at 10 s.
    assert rec.t_s[-1] == pytest.approx(lost_t + LEADER_HOLD_S, abs=0.05)
    # In the last second of the hold the followers are (nearly) still, in the air, in formation on the
    # leader's last position (the record shows the frozen leader in its row).
    hold = rec.t_s >= rec.t_s[-1] - 1.0
    speeds = np.linalg.norm(rec.meas[hold][:, 1:3, 3:6], axis=2)
    assert speeds.max() < 0.3, speeds.max()
    assert rec.meas[-1, 1:3, 2].min() > 0.15
    assert np.abs(rec.meas[hold][:, 0, 0:3] - rec.meas[-1, 0, 0:3]).max() == 0.0
    err = formation_errors(rec.meas[-1], 0, rec.offsets[-1], False)
    assert np.nanmax(err) < 0.3, err
    # Then they landed and were disarmed.
    assert [lk.armed for lk in station.links[1:]] == [False, False]
    assert all(lk.frame is not None and lk.frame.on_ground for lk in station.links[1:])
