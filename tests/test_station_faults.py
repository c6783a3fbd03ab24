"""The station under faults (issue 5): signing on the station's side, and lost links in real time.

Every plant is a real process on loopback (free ports), stopped by its pid; every run is bounded in time.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.formation_controller import FormationController
from gcs_formation.log.metrics import formation_errors, tracking_errors
from gcs_formation.log.reader import read_log
from gcs_formation.log.record import ERROR, FlightRecord
from gcs_formation.log.writer import open_log
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.station.flight import Station
from gcs_formation.station.links import LEADER_HOLD_S, LOST_LINK_S, Frame, StationError, param_table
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


@pytest.mark.slow
@pytest.mark.heavy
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


@pytest.mark.slow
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


@dataclass
class Plants:
    """One plant process per vehicle on loopback; `kill` and `restart` act on one by its pid, and every
    process started here (restarts included) is stopped at the end."""

    sysids: list[int]
    lockstep: bool = False
    extra: Callable[[int], list[str]] = lambda sysid: []
    """Extra plant options for a system id."""
    addresses: dict[int, tuple[str, int]] = field(default_factory=dict)
    procs: dict[int, subprocess.Popen[bytes]] = field(default_factory=dict)
    started: list[subprocess.Popen[bytes]] = field(default_factory=list)

    @property
    def pids(self) -> dict[int, int]:
        return {s: p.pid for s, p in self.procs.items()}

    def start(self, sysid: int) -> None:
        args = [sys.executable, "-m", "sitl_plant.cli", "--listen", f"127.0.0.1:{self.addresses[sysid][1]}",
                "--sysid", str(sysid), *(["--lockstep"] if self.lockstep else []), *self.extra(sysid)]
        proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.procs[sysid] = proc
        self.started.append(proc)

    def kill(self, sysid: int) -> None:
        self.procs[sysid].kill()  # SIGKILL: no clean-up of its own

    def restart(self, sysid: int) -> None:
        """A new plant process on the same UDP port (nominal, disarmed, its parameters lost), once the
        old one is gone."""
        self.procs[sysid].wait(timeout=5)
        self.start(sysid)

    def stop(self) -> None:
        for proc in self.started:
            if proc.poll() is None:
                proc.terminate()
        for proc in self.started:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


@contextlib.contextmanager
def plants_one_per_vehicle(sysids: list[int], lockstep: bool = False,
                           extra: Callable[[int], list[str]] = lambda sysid: []) -> Iterator[Plants]:
    """A plant process per vehicle (real time unless `lockstep`); all stopped by pid at the end."""
    plants = Plants(list(sysids), lockstep, extra)
    plants.addresses = {s: ("127.0.0.1", p) for s, p in zip(sysids, free_udp_ports(len(sysids)), strict=True)}
    try:
        for sysid in sysids:
            plants.start(sysid)
        yield plants
    finally:
        plants.stop()


def _fly_and_kill(victim: int, duration_s: float, kill_at_s: float = 2.0, restart: bool = False
                  ) -> tuple[Station, FlightRecord, list[tuple[float, str]], float]:
    """Fly the paper scenario in real time, one plant per vehicle; SIGKILL `victim`'s plant at `kill_at_s`
    of flight (and, if `restart`, start a new one on its port once the loss is reported). Returns the
    station, its record, its (t_s, text) log and the flight time of the kill."""
    s = load_scenario("paper")
    events: list[tuple[float, str]] = []
    killed: list[float] = []
    with plants_one_per_vehicle([1, 2, 3]) as plants:
        station = Station(s, plants.addresses, log=lambda text: events.append((station.t_s, text)))
        flying = threading.Event()

        def killer() -> None:
            deadline = time.monotonic() + 25.0
            while time.monotonic() < deadline and not flying.is_set():
                if station.state == "flying" and station.t_s >= kill_at_s:
                    plants.kill(victim)
                    killed.append(station.t_s)
                    break
                time.sleep(0.005)
            # A new process on its port once the station reports the loss: its start-up takes the CPU
            # from the station, whose real-time loop then lags and would stamp the loss (measured in wall
            # time) early in simulated time.
            while restart and killed and time.monotonic() < deadline and not flying.is_set():
                if victim in station.lost:
                    plants.restart(victim)
                    return
                time.sleep(0.005)

        thread = threading.Thread(target=killer, daemon=True)
        ctrl = FormationController(s)  # before arming: in real time the failsafe counts from the arming
        try:
            station.connect(10.0)
            station.configure()
            station.arm()
            thread.start()
            rec = station.fly(ctrl, lockstep=False, duration_s=duration_s)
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
    # Reported when the silence passes LOST_LINK_S (1 s), with scheduling margin either way: the test
    # notes the kill's time from the station's clock after it, and may note it late.
    assert LOST_LINK_S - 0.05 <= delay < LOST_LINK_S + 0.25, delay
    return lost[0][0]


@pytest.mark.slow
@pytest.mark.alone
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


@pytest.mark.slow
@pytest.mark.alone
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


# --- a plant restarted ----------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.alone
def test_a_restarted_plant_is_reported_given_its_parameters_and_kept_out() -> None:
    """Real time: follower 3's plant SIGKILLed in flight and at once started again on the same port."""
    station, rec, events, kill_t = _fly_and_kill(victim=3, duration_s=10.0, restart=True)
    _lost_report(events, 3, kill_t)
    texts = [text for _, text in events]
    back = [i for i, text in enumerate(texts) if text.startswith("link back")]
    assert len(back) == 1 and texts[back[0]].startswith("link back: system id 3 (restarted)"), texts
    assert back[0] > texts.index("lost link: system id 3")
    assert station.lost == {3} and station.restarted == {3}
    # The new plant got the scenario's parameters back, confirmed, and is left disarmed on the ground.
    lk = station.links[2]
    table = param_table(station.scenario.vehicles[2], station.scenario.seed)
    assert all(lk.params.get(name) == pytest.approx(value, rel=1e-6, abs=1e-6) for name, value in table.items())
    assert any(text.startswith("system id 3: parameters restored and confirmed; it is disarmed") for text in texts)
    assert lk.armed is False and lk.frame is not None and lk.frame.on_ground
    # The rest flew on as if nothing happened: the leader on its path, follower 2 in formation.
    np.testing.assert_allclose(rec.meas[-1, 0, 0:3], rec.p_ref[-1], atol=0.3)
    assert formation_errors(rec.meas[-1], 0, rec.offsets[-1], False)[1] < 0.3
    # The controller kept follower 3's last measurement before the loss: no jump to the new plant's state.
    i = int(np.searchsorted(rec.t_s, kill_t + LOST_LINK_S + 0.3))
    assert np.abs(rec.meas[i:, 2] - rec.meas[i, 2]).max() == 0.0
    assert [x.armed for x in station.links[:2]] == [False, False]


@pytest.mark.slow
@pytest.mark.heavy
def test_lockstep_refuses_to_go_on_with_a_restarted_plant(tmp_path: Path) -> None:
    """Lockstep: a plant SIGKILLed and started again answers with a t = 0 frame; the flight stops, named."""
    s = load_scenario("paper")
    path = tmp_path / "restart.mcap"
    killed: list[float] = []
    with plants_one_per_vehicle([1, 2, 3], lockstep=True) as plants, \
            open_log(path, s, True, "fly", duration_s=4.0) as logger:
        station = Station(s, plants.addresses, sink=logger)
        done = threading.Event()

        def killer() -> None:
            deadline = time.monotonic() + 40.0
            while time.monotonic() < deadline and not done.is_set():
                if station.state == "flying" and station.t_s >= 1.0:
                    plants.kill(3)
                    killed.append(station.t_s)
                    plants.restart(3)
                    return
                time.sleep(0.002)

        thread = threading.Thread(target=killer, daemon=True)
        try:
            station.connect(10.0)
            station.configure()
            station.arm()
            thread.start()
            with pytest.raises(StationError, match=r"^system id 3: state jumped \(plant restarted\?\)") as exc:
                # Long enough for the new process to come up on a loaded machine (else: "lost link").
                station.fly(FormationController(s), lockstep=True, duration_s=4.0, frame_timeout_s=30.0)
        finally:
            done.set()
            thread.join(5.0)
            station.close()
    assert killed and "telemetry for t = 0.000 s" in str(exc.value)
    log = read_log(path)  # the log says why the flight stopped
    assert any(e.text == str(exc.value) and e.level == ERROR for e in log.events)
    assert len(log.record.t_s) >= round(killed[0] / s.control_period_s)


def _frame(t_us: int, pos: tuple[float, float, float]) -> Frame:
    meas = np.zeros(12)
    meas[0:3] = pos
    return Frame(t_us, meas, np.zeros(6), np.zeros(3), False)


def test_lockstep_refuses_a_frame_from_the_past_or_a_position_jump() -> None:
    """The two checks without processes: frames put in the links by hand (nothing listens on port 9)."""
    s = load_scenario("paper")
    h_us = round(s.control_period_s * 1e6)
    station = Station(s, {v.sysid: ("127.0.0.1", 9) for v in s.vehicles})
    try:
        for lk in station.links:
            for k in range(2):
                lk.frames[k * h_us] = _frame(k * h_us, (0.0, 0.0, 0.01 * k))
        station.links[1].frames[h_us] = _frame(h_us, (3.0, 0.0, 0.0))  # 3 m in one period
        frames_it = station._lockstep_frames(1.0, time.monotonic())
        assert next(frames_it)[0] == 0
        with pytest.raises(StationError, match=r"^system id 2: state jumped \(plant restarted\?\): moved 3 m"):
            next(frames_it)
        # A frame older than the previous period while waiting for the next one: a plant started again.
        for lk in station.links:
            lk.frames = {k * h_us: _frame(k * h_us, (0.0, 0.0, 0.0)) for k in range(2)}
        station.links[2].frame = _frame(0, (0.0, 0.0, 0.0))
        frames_it = station._lockstep_frames(1.0, time.monotonic())
        assert [next(frames_it)[0], next(frames_it)[0]] == [0, 1]
        with pytest.raises(StationError, match=r"^system id 3: state jumped \(plant restarted\?\): telemetry for "
                                               r"t = 0\.000 s while flying t = 0\.004 s"):
            next(frames_it)
    finally:
        station.close()


# --- 10 % of the datagrams lost each way, in real time ----------------------------------------------------

LOSS_RATE = 0.1
LOSS_FORMATION_MAX_M = 0.5
"""Bound on the followers' largest formation error |L - L_d| over [3, 8] s at 10 % loss each way.
Measured (24 runs on the loaded 2-core machine): 20 to 40 cm, against 20 to 26 cm in 7 runs without
loss; the paper's own error at its corners is most of it (24 cm in-process over [3, 20] s)."""
LOSS_RMS_M = 0.15
"""Bound on every vehicle's worst-axis RMS tracking error over [3, 8] s at 10 % loss. Measured: 5 to 11 cm."""


@pytest.mark.slow
@pytest.mark.alone
def test_the_formation_holds_with_10_percent_of_datagrams_lost_each_way() -> None:
    """Real time, one plant process per vehicle, each dropping 10 % of what it receives and of what it
    sends (`--loss-rate 0.1`): the station flies through (a lost frame: the newest one serves; a lost
    command: the plant holds the last), no link is lost, and the formation holds within the bounds."""
    s = load_scenario("paper")
    loss = ["--loss-rate", str(LOSS_RATE)]
    with plants_one_per_vehicle([1, 2, 3], extra=lambda sysid: [*loss, "--loss-seed", str(sysid)]) as plants:
        station = Station(s, plants.addresses)
        ctrl = FormationController(s)  # before arming: the failsafe counts from the arming
        try:
            station.connect(10.0)
            station.configure()
            station.arm()
            rec = station.fly(ctrl, lockstep=False, duration_s=8.0)
        finally:
            station.close()
    assert station.lost == set() and rec.t_s[-1] == pytest.approx(8.0, abs=0.01)
    win = rec.t_s >= s.metrics_from_s
    err = np.array([formation_errors(m, 0, o, False) for m, o in zip(rec.meas[win], rec.offsets[win], strict=True)])
    worst = float(np.nanmax(err))
    rms = float(np.sqrt(np.mean(tracking_errors(rec)[win] ** 2, axis=0)).max())
    print(f"10 % loss each way: followers' largest formation error {100 * worst:.1f} cm, worst-axis RMS "
          f"{100 * rms:.1f} cm over [3, 8] s")
    assert worst < LOSS_FORMATION_MAX_M and rms < LOSS_RMS_M, (worst, rms)
    np.testing.assert_allclose(rec.meas[-1, 0, 0:3], [1.0, 1.0, 1.0], atol=0.3)  # the leader's waypoint at 8 s
    assert [lk.armed for lk in station.links] == [False, False, False]  # landed and disarmed through the loss
