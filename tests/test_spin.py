"""The lockstep hand-over's spin (sitl_plant/common/spin.py): the ceiling while the machine's
runnable tasks fit in its cores, none beside a busy program, back when it is gone; the load read
every SAMPLE_EVERY waits; and the reading itself, from /proc/stat."""

from __future__ import annotations

import pytest

from sitl_plant.common import spin
from sitl_plant.common.spin import SAMPLE_EVERY, SpinBudget, runnable_tasks


def test_it_spins_while_the_work_fits_the_cores_and_blocks_beside_a_busy_program(monkeypatch) -> None:
    load = [2]
    reads = []

    def tasks() -> int:
        reads.append(load[0])
        return load[0]

    monkeypatch.setattr(spin, "runnable_tasks", tasks)
    b = SpinBudget(0.0005, cores=2)
    quiet = [b.spin_s() for _ in range(20 * SAMPLE_EVERY)]  # the two sides of the hand-over: 2 tasks
    assert set(quiet) == {0.0005}
    load[0] = 3  # a busy program beside them
    busy = [b.spin_s() for _ in range(20 * SAMPLE_EVERY)]
    assert busy[-10 * SAMPLE_EVERY:] == [0.0] * (10 * SAMPLE_EVERY)  # blocking within a few readings
    assert busy.index(0.0) <= 4 * SAMPLE_EVERY
    load[0] = 2  # gone again: the spin comes back
    back = [b.spin_s() for _ in range(20 * SAMPLE_EVERY)]
    assert back[-10 * SAMPLE_EVERY:] == [0.0005] * (10 * SAMPLE_EVERY)
    assert len(reads) == 60  # one reading per SAMPLE_EVERY waits


def test_no_ceiling_never_spins_nor_reads(monkeypatch) -> None:
    monkeypatch.setattr(spin, "runnable_tasks", lambda: pytest.fail("read the load"))
    b = SpinBudget(0.0)
    assert [b.spin_s() for _ in range(100)] == [0.0] * 100


def test_an_unknown_load_keeps_the_ceiling(monkeypatch) -> None:
    monkeypatch.setattr(spin, "runnable_tasks", lambda: None)
    b = SpinBudget(0.0005, cores=1)
    assert {b.spin_s() for _ in range(100)} == {0.0005}


def test_the_runnable_tasks_are_read_from_proc_stat() -> None:
    n = runnable_tasks()
    assert n is not None and n >= 1  # this test's own thread is running
