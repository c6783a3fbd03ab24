"""The operator's bus against a running ground station (`fly` with its bus, lockstep, real plants):
`status`, `land`, `hold`/`resume`, a trajectory and offsets changed in flight; and the plant flying
the wind broadcast.

Loopback only, free ports, every process started here stopped here, each wait bounded.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs_formation.bus import operator
from gcs_formation.bus.wind_service import run_wind_service
from gcs_formation.log.metrics import tracking_errors
from gcs_formation.log.reader import LogContents, read_log
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.scenario.trajectory import WaypointTrajectory
from gcs_formation.station.links import VehicleLink
from sitl_plant.bus import envelope, session
from sitl_plant.bus.wind import WindModel
from sitl_plant.physics.wind import PaperWind, WindParams
from tests.sitl_helpers import plant_process
from tests.zenoh_helpers import loopback_endpoint

pytestmark = pytest.mark.slow  # every test runs gcs-formation and sitl-plant processes

PAPER = load_scenario("paper")
NEW_L3 = [2.0, -0.6, 0.2]
"""Follower 3's new offset in flight (the paper's is [2.0, 0.1, 0.2])."""
PY = sys.executable
_ids = iter(range(1000))


def gcs(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "gcs_formation.cli", *args], capture_output=True, text=True, timeout=timeout)


@dataclass
class Flight:
    """A ground station flying the paper scenario in lockstep, with its operator bus."""

    proc: subprocess.Popen
    run_id: str
    bus_args: list[str]
    """How an operator reaches it (--zenoh-connect EP or --zenoh-router EP)."""
    config: Any
    log: Path
    statuses: list[dict] = field(default_factory=list)

    def op(self, *args: str) -> subprocess.CompletedProcess:
        return gcs(*args, "--run-id", self.run_id, *self.bus_args)

    def wait(self, cond: Callable[[dict], bool], timeout_s: float = 40.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.statuses and cond(self.statuses[-1]):
                return self.statuses[-1]
            assert self.proc.poll() is None, self.proc.communicate()[1]
            time.sleep(0.02)
        raise AssertionError(f"timed out; last status {self.statuses[-1:] or None}")

    def finish(self, timeout_s: float = 40.0) -> tuple[dict, LogContents]:
        out, err = self.proc.communicate(timeout=timeout_s)
        assert self.proc.returncode == 0, err
        return json.loads(out), read_log(self.log)


@contextmanager
def flight(tmp_path: Path, router: str | None = None) -> Iterator[Flight]:
    run_id = f"t{os.getpid()}-{next(_ids)}"
    if router is None:
        ep = loopback_endpoint()
        station_bus, bus_args = ["--zenoh-listen", ep], ["--zenoh-connect", ep]
        config = session.zenoh_config(connect=[ep])
    else:
        station_bus = bus_args = ["--zenoh-router", router]
        config = session.zenoh_config(router=router)
    log = tmp_path / f"{run_id}.mcap"
    with plant_process([1, 2, 3]) as addresses:
        args = [PY, "-m", "gcs_formation.cli", "fly", "--scenario", "paper", "--lockstep", "--json", "--log", str(log),
                "--run-id", run_id, *station_bus, "--connect-timeout", "20"]
        for sysid, (host, port) in addresses.items():
            args += ["--vehicle", f"{sysid}={host}:{port}"]
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        f = Flight(proc, run_id, bus_args, config, log)
        stop = threading.Event()

        def collect() -> None:  # every status the station publishes, until it has gone
            while not stop.is_set() and proc.poll() is None:
                try:
                    for s in operator.watch_status(run_id, config=config, idle_timeout_s=1.0):
                        f.statuses.append(s)
                        if stop.is_set():
                            return
                except envelope.BusTimeoutError:
                    continue

        watcher = threading.Thread(target=collect, daemon=True)
        watcher.start()
        try:
            yield f
        finally:
            stop.set()
            if proc.poll() is None:
                proc.terminate()
            proc.communicate(timeout=30)
            watcher.join(10.0)


def k_at(logged: LogContents, t_s: float) -> int:
    return int(np.searchsorted(logged.record.t_s, t_s - 1e-9))


@pytest.mark.heavy
def test_status_and_land_through_a_router(tmp_path):
    ep = loopback_endpoint()
    router = subprocess.Popen([PY, "-m", "gcs_formation.cli", "router", "--listen", ep], stderr=subprocess.PIPE,
                              text=True)
    try:
        assert "routing on" in router.stderr.readline()
        with flight(tmp_path, router=ep) as f:
            f.wait(lambda s: s["state"] == "flying" and s["t_s"] > 2.0)
            r = f.op("status", "--once", "--json")
            assert r.returncode == 0, r.stderr
            s = json.loads(r.stdout)
            assert s["schema"] == "skein.status" and s["state"] == "flying"
            assert [v["sysid"] for v in s["vehicles"]] == [1, 2, 3]
            assert all(v["link_ok"] and v["armed"] and v["mode"] == "active" for v in s["vehicles"])
            assert s["vehicles"][0]["formation_error_m"] is None
            assert all(0.0 <= v["formation_error_m"] < 1.0 for v in s["vehicles"][1:])
            assert s["vehicles"][0]["pos_enu_m"][2] > 0.3  # climbing
            table = f.op("status", "--count", "2")
            assert table.returncode == 0 and table.stdout.count("state flying") == 2 and "leader" in table.stdout
            r = f.op("land", "--wait")
            assert r.returncode == 0, r.stderr
            assert "land: ok: landing from t = " in r.stdout and "every vehicle disarmed" in r.stdout
            summary, logged = f.finish()
            t_land = float(re.search(r"landing from t = ([\d.]+) s", r.stdout).group(1))
            assert summary["sim_time_s"] == pytest.approx(t_land, abs=1e-9) and t_land < 19.0  # the flight ended there
            last = f.statuses[-1]
            assert last["state"] == "landed" and last["t_s"] > t_land
            assert all(not v["armed"] and v["pos_enu_m"][2] < 0.1 for v in last["vehicles"])
            texts = [e.text for e in logged.events]
            assert "operator: land: ok: " + r.stdout.split("ok: ", 1)[1].splitlines()[0] in texts
            assert sum("landed, rotors stopped" in t for t in texts) == 3 and texts[-1] == "disarmed"
            r = f.op("land", "--timeout", "1")  # nobody left to answer
            assert r.returncode == 3 and "no answer" in r.stderr
    finally:
        router.terminate()
        router.communicate(timeout=10)


@pytest.mark.heavy
def test_hold_then_resume_time_shifted(tmp_path):
    with flight(tmp_path) as f:
        f.wait(lambda s: s["state"] == "flying" and s["t_s"] > 4.0)
        r = f.op("resume")
        assert r.returncode == 1 and "refused: not holding" in r.stderr
        r = f.op("hold")
        assert r.returncode == 0, r.stderr
        t_hold = float(re.search(r"holding at t = ([\d.]+) s", r.stdout).group(1))
        f.wait(lambda s: s["state"] == "holding" and s["t_s"] > t_hold + 2.5)
        assert f.op("hold").stdout.startswith("hold: ok: already holding")
        r = f.op("resume")
        assert r.returncode == 0, r.stderr
        m = re.search(r"resumed at t = ([\d.]+) s, references shifted by ([\d.]+) s", r.stdout)
        t_resume, shift = float(m.group(1)), float(m.group(2))
        assert shift == pytest.approx(t_resume - t_hold, abs=1e-9)
        f.wait(lambda s: s["state"] == "flying" and s["t_s"] > t_resume + 1.0)
        assert f.op("land").returncode == 0
        _, logged = f.finish()
    rec, traj = logged.record, PAPER.trajectory
    kh, kr = k_at(logged, t_hold), k_at(logged, t_resume)
    p_hold = traj.sample(t_hold)[0]
    assert kr - kh > 1000 and np.array_equal(rec.p_ref[kh:kr], np.tile(p_hold, (kr - kh, 1)))
    assert not np.allclose(traj.sample(t_hold + 2.0)[0], p_hold)  # the paper's path would have moved on
    for k in range(kr, len(rec.t_s), 97):  # after the hold: the old path, later by the hold's length
        np.testing.assert_allclose(rec.p_ref[k], traj.sample(rec.t_s[k] - shift)[0], rtol=0, atol=1e-9)
    # The formation held where it was: the leader at the held point, the followers in formation.
    settled, end = slice(kh + 750, kr), slice(kr - 100, kr)  # from 1.5 s into the hold; its last 0.2 s
    assert np.abs(rec.meas[settled, 0, 0:3] - p_hold).max() < 0.1
    assert np.abs(rec.meas[end, 0, 0:3] - p_hold).max() < 0.03
    assert np.array_equal(rec.offsets[kh:kr], np.tile(rec.offsets[kh], (kr - kh, 1, 1)))  # L_d held too
    assert np.linalg.norm(rec.meas[end, :, 3:6], axis=2).max() < 0.1  # nobody moves any more
    assert np.abs(tracking_errors(rec)[end, 1:]).max() < 0.15


@pytest.mark.heavy
def test_trajectory_and_offsets_changed_in_flight_are_followed(tmp_path):
    with flight(tmp_path) as f:
        s = f.wait(lambda s: s["state"] == "flying" and s["t_s"] > 2.0)
        p0 = np.round(s["vehicles"][0]["pos_enu_m"], 2)
        p1 = p0 + np.array([1.0, -1.0, 0.5])
        path = tmp_path / "path.toml"
        path.write_text(f'[trajectory]\ntime_base = "applied"\nwaypoints = [{{t = 0, p = {p0.tolist()}}}, '
                        f'{{t = 3, p = {p1.tolist()}}}]\n')
        r = f.op("trajectory", "publish", str(path))
        assert r.returncode == 0 and r.stdout.startswith("trajectory: ok"), r.stderr
        offsets = tmp_path / "offsets.toml"
        offsets.write_text("[[followers]]\nsysid = 1\noffset_m = [1, 0, 0]\n")
        r = f.op("formation", "set", str(offsets))
        assert r.returncode == 1 and "system id 1 is the leader" in r.stderr
        offsets.write_text(f"[[followers]]\nsysid = 3\noffset_m = {NEW_L3}\n")
        r = f.op("formation", "set", str(offsets))
        assert r.returncode == 0, r.stderr
        t_sent = f.statuses[-1]["t_s"]
        f.wait(lambda s: s["t_s"] > t_sent + 6.0)
        assert f.op("land").returncode == 0
        _, logged = f.finish()
    rec = logged.record
    applied = {}
    for e in logged.events:
        m = re.match(r"bus: (trajectory|offsets) \(command, applied at t = ([\d.]+) s\)", e.text)
        if m:
            applied[m.group(1)] = float(m.group(2))
    new = WaypointTrajectory([0.0, 3.0], [p0, p1])
    ku, ko = k_at(logged, applied["trajectory"]), k_at(logged, applied["offsets"])
    assert rec.t_s[ku] == applied["trajectory"]
    for k in range(ku, len(rec.t_s), 53):  # the leader's reference is the new path, on the sim clock
        np.testing.assert_allclose(rec.p_ref[k], new.sample(rec.t_s[k] - rec.t_s[ku])[0], rtol=0, atol=1e-9)
    follow = slice(ku + 500, None)  # the leader follows it within a bound, and ends where it ends
    assert np.linalg.norm(rec.meas[follow, 0, 0:3] - rec.p_ref[follow], axis=1).max() < 0.25
    assert np.linalg.norm(rec.meas[-1, 0, 0:3] - p1) < 0.05
    old_l3 = rec.offsets[ko - 1, 2].copy()
    assert np.array_equal(rec.offsets[ko:, 2], np.tile(NEW_L3, (len(rec.t_s) - ko, 1)))
    assert np.linalg.norm(old_l3 - NEW_L3) > 0.5
    # Follower 3 went to its new place: its L (formation frame) is now near the new L_d, far from the old.
    L_end = tracking_errors(rec)[-1, 2] + NEW_L3
    assert np.linalg.norm(L_end - NEW_L3) < 0.2 < 0.5 < np.linalg.norm(L_end - old_l3)


def test_the_plant_flies_the_broadcast_wind_not_its_configured_one():
    ep = loopback_endpoint()
    run_id = f"t{os.getpid()}-{next(_ids)}"
    broadcast = WindParams(speed_mps=8.0, direction_rad=1.0, noise_mps=0.0)
    model = WindModel(sysid=1, seed=42, from_t_s=0.0, params=broadcast)
    stop = threading.Event()
    service = threading.Thread(target=run_wind_service, args=(None, run_id, session.zenoh_config(listen=[ep]), stop),
                               kwargs={"models": [model]}, daemon=True)
    service.start()
    try:
        # Real time: the plant streams its frames to whoever talks to it, no station needed.
        extra = ["--zenoh-connect", ep, "--run-id", run_id, "--wind-speed", "3", "--wind-dir", "0"]
        with plant_process([1], lockstep=False, extra=extra) as addresses:
            link = VehicleLink(1, addresses[1])
            try:
                got: list[tuple[float, np.ndarray, np.ndarray]] = []
                deadline = time.monotonic() + 20.0
                while time.monotonic() < deadline and len(got) < 50:
                    link.heartbeat()
                    time.sleep(0.05)
                    link.poll()
                    f = link.frame
                    if f is not None and f.time_usec / 1e6 > 1.0 and (not got or got[-1][0] != f.time_usec):
                        got.append((f.time_usec, f.wind_enu.copy(), f.meas[0:3].copy()))
            finally:
                link.close()
        assert len(got) >= 20
        # The wind of a frame is sampled at the start of its last physics step (t - 1 ms).
        fly = PaperWind([broadcast], 42, keys=[1])
        configured = PaperWind([WindParams(speed_mps=3.0, direction_rad=0.0)], PAPER.seed, keys=[1])
        late = got[len(got) // 2:]  # the model arrives within the first second: the late frames fly it
        for t_us, wind, pos in late:
            expected = fly.wind_enu(t_us / 1e6 - 0.001, pos[None, :])[0]
            np.testing.assert_allclose(wind, expected, rtol=0, atol=1e-4)
            assert np.linalg.norm(wind - configured.wind_enu(t_us / 1e6 - 0.001, pos[None, :])[0]) > 4.0
    finally:
        stop.set()
        service.join(10.0)
