"""Batched in-process flights (`simulate.simulate_batch`): runs flown side by side as one fleet record
exactly what each records flown alone, for every controller, and a batch refuses runs that differ in
more than a run may."""

from __future__ import annotations

from dataclasses import replace

import pytest

from gcs_formation.control.registry import CONTROLLERS
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import batch_mismatch, simulate, simulate_batch
from gcs_formation.study.config import StudyConfig, parse_dist, plan
from tests.batch_helpers import assert_same_record as _assert_same
from tests.batch_helpers import study_runs as _runs

PAPER = load_scenario("paper")


@pytest.mark.parametrize("controller", list(CONTROLLERS))
def test_a_batch_records_what_each_run_records_alone(controller):
    runs = _runs(PAPER, controller, 3)
    assert len({s.seed for s in runs}) == 3  # each run its own seed, vehicles and wind
    batched, _ = simulate_batch(runs, duration_s=2.5)
    # Flown as one fleet: the runs' records are parts of one record, not flights of their own.
    whole = batched[0].meas.base
    assert whole is not None and all(rec.meas.base is whole for rec in batched[1:])
    for s, rec in zip(runs, batched, strict=True):
        _assert_same(simulate(s, duration_s=2.5)[0], rec)


@pytest.mark.parametrize("variant", ["assembly", "leader-last", "attitude"])
def test_a_batch_is_exact_for_the_assembly_a_leader_not_first_and_an_attitude_command(variant):
    base = {"assembly": load_scenario("paper-tuned"),
            "leader-last": replace(PAPER, vehicles=PAPER.vehicles[::-1]),
            "attitude": replace(PAPER, command="attitude")}[variant]
    runs = _runs(base, "backstepping-hosm", 2)
    batched, _ = simulate_batch(runs, duration_s=3.0)
    for s, rec in zip(runs, batched, strict=True):
        _assert_same(simulate(s, duration_s=3.0)[0], rec)
        assert rec.resting[-1].sum() == 0  # airborne: the comparison covered a flight, not a wait


def test_runs_that_differ_in_more_than_seed_vehicles_and_wind_are_refused():
    runs = _runs(PAPER, "backstepping-hosm", 2)
    assert batch_mismatch(runs) is None
    assert batch_mismatch([]) == "no scenarios"
    for other in (replace(runs[1], controller="pid"), replace(runs[1], duration_s=5.0),
                  replace(runs[1], vehicles=runs[1].vehicles[:2]),
                  replace(runs[1], vehicles=(replace(runs[1].vehicles[0], gains=replace(runs[1].vehicles[0].gains,
                                                                                        vel_k=(9.0, 9.0, 9.0))),
                                             *runs[1].vehicles[1:]))):
        assert "run 1 differs" in batch_mismatch([runs[0], other])
        with pytest.raises(ValueError, match="cannot batch"):
            simulate_batch([runs[0], other], duration_s=0.1)


def test_a_batched_studys_rows_are_the_rows_of_its_runs_flown_alone():
    from gcs_formation.study.config import Task
    from gcs_formation.study.runner import batches, fly_batch, fly_task

    config = StudyConfig(tuple(CONTROLLERS), 2, seed=11, wind_speed=parse_dist("0:12", "w"),
                         mass=parse_dist("0.9:1.2", "m"))
    tasks = [Task(k * 4 + j, c, cond, PAPER, 3.0, config.fail_error_m, config.fail_saturation)
             for k, cond in enumerate(plan(config, PAPER)) for j, c in enumerate(config.controllers)]
    work = batches(tasks, 1)
    assert [len(b) for b in work] == [2] * 4 and all(len({t.controller for t in b}) == 1 for b in work)
    for batch in work:
        rows = fly_batch(batch)
        assert rows == [fly_task(t) for t in batch]
