"""A disk that refuses the log's writes (full, gone) mid-run: a clear `LogError` naming the file, on
the run's next write; the run stops there instead of flying on without its log; the file is closed
and reads up to its last complete chunk; the command line says it in one line."""

from __future__ import annotations

import errno
import io
from pathlib import Path

import pytest

from gcs_formation.log import writer
from gcs_formation.log.reader import read_log
from gcs_formation.log.schemas import LogError
from gcs_formation.log.writer import McapLogger, run_metadata
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate

SCEN = load_scenario("paper")


class _FillingFile(io.FileIO):
    """A file on a disk that fills up after `room` bytes."""

    room = 0

    def write(self, data: bytes) -> int:  # type: ignore[override]
        if self.tell() + len(data) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(data)


def _filling(monkeypatch: pytest.MonkeyPatch, room: int) -> None:
    _FillingFile.room = room
    monkeypatch.setattr(writer, "open", lambda name, mode: io.BufferedWriter(_FillingFile(name, "wb")),
                        raising=False)


def test_a_disk_that_fills_mid_run_stops_the_run_with_a_clear_error(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "full.mcap"
    _filling(monkeypatch, 300_000)  # the header and a few chunks
    log = McapLogger(path, run_metadata(SCEN, True, "simulate", duration_s=20.0))
    with pytest.raises(LogError, match=r"full\.mcap: cannot write the log: No space left on device"), log:
        simulate(SCEN, True, duration_s=20.0, sink=log)
    assert log.closed and log._file.closed
    assert 0 < log._steps < 20.0 / SCEN.control_period_s  # it stopped the run, it did not fly on blind
    got = read_log(path)
    assert got.truncated and 0 < len(got.record.t_s) <= log._steps


def test_a_disk_full_from_the_start_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _filling(monkeypatch, 10)
    with pytest.raises(LogError, match="cannot write the log: No space left on device"):
        McapLogger(tmp_path / "none.mcap", run_metadata(SCEN, True, "simulate"))


def test_the_command_line_says_it_in_one_line() -> None:
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "simulate", "--scenario", "paper", "--duration",
                        "1", "--log", "/dev/full"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip() == "gcs-formation: error: /dev/full: cannot write the log: No space left on device"
