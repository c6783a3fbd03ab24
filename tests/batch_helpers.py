"""Shared by the tests of batched and compiled in-process flights: a study's runs, and records held
equal bit for bit."""

from __future__ import annotations

import numpy as np

from gcs_formation.log.record import ARRAYS
from gcs_formation.study.config import StudyConfig, apply_condition, parse_dist, plan


def study_runs(scenario, controller: str, n: int):
    """n runs of a study of `scenario` (wind 0-15 m/s, any direction, mass and inertia 0.9-1.2)."""
    config = StudyConfig((controller,), n, seed=2024, wind_speed=parse_dist("0:15", "w"),
                         wind_dir_deg=parse_dist("0:360", "d"), mass=parse_dist("0.9:1.2", "m"),
                         inertia=parse_dist("0.9:1.2", "i"))
    return [apply_condition(scenario, c, controller) for c in plan(config, scenario)]


def assert_same_record(alone, batched) -> None:
    """Every array, bit for bit (NaN equal to NaN), the vehicles and the events."""
    differ = [name for name in ARRAYS
              if not np.array_equal(getattr(alone, name), getattr(batched, name), equal_nan=True)]
    assert not differ, f"arrays differ: {differ}"
    assert alone.sysids == batched.sysids and alone.roles == batched.roles and alone.leader == batched.leader
    assert alone.events == batched.events
