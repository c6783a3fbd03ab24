"""Issue 14: a formation whose leader is flown by someone else. MAVSDK (the `test` extra) flies the leader
through a take-off, the paper's square as a mission and a landing; `gcs-formation fly --external-leader`
flies the paper's two followers around it in real time from the leader's telemetry. Everything runs in
one loopback-only network namespace (`tests/clients/external_leader_flight.py`)."""

from __future__ import annotations

import csv
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.formation_controller import FormationController
from gcs_formation.log.metrics import tracking_errors
from gcs_formation.log.reader import read_log
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.station.flight import Station
from tests.sitl_helpers import ROOT, free_udp_ports, in_loopback_namespace, plant_process

SCENARIO = ROOT / "tests" / "data" / "external_leader.toml"


@pytest.mark.slow
@pytest.mark.alone
def test_followers_hold_the_paper_formation_around_a_leader_flown_by_mavsdk(tmp_path: Path) -> None:
    pytest.importorskip("mavsdk")
    log = tmp_path / "external.mcap"
    r = in_loopback_namespace("tests.clients.external_leader_flight", 300.0, [str(SCENARIO), str(log)])
    assert r["station_flying"] and r["station_early_exit"] is None, r
    assert r["takeoff_s"] is not None and r["mission_mode"] and r["mission_s"] is not None, r
    assert r["landed_disarmed_s"] is not None and r["station_rc"] == 0, r
    lg = read_log(log)
    rec = lg.record
    # The leader as flown, from its telemetry: up to 1 m, round the square, down again.
    lead = rec.meas[:, rec.leader, 0:3]
    up = np.nonzero(lead[:, 2] > 0.9)[0]
    assert len(up) and lead[:, 2].max() < 1.2
    for corner in ((1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.0, 0.0)):
        assert np.min(np.hypot(lead[up, 0] - corner[0], lead[up, 1] - corner[1])) < 0.15, corner
    # The followers, from the leader's take-off to the start of its landing: within 10 cm RMS; the
    # station's own summary, over the whole recorded flight from 3 s, within 10 cm on every axis.
    err = tracking_errors(rec)[up[0]:up[-1] + 1]
    for i in range(rec.n_vehicles):
        if i != rec.leader:
            rms = float(np.sqrt(np.mean(np.sum(err[:, i] ** 2, axis=1))))
            assert rms < 0.10, (rec.sysids[i], rms)
    for v in r["summary"]["vehicles"]:
        assert max(v["rms_error_m"]) < 0.10, v
    # The log says who flew the leader, and how; nothing of ours was recorded as sent to it.
    texts = [e.text for e in lg.events]
    assert "--external-leader" in lg.command
    assert any("leader (system id 1) flown by someone else" in t for t in texts), texts
    assert "system id 1: flown in MISSION" in texts and "system id 1: flown in TAKEOFF" in texts
    assert any("the leader (system id 1) is landing: the followers land" in t for t in texts)
    assert np.isnan(rec.cmd[:, rec.leader]).all()
    # `review` shows the leader as flown: its path in the CSV is the telemetry's.
    out = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "review", str(log), "--csv", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    with open(tmp_path / "external_sysid1.csv") as f:
        rows = list(csv.DictReader(f))
    z = np.array([float(row["pos_enu_z"]) for row in rows])
    assert np.allclose(z, lead[:, 2], atol=1e-9) and z.max() > 0.9


@pytest.mark.slow
def test_an_external_leader_whose_telemetry_stops_is_a_lost_leader() -> None:
    """Real time: the leader's plant (on the ground, pushing its telemetry to the station) is killed at
    2 s; the station reports it lost, the followers hold, then land and are disarmed, and nothing is
    ever sent to the leader."""
    s = load_scenario(str(SCENARIO))
    listen = free_udp_ports(1)[0]
    lead = plant_process([1], lockstep=False, extra=["--out", f"127.0.0.1:{listen}"])
    lead.__enter__()
    events: list[tuple[float, str]] = []
    try:
        with plant_process([2, 3], lockstep=False) as followers:
            station = Station(s, followers, log=lambda text: events.append((station.t_s, text)),
                              external_leader=("127.0.0.1", listen))
            killed = threading.Event()

            def killer() -> None:
                deadline = time.monotonic() + 60.0
                while time.monotonic() < deadline and not (station.state == "flying" and station.t_s >= 2.0):
                    time.sleep(0.01)
                lead.__exit__(None, None, None)
                killed.set()

            thread = threading.Thread(target=killer, daemon=True)
            try:
                station.connect(10.0)
                station.configure()
                station.wait_for_leader(10.0)
                station.arm()
                thread.start()
                rec = station.fly(FormationController(s), lockstep=False, duration_s=10.0)
            finally:
                thread.join(70.0)
                station.close()
    finally:
        if not killed.is_set():
            lead.__exit__(None, None, None)
    texts = [text for _, text in events]
    assert "lost link: system id 1" in texts and any("leader lost: followers hold" in t for t in texts), texts
    assert rec.t_s[-1] < 6.0  # held 2 s after the loss was seen, then landed
    assert [lk.armed for lk in station.links[1:]] == [False, False] and station.lost == {1}
