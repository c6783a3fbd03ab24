"""Issue 14: a formation whose leader is flown by someone else. MAVSDK (the `test` extra) flies the leader
through a take-off, the paper's square as a mission and a landing; `gcs-formation fly --external-leader`
flies the paper's two followers around it in real time from the leader's telemetry. Everything runs in
one loopback-only network namespace (`tests/clients/external_leader_flight.py`)."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.log.metrics import tracking_errors
from gcs_formation.log.reader import read_log
from tests.sitl_helpers import ROOT, in_loopback_namespace

SCENARIO = ROOT / "tests" / "data" / "external_leader.toml"


@pytest.mark.slow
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
    # The followers, from the leader's take-off to the start of its landing: within 10 cm RMS.
    err = tracking_errors(rec)[up[0]:up[-1] + 1]
    for i in range(rec.n_vehicles):
        if i != rec.leader:
            rms = float(np.sqrt(np.mean(np.sum(err[:, i] ** 2, axis=1))))
            assert rms < 0.10, (rec.sysids[i], rms)
    # The log says who flew the leader, and how; nothing of ours was recorded as sent to it.
    texts = [e.text for e in lg.events]
    assert "--external-leader" in lg.command
    assert any("leader (system id 1) flown by someone else" in t for t in texts), texts
    assert "system id 1: flown in MISSION" in texts and "system id 1: flown in TAKEOFF" in texts
    assert any("the leader (system id 1) landed: the followers land" in t for t in texts)
    assert np.isnan(rec.cmd[:, rec.leader]).all()
    # `review` shows the leader as flown: its path in the CSV is the telemetry's.
    out = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "review", str(log), "--csv", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    with open(tmp_path / "external_sysid1.csv") as f:
        rows = list(csv.DictReader(f))
    z = np.array([float(row["pos_enu_z"]) for row in rows])
    assert np.allclose(z, lead[:, 2], atol=1e-9) and z.max() > 0.9
