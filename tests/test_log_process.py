"""The log written by a process of its own (`offload.LogProcess`, what `fly` logs through): the same
messages as an in-process McapLogger; its child's errors, death or slowness as a clear LogError or a
wait, never lost rows; a killed station still leaves a whole log; Ctrl-C and SIGTERM do not cut it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from gcs_formation.log import offload
from gcs_formation.log.offload import LogProcess
from gcs_formation.log.reader import read_log
from gcs_formation.log.record import ARRAYS, ERROR, WARNING
from gcs_formation.log.schemas import LogError
from gcs_formation.log.writer import McapLogger, run_metadata
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate

SCEN = load_scenario("paper")
DURATION = 1.0

pytestmark = [pytest.mark.slow, pytest.mark.heavy]  # each starts a log writer process; none times anything


class Tee:
    """A sink that hands every row and event to several logs."""

    def __init__(self, *logs: object) -> None:
        self.logs = logs

    def step(self, rec, k) -> None:  # type: ignore[no-untyped-def]
        for log in self.logs:
            log.step(rec, k)  # type: ignore[attr-defined]

    def event(self, t_s, text, level=2) -> None:  # type: ignore[no-untyped-def]
        for log in self.logs:
            log.event(t_s, text, level)  # type: ignore[attr-defined]

    def close(self) -> None:
        pass


def _messages(path: Path) -> tuple[list[tuple], list[tuple]]:
    with path.open("rb") as f:
        r = make_reader(f)
        msgs = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, ch, m in r.iter_messages(log_time_order=False)]
    with path.open("rb") as f:
        meta = [(m.name, m.metadata) for m in make_reader(f).iter_metadata()]
    return msgs, meta


def _gone(pid: int, timeout_s: float) -> bool:
    """Whether the process (or its zombie) is done within the timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] in "ZX":
                return True
        except (OSError, IndexError):
            return True
        time.sleep(0.02)
    return False


def test_the_child_writes_the_messages_and_records_an_in_process_log_writes(tmp_path: Path) -> None:
    meta = run_metadata(SCEN, True, "fly", duration_s=DURATION)
    here, there = McapLogger(tmp_path / "here.mcap", meta), LogProcess(tmp_path / "there.mcap", meta)
    rec, wall = simulate(SCEN, True, duration_s=DURATION, sink=Tee(here, there))
    for log in (here, there):
        log.event(DURATION, "a warning after the flight", WARNING)
        log.finish(wall, {"rms": [1.0, 2.0]})
    assert there.closed and _gone(there.pid, 5.0)
    a, b = _messages(tmp_path / "here.mcap"), _messages(tmp_path / "there.mcap")
    assert len(a[0]) > len(rec.t_s) and a == b  # every message, byte for byte, and the same metadata
    got = read_log(tmp_path / "there.mcap")
    assert got.status == "ok" and not got.truncated and got.summary == {"rms": [1.0, 2.0]}
    for name in ARRAYS:
        assert np.array_equal(getattr(got.record, name), getattr(rec, name), equal_nan=True), name


def test_a_log_the_child_cannot_open_is_the_log_error_it_would_be_in_process(tmp_path: Path) -> None:
    log = LogProcess("/dev/full", run_metadata(SCEN, True, "fly"))
    with pytest.raises(LogError) as err, log:
        simulate(SCEN, True, duration_s=DURATION, sink=log)
    assert str(err.value) == "/dev/full: cannot write the log: No space left on device"
    assert log.closed and _gone(log.pid, 5.0)


def test_a_child_that_dies_mid_run_stops_the_run_with_a_clear_error(tmp_path: Path) -> None:
    log = LogProcess(tmp_path / "cut.mcap", run_metadata(SCEN, True, "fly"))

    class KillAt:
        def step(self, rec, k) -> None:  # type: ignore[no-untyped-def]
            if k == 300:
                os.kill(log.pid, signal.SIGKILL)
                assert _gone(log.pid, 5.0)
            log.step(rec, k)

        def event(self, *a) -> None:  # type: ignore[no-untyped-def]
            log.event(*a)

        def close(self) -> None:
            pass

    with pytest.raises(LogError) as err, log:
        simulate(SCEN, True, duration_s=DURATION, sink=KillAt())
    assert str(err.value) == f"{tmp_path / 'cut.mcap'}: cannot write the log: its writer (pid {log.pid}) stopped " \
                             "(killed by SIGKILL)"
    assert log.closed


def test_ctrl_c_and_sigterm_reach_the_station_not_the_log(tmp_path: Path) -> None:
    path = tmp_path / "signals.mcap"
    log = LogProcess(path, run_metadata(SCEN, True, "fly"))

    class Signal:
        def step(self, rec, k) -> None:  # type: ignore[no-untyped-def]
            log.step(rec, k)
            if k == 100:
                os.kill(log.pid, signal.SIGINT)
                os.kill(log.pid, signal.SIGTERM)

        def event(self, *a) -> None:  # type: ignore[no-untyped-def]
            log.event(*a)

        def close(self) -> None:
            pass

    rec, wall = simulate(SCEN, True, duration_s=DURATION, sink=Signal())
    log.finish(wall)
    got = read_log(path)
    assert got.status == "ok" and not got.truncated and len(got.record.t_s) == len(rec.t_s)


def test_a_child_that_falls_behind_makes_the_station_wait_not_lose_rows(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(offload, "BACKLOG_BYTES", 64 << 10)
    path = tmp_path / "slow.mcap"
    log = LogProcess(path, run_metadata(SCEN, True, "fly", duration_s=4.0))
    waited: list[int] = []

    class Stall:
        def step(self, rec, k) -> None:  # type: ignore[no-untyped-def]
            if k == 10:  # the child is open and writing: stop it, and let it go on in 0.5 s
                os.kill(log.pid, signal.SIGSTOP)
                threading.Timer(0.5, os.kill, (log.pid, signal.SIGCONT)).start()
            log.step(rec, k)
            waited.append(len(log._backlog))

        def event(self, *a) -> None:  # type: ignore[no-untyped-def]
            log.event(*a)

        def close(self) -> None:
            pass

    rec, wall = simulate(SCEN, True, duration_s=4.0, sink=Stall())
    log.finish(wall)
    assert max(waited) > 0  # the pipe filled up behind the stopped child ...
    assert max(waited) <= offload.BACKLOG_BYTES  # ... and the station waited at the limit
    got = read_log(path)  # ... and every row is in the file
    assert got.status == "ok" and not got.truncated and len(got.record.t_s) == len(rec.t_s)


def test_a_killed_station_still_leaves_a_whole_log(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    code = f"""
import os, signal, sys
from gcs_formation.log.offload import LogProcess
from gcs_formation.log.writer import run_metadata
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate

s = load_scenario("paper")
log = LogProcess({str(path)!r}, run_metadata(s, True, "fly"))
print(log.pid, flush=True)

class Kill:
    def step(self, rec, k):
        log.step(rec, k)
        if k == 400:
            while log._backlog:  # every row in the pipe, none still in this process
                log.tick()
            os.kill(os.getpid(), signal.SIGKILL)
    def event(self, *a):
        log.event(*a)
    def close(self):
        pass

simulate(s, True, duration_s=2.0, sink=Kill())
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert _gone(int(r.stdout.split()[0]), 20.0)
    got = read_log(path)
    assert not got.truncated and got.status == "error: the station stopped writing the log"
    assert len(got.record.t_s) == 401  # every row the station handed over to the pipe, none lost with it
    assert (got.events[-1].text, got.events[-1].level) == (
        "run stopped: the station stopped writing the log (its pipe closed)", ERROR)
