"""The in-process path: the plant and the controller in one process, as fast as the machine allows.

It runs the very same `Plant` and `FormationController` objects as the SITL path; only the wire
(float32 rounding, MAVLink framing) is missing.
"""

from __future__ import annotations

import time

import numpy as np

from gcs_formation.control.outputs import O_THRUST
from gcs_formation.formation_controller import FormationController
from gcs_formation.interrupts import whole
from gcs_formation.log.record import FlightRecord, Recorder, StepSink
from gcs_formation.scenario.model import Scenario
from sitl_plant.physics.plant import T_ACCEL, T_EULER_ACCEL, Plant
from sitl_plant.physics.wind import PaperWind


def build_plant(scenario: Scenario) -> Plant:
    vs = scenario.vehicles
    return Plant([v.true_params for v in vs], [v.initial for v in vs],
                 PaperWind([v.wind for v in vs], seed=scenario.seed, keys=[v.sysid for v in vs]),
                 physics_dt_s=scenario.physics_dt_s)


def simulate(scenario: Scenario, estimation: bool = True, duration_s: float | None = None,
             controller: FormationController | None = None, sink: StepSink | None = None
             ) -> tuple[FlightRecord, float]:
    """Fly the scenario in-process; returns the record and the wall time (s). Each recorded period
    and event also goes to `sink` (e.g. a `log.McapLogger`), as it happens."""
    duration = scenario.duration_s if duration_s is None else duration_s
    plant = build_plant(scenario)
    ctrl = controller or FormationController(scenario, estimation)
    n_ctrl = round(duration / scenario.control_period_s)
    sub = scenario.steps_per_control
    rec = Recorder([v.sysid for v in scenario.vehicles], [v.role for v in scenario.vehicles],
                   ctrl.leader, scenario.frame, n_ctrl + 1, ctrl.estimation, sink)
    rec.event(0.0, f"in-process simulation: {len(scenario.vehicles)} vehicles, {duration:g} s, "
                   f"estimation {'on' if ctrl.estimation else 'off'}"
                   + ("" if ctrl.controller in ("backstepping-hosm", "backstepping") else f", {ctrl.controller}"))
    true_accel = np.empty((plant.n, 6))
    update = whole(ctrl.update)  # compiled calls: an interrupt comes after them, never as a SystemError out of one
    wall0 = time.perf_counter()
    for k in range(n_ctrl + 1):
        t = k * scenario.control_period_s
        meas = plant.state[:, :12]
        truth = plant.truth()
        true_accel[:, 0:3] = truth[:, T_ACCEL:T_ACCEL + 3]
        true_accel[:, 3:6] = truth[:, T_EULER_ACCEL:T_EULER_ACCEL + 3]
        out = update(t, meas)
        rec.append(t, meas, out, true_accel, plant.wind_now, ctrl.p_ref, ctrl.L_d)
        if k == n_ctrl:
            break
        plant.set_commands(out[:, O_THRUST:O_THRUST + 4])
        plant.step(sub)
    return rec.finish(), time.perf_counter() - wall0
