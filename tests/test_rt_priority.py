"""`--rt-priority N`: the control loop's thread alone under SCHED_FIFO at N (what it starts later under
the default policy again), in `sitl-plant`, `fly` and `run --realtime` (the station one above the
plants); out-of-range values, lockstep and a refusal by the system are one clear line each."""

from __future__ import annotations

import errno
import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from gcs_formation.log.reader import read_log
from sitl_plant.common import priority
from sitl_plant.common.priority import PriorityError, run_at_priority
from tests.plant_wire_helpers import plant_command, stop_process

ROOT = Path(__file__).resolve().parents[1]
root_only = pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root (CI runs as root)")


def _policy(tid: int) -> tuple[int, int]:
    """(policy, real-time priority) of a thread, from /proc (fields 41 and 40 of its stat)."""
    fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(") ", 1)[1].split()
    return int(fields[38]), int(fields[37])


@root_only
def test_the_calling_thread_alone_runs_at_the_priority_and_what_it_starts_does_not() -> None:
    seen: dict[str, object] = {}

    def loop() -> None:
        seen["text"] = run_at_priority(7)
        seen["loop"] = _policy(threading.get_native_id())
        inner = threading.Thread(target=lambda: seen.__setitem__("thread", _policy(threading.get_native_id())))
        inner.start()
        inner.join()
        seen["process"] = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                                         capture_output=True, text=True, timeout=30).stdout.strip()

    t = threading.Thread(target=loop)
    t.start()
    t.join(60)
    assert seen["text"] == "control loop at real-time priority 7 (SCHED_FIFO)"
    assert seen["loop"] == (os.SCHED_FIFO, 7)
    assert seen["thread"] == (os.SCHED_OTHER, 0) and seen["process"] == str(os.SCHED_OTHER)
    assert _policy(threading.get_native_id()) == (os.SCHED_OTHER, 0)  # the test's own thread is untouched


def test_a_refused_priority_is_one_clear_line(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(priority.os, "sched_setscheduler", refuse)
    with pytest.raises(PriorityError) as err:
        run_at_priority(20)
    assert str(err.value) == ("--rt-priority 20: the system refused real-time scheduling (Operation not permitted): "
                              "run as root, or give the program CAP_SYS_NICE or a real-time limit of at least 20 "
                              "(ulimit -r)")
    with pytest.raises(PriorityError, match=r"^--rt-priority: must be 1\.\.99 \(a SCHED_FIFO priority\), got 100$"):
        run_at_priority(100)


@pytest.mark.parametrize(("program", "argv", "line"), [
    ("gcs-formation", ["run", "--scenario", "paper", "--rt-priority", "10"],
     "gcs-formation run: error: --rt-priority: for real-time runs only (--realtime; lockstep keeps no deadline)"),
    ("gcs-formation", ["run", "--scenario", "paper", "--realtime", "--rt-priority", "99"],
     "gcs-formation run: error: --rt-priority: must be 1..98 (the station gets one more), got 99"),
    ("gcs-formation", ["fly", "--scenario", "paper", "--rt-priority", "0"],
     "gcs-formation: error: --rt-priority: must be 1..99 (a SCHED_FIFO priority), got 0"),
    ("gcs-formation", ["fly", "--scenario", "paper", "--lockstep", "--rt-priority", "5"],
     "gcs-formation: error: --rt-priority: for real-time flights only (lockstep keeps no deadline, and spins)"),
    ("sitl-plant", ["--lockstep", "--rt-priority", "5"],
     "sitl-plant: error: rt_priority: for real-time runs only (a lockstep plant keeps no deadline, and spins)"),
    ("sitl-plant", ["--rt-priority", "-1"], "sitl-plant: error: rt_priority: must be an integer from 0 to 99, got -1"),
])
def test_bad_priorities_are_one_line_before_anything_starts(program: str, argv: list[str], line: str,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    from gcs_formation.cli.main import main as station_main
    from sitl_plant.cli import main as plant_main

    assert (station_main if program == "gcs-formation" else plant_main)(argv) == 2  # nothing started: in-process
    assert capsys.readouterr().err.strip() == line


@root_only
@pytest.mark.slow
@pytest.mark.alone  # a real-time process ahead of every other: nothing that times itself may run beside it
def test_a_plant_runs_its_control_loop_at_the_priority() -> None:
    proc = subprocess.Popen([*plant_command(), "--listen", "127.0.0.1:0", "--rt-priority", "6"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        lines = []
        while not any("real-time priority" in ln for ln in lines):
            lines.append(proc.stdout.readline())
            assert lines[-1], proc.stderr.read() if proc.stderr else ""
        assert lines[-1].strip() == "sitl-plant: control loop at real-time priority 6 (SCHED_FIFO)"
        stat = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(") ", 1)[1].split()
        assert (int(stat[38]), int(stat[37])) == (os.SCHED_FIFO, 6)  # the loop is the main thread
        others = [int(t) for t in os.listdir(f"/proc/{proc.pid}/task") if int(t) != proc.pid]
        for tid in others:  # its other threads keep the default policy
            assert Path(f"/proc/{proc.pid}/task/{tid}/stat").read_text().rsplit(") ", 1)[1].split()[38] == "0"
    finally:
        stop_process(proc)


@root_only
@pytest.mark.slow
@pytest.mark.alone  # its loops run ahead of every other process: nothing that times itself may run beside it
def test_a_real_time_run_flies_its_station_one_above_its_plants(tmp_path: Path) -> None:
    log = tmp_path / "rt.mcap"
    r = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "paper", "--realtime",
                        "--duration", "1", "--rt-priority", "10", "--json", "--log", str(log)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    texts = [e.text for e in read_log(log).events]
    assert "control loop at real-time priority 11 (SCHED_FIFO)" in texts
    assert texts.index("armed") < texts.index("control loop at real-time priority 11 (SCHED_FIFO)")
    assert not re.search(r"Traceback|error", r.stderr)
