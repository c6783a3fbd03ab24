"""The in-process loop's compiled periods (`periods.fly_periods_*`, `simulate._fly`'s fast path) record
exactly what the Python loop records, period by period: every array and every event, for every
controller, alone and in a batch, across chunk boundaries; and the loop takes the Python path where a
period needs Python."""

from __future__ import annotations

from dataclasses import replace

import pytest

import gcs_formation.simulate as sim
from gcs_formation.control.registry import CONTROLLERS
from gcs_formation.scenario.parse import load_scenario
from tests.batch_helpers import assert_same_record as _assert_same
from tests.batch_helpers import study_runs as _runs

PAPER = load_scenario("paper")


def _python_loop(monkeypatch, fly, *args, **kwargs):
    """`fly(*args)` with the compiled periods turned off: the reference the fast path must equal."""
    with monkeypatch.context() as m:
        m.setattr(sim, "_fly_compiled", lambda *a: False)
        return fly(*args, **kwargs)


@pytest.mark.parametrize("controller", list(CONTROLLERS))
def test_compiled_periods_record_what_the_python_loop_records(monkeypatch, controller):
    runs = _runs(PAPER, controller, 2)
    monkeypatch.setattr(sim, "CHUNK_PERIODS", 97)  # 2.5 s at 500 Hz: 1251 rows in 13 chunks, the last short
    used = []
    compiled = sim._fly_compiled
    monkeypatch.setattr(sim, "_fly_compiled", lambda *a: used.append(compiled(*a)) or used[-1])
    alone = sim.simulate(runs[0], duration_s=2.5)[0]
    batched = sim.simulate_batch(runs, duration_s=2.5)[0]
    assert used == [True, True]
    ref_alone = _python_loop(monkeypatch, sim.simulate, runs[0], duration_s=2.5)[0]
    ref_batched = _python_loop(monkeypatch, sim.simulate_batch, runs, duration_s=2.5)[0]
    _assert_same(ref_alone, alone)
    for ref, rec in zip(ref_batched, batched, strict=True):
        _assert_same(ref, rec)
    # The flight lifted off (events noted in the compiled chunks) and flew.
    assert any("lift-off" in e.text for e in alone.events)
    assert alone.resting[-1].sum() == 0


def test_a_period_that_needs_python_takes_the_python_loop(monkeypatch):
    used = []
    compiled = sim._fly_compiled
    monkeypatch.setattr(sim, "_fly_compiled", lambda *a: used.append(compiled(*a)) or used[-1])
    sim.simulate(load_scenario("paper-tuned"), duration_s=0.1)  # the assembly follows the measured lift-off
    sim.simulate(replace(PAPER, command="attitude"), duration_s=0.1)  # the onboard loop: never asked
    assert used == [False]
