"""A refactor changes no result: the lockstep runs of the built-in scenarios, and their in-process
simulations, record the same arrays, bit for bit, as the recording in `tests/data/reference_runs.json`
(made before the layout move; re-recorded only by a change meant to move the numbers, which says why)."""

from __future__ import annotations

import json

import pytest

from tests.reference_runs import REFERENCE, SCENARIOS, lockstep_fingerprint, simulate_fingerprint

REF = json.loads(REFERENCE.read_text())


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_simulate_records_the_reference_arrays(scenario):
    assert simulate_fingerprint(scenario) == REF[scenario]["simulate"]


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.heavy
def test_lockstep_run_records_the_reference_arrays(scenario):
    got = lockstep_fingerprint(scenario)
    differ = sorted(name for name in got if got[name] != REF[scenario]["lockstep"][name])
    assert not differ, f"{scenario}: arrays differ from the reference: {differ}"
