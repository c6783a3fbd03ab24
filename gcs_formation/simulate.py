"""The in-process path: the plant and the controller in one process, as fast as the machine allows.

It runs the very same `Plant` and `FormationController` objects as the SITL path; only the wire
(float32 rounding, MAVLink framing) is missing. Where a scenario gives its vehicles sensor errors
(`sitl_plant.physics.sensors`), the controller flies on the measured state and the record keeps the
true one beside it. With an attitude or rate command (`scenario.command`)
the vehicles' own inner loop is the SITL vehicle's onboard attitude controller (`OnboardAttitude`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from gcs_formation.control.outputs import O_THRUST
from gcs_formation.control.setpoints import WRENCH, attitude_targets
from gcs_formation.formation_controller import FormationController, StepArgs
from gcs_formation.interrupts import whole
from gcs_formation.log.record import Event, FlightRecord, Recorder, StepSink, split_runs
from gcs_formation.periods import fly_chunk
from gcs_formation.scenario.model import Scenario
from mavlink_dialect.frames import normalised_to_thrust, thrust_to_normalised
from sitl_plant.autopilot.attitude import AttitudeGains, fleet_setpoint_wrenches, gain_rows
from sitl_plant.physics.params import pack_params
from sitl_plant.physics.plant import T_ACCEL, T_EULER_ACCEL, Plant
from sitl_plant.physics.sensors import Sensors
from sitl_plant.physics.wind import PaperWind


def build_plant(*scenarios: Scenario) -> Plant:
    """The plant of these runs' vehicles, in order, each run's air seeded by its own seed (one run: its
    scenario; several: a batch flown as one fleet, `simulate_batch`)."""
    vs = [v for s in scenarios for v in s.vehicles]
    return Plant([v.true_params for v in vs], [v.initial for v in vs],
                 PaperWind([v.wind for v in vs], seed=[s.seed for s in scenarios for _ in s.vehicles],
                           keys=[v.sysid for v in vs]),
                 physics_dt_s=scenarios[0].physics_dt_s)


class OnboardAttitude:
    """The vehicles' own attitude and rate loops, in-process: what a SITL vehicle in OFFBOARD does with
    a SET_ATTITUDE_TARGET each control period (`Autopilot.control`: the compiled attitude law and the
    prioritised allocation, `fleet_setpoint_wrenches`; here one call for the fleet), with its true
    parameters (a vehicle knows itself). The thrust goes through the wire's normalisation both ways:
    the ground normalises with the hover thrust it believes (nominal mass), the vehicle reads it with
    its own (true mass), as PX4's MPC_THR_HOVER works."""

    def __init__(self, scenario: Scenario, command: str, gains: AttitudeGains | None = None,
                 exact_thrust: bool = False) -> None:
        """exact_thrust: the ground normalises with the true hover thrust, so that the vehicle applies
        exactly the thrust the controller asked for (a study of what the normalisation contributes)."""
        vs = scenario.vehicles
        self.command = command
        self.true = [v.true_params for v in vs]
        self.p_rows = pack_params(self.true)
        believed = self.true if exact_thrust else [v.nominal_params for v in vs]
        self.believed_hover_n = [p.hover_thrust_n for p in believed]
        self.hover_norm = [round(p.hover_thrust_n / p.thrust_max_n, 3) for p in self.true]
        """MPC_THR_HOVER as a SITL vehicle sets it for itself."""
        self._gains = gain_rows(gains or AttitudeGains())

    def wrenches(self, state: np.ndarray, out: np.ndarray, meas: np.ndarray) -> np.ndarray:
        """(N, 4): the wrench each vehicle applies for the controller's output rows `out`."""
        tg = attitude_targets(out, meas, self.command)
        thrust = np.array([normalised_to_thrust(thrust_to_normalised(t, hn, believed), hn, p.hover_thrust_n,
                                                p.thrust_max_n)
                           for t, hn, believed, p in zip(tg.thrust_n.tolist(), self.hover_norm, self.believed_hover_n,
                                                         self.true, strict=True)])
        euler = np.zeros((len(self.true), 3)) if tg.euler_enu is None else tg.euler_enu
        return fleet_setpoint_wrenches(np.ascontiguousarray(state), euler, tg.euler_enu is not None,
                                       np.ascontiguousarray(tg.rates_flu), thrust, self.p_rows, *self._gains)


def _opening(scenario: Scenario, ctrl: FormationController, duration_s: float) -> str:
    """The first event of an in-process flight."""
    return (f"in-process simulation: {len(scenario.vehicles)} vehicles, {duration_s:g} s, "
            f"estimation {'on' if ctrl.estimation else 'off'}"
            + ("" if ctrl.controller in ("backstepping-hosm", "backstepping") else f", {ctrl.controller}")
            + ("" if scenario.command == WRENCH else f", {scenario.command} command"))


def build_sensors(scenarios: Sequence[Scenario]) -> Sensors | None:
    """The sensors between the plant and the controller of these runs' vehicles (seeded per run and
    vehicle, `sitl_plant.physics.sensors`), None where every one is perfect (the built-in scenarios)."""
    vs = [(s.seed, v) for s in scenarios for v in s.vehicles]
    sensors = Sensors([v.sensors for _, v in vs], seed=[seed for seed, _ in vs], keys=[v.sysid for _, v in vs],
                      period_s=scenarios[0].control_period_s)
    return sensors if sensors.active else None


CHUNK_PERIODS = 500
"""Control periods per compiled call of the loop's fast path (`periods.fly_periods_*`): its references
and stage winds are made a chunk at a time (about 5 MB for a batch of 32 paper runs)."""


def _fly_compiled(scenario: Scenario, plant: Plant, ctrl: FormationController, rec: Recorder, n_ctrl: int) -> bool:
    """`_fly`'s loop as compiled chunks of periods, where a period needs no Python; False (nothing
    flown) where one does: sensors, an onboard inner loop, a wind of position or state, an assembly,
    a sink that sees each row."""
    if plant.sensors is not None or rec.sink is not None or rec.fold is not None or not plant.wind_of_time_alone:
        return False
    sub = scenario.steps_per_control
    h = scenario.control_period_s
    args = ctrl.step_args()
    state = (plant.state, plant.rotor_cmd, plant.packed_params)
    for k0 in range(0, n_ctrl + 1, CHUNK_PERIODS):
        k1 = min(k0 + CHUNK_PERIODS, n_ctrl + 1)
        refs = ctrl.reference_rows(np.arange(k0, k1) * h)
        if refs is None:
            if k0 == 0:
                return False
            raise RuntimeError("the references stopped being of time alone in flight")
        steps = sub * (min(k1, n_ctrl) - k0)  # none after the last period
        winds = plant.stage_winds(steps) if steps else np.zeros((1, plant.n, 3))
        _chunk(rec, k0, k1, n_ctrl, h, refs, args, plant, state, winds, steps, sub, ctrl)
    return True


@whole  # an interrupt comes after a chunk and its bookkeeping, never between them
def _chunk(rec: Recorder, k0: int, k1: int, last: int, h: float, refs: tuple[np.ndarray, np.ndarray, np.ndarray],
           args: StepArgs, plant: Plant, state: tuple[np.ndarray, ...], winds: np.ndarray, steps: int, sub: int,
           ctrl: FormationController) -> None:
    r, k = rec.rows_ahead(k1 - k0)
    if k != k0:
        raise RuntimeError(f"the record's next row is {k}, the loop's period {k0}")
    fly_chunk(r, k0, k1, last, h, refs, args, state, winds, plant.wind_now, plant.physics_dt_s, sub)
    rec.wrote(k1 - k0)
    ctrl.stepped()
    if steps:
        plant.stepped(steps, winds)


def _fly(scenario: Scenario, plant: Plant, ctrl: FormationController, rec: Recorder,
         onboard: OnboardAttitude | None, n_ctrl: int) -> float:
    """The control loop of every in-process flight; returns its wall time (s). The controller sees
    what the sensors measure of the state (the state itself without them); the record keeps both.
    Where a period needs no Python, the loop runs as compiled chunks of periods (`periods`), with
    the same bits."""
    sub = scenario.steps_per_control
    wall0 = time.perf_counter()
    if onboard is None and _fly_compiled(scenario, plant, ctrl, rec, n_ctrl):
        return time.perf_counter() - wall0
    true_accel = np.empty((plant.n, 6))
    update = whole(ctrl.update)  # compiled calls: an interrupt comes after them, never as a SystemError out of one
    same = np.full((plant.n, 12), np.nan)  # the record's true state: NaN where it is the measured one
    for k in range(n_ctrl + 1):
        t = k * scenario.control_period_s
        state = plant.state[:, :12]
        meas, true_state = (state, same) if plant.sensors is None else (plant.measured(), state)
        truth = plant.truth()
        true_accel[:, 0:3] = truth[:, T_ACCEL:T_ACCEL + 3]
        true_accel[:, 3:6] = truth[:, T_EULER_ACCEL:T_EULER_ACCEL + 3]
        out = update(t, meas)
        rec.append(t, meas, out, true_accel, plant.wind_now, ctrl.p_ref, ctrl.L_d, true_state)
        if k == n_ctrl:
            break
        if onboard is None:
            plant.set_commands(out[:, O_THRUST:O_THRUST + 4])
        else:
            plant.set_commands(onboard.wrenches(plant.state, out, meas))
        plant.step(sub)
    return time.perf_counter() - wall0


def simulate(scenario: Scenario, estimation: bool = True, duration_s: float | None = None,
             controller: FormationController | None = None, sink: StepSink | None = None,
             onboard: OnboardAttitude | None = None) -> tuple[FlightRecord, float]:
    """Fly the scenario in-process; returns the record and the wall time (s). Each recorded period
    and event also goes to `sink` (e.g. a `log.McapLogger`), as it happens. `onboard`: the vehicles'
    own inner loop for an attitude or rate command (default: the SITL vehicle's, `OnboardAttitude`)."""
    duration = scenario.duration_s if duration_s is None else duration_s
    plant = build_plant(scenario)
    ctrl = controller or FormationController(scenario, estimation)
    n_ctrl = round(duration / scenario.control_period_s)
    rec = Recorder([v.sysid for v in scenario.vehicles], [v.role for v in scenario.vehicles],
                   ctrl.leader, scenario.frame, n_ctrl + 1, ctrl.estimation, sink)
    rec.event(0.0, _opening(scenario, ctrl, duration))
    if onboard is None and scenario.command != WRENCH:
        onboard = OnboardAttitude(scenario, scenario.command)
    plant.sensors = build_sensors([scenario])
    wall = _fly(scenario, plant, ctrl, rec, onboard, n_ctrl)
    return rec.finish(), wall


def batch_mismatch(scenarios: Sequence[Scenario]) -> str | None:
    """Why these scenarios cannot fly as one batch (None if they can): a batch shares everything but
    each run's seed, true parameters, initial state and wind."""
    if not scenarios:
        return "no scenarios"
    first = scenarios[0]

    def ground(s: Scenario) -> tuple:  # what the controller sees of a scenario: one for the whole batch
        return (replace(s, name="", seed=0, source="", vehicles=()),
                tuple((v.role, v.nominal_params, v.gains, v.offsets) for v in s.vehicles))

    key = ground(first)
    for i, s in enumerate(scenarios[1:], 1):
        if ground(s) != key:
            return f"run {i} differs from run 0 in more than its seed, true parameters, initial state and wind"
    return None


def simulate_batch(scenarios: Sequence[Scenario], duration_s: float | None = None) -> tuple[list[FlightRecord], float]:
    """Fly runs side by side as one fleet: one plant and one controller whose rows are every run's
    vehicles, so that a period costs a few compiled calls for the whole batch instead of a loop of
    Python per run. Each run's record equals `simulate(scenario)`'s, bit for bit (its own seed, true
    parameters and wind; `tests/test_batch.py`). The scenarios must agree on everything else
    (`batch_mismatch`). Returns the records, in order, and the wall time (s)."""
    _, records, wall = fly_batch_record(scenarios, duration_s)
    return records, wall


def fly_batch_record(scenarios: Sequence[Scenario], duration_s: float | None = None
                     ) -> tuple[FlightRecord, list[FlightRecord], float]:
    """`simulate_batch`, with the batch's own record too (every run's vehicles side by side; the runs'
    records are views of it), for a caller that scores every run at once (`metrics.Summary.add`'s
    n_run)."""
    why = batch_mismatch(scenarios)
    if why is not None:
        raise ValueError(f"cannot batch these runs: {why}")
    first = scenarios[0]
    duration = first.duration_s if duration_s is None else duration_s
    vs = [v for s in scenarios for v in s.vehicles]
    plant = build_plant(*scenarios)
    ctrl = FormationController(first, runs=len(scenarios))
    n_ctrl = round(duration / first.control_period_s)
    rec = Recorder([v.sysid for v in vs], [v.role for v in vs], ctrl.leader, first.frame, n_ctrl + 1,
                   ctrl.estimation)
    onboard = None if first.command == WRENCH else OnboardAttitude(replace(first, vehicles=tuple(vs)), first.command)
    plant.sensors = build_sensors(scenarios)
    wall = _fly(first, plant, ctrl, rec, onboard, n_ctrl)
    opening = [Event(0.0, _opening(s, ctrl, duration)) for s in scenarios]
    runs = [([v.sysid for v in s.vehicles], [v.role for v in s.vehicles], [e]) for s, e in zip(scenarios, opening,
                                                                                              strict=True)]
    batch = rec.finish()
    records = split_runs(batch, runs)
    for s, r in zip(scenarios, records, strict=True):
        if all(v.sensors.off for v in s.vehicles):  # as flown alone: no second state beside the measured one
            r.true_state[...] = np.nan
    return batch, records, wall
