"""The in-process control loop's periods, many in one compiled call: `simulate`'s loop where nothing in
a period needs Python (a wrench command, perfect sensors, a wind of time alone, references of time
alone, no sink). Each period is the very same sequence of compiled calls as the Python loop's, on the
same arrays: the truth, the controller's fleet step, the record's row, the mixer and the physics steps,
so that the record is the same, bit for bit (`tests/test_batch.py`, `tests/test_reference_runs.py`).
A period's Python costs about as much as a batch of 32 runs' compiled work in it, per run."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from gcs_formation.control import backstepping, pid
from gcs_formation.control.outputs import O_THRUST
from gcs_formation.control.registry import LAW_PID
from gcs_formation.formation_controller import StepArgs
from gcs_formation.log.record import FlightRecord, write_row
from mavlink_dialect.compiled import kernel
from sitl_plant.physics.dynamics import step_fleet_winds, true_outputs
from sitl_plant.physics.plant import T_ACCEL, T_EULER_ACCEL
from sitl_plant.physics.rotors import mix_fleet


@kernel
def _periods(step: Callable[..., None], chunk: tuple, ctrl: tuple, plant: tuple, rec: tuple) -> None:
    """Control periods k0 to k1 - 1 (rows k0 on of the record's arrays; ref, L_d, dL_d and the stage
    winds from the chunk's first period on), each as `simulate._fly` flies it: the truth under the held
    command and the wind of the last step's start, the law's fleet step (`step`, a compiled
    `formation_steps`) on the state, the row, then (but after period `last`) the command mixed and
    `sub` physics steps on the period's stage winds."""
    k0, k1, last, period_s, ref, L_d, dL_d, winds, wind_now, physics_dt_s, sub = chunk
    n_run, leader, yaw_ref, yaw_only, estimator, feedforward, mem, G, C, P_nominal, h, out = ctrl
    X, W_cmd, P_true = plant
    T, MEAS, CMD, XI1, XI2, FBAR, TRUE, WIND, PREF, OFF, SIND, VD, ERR, SAT, REST, true_state, TS = rec
    n = X.shape[0]
    meas = np.empty((n, 12))
    true_accel = np.empty((n, 6))
    wrench = np.empty((n, 4))
    off_ff = np.zeros((n, 6))
    p_ref, v_ref, a_ref = np.empty(3), np.empty(3), np.empty(3)
    for k in range(k0, k1):
        j = k - k0
        t = k * period_s
        for i in range(n):
            for c in range(12):
                meas[i, c] = X[i, c]
        truth = true_outputs(X, W_cmd, wind_now, P_true)
        for i in range(n):
            for c in range(3):
                true_accel[i, c] = truth[i, T_ACCEL + c]
                true_accel[i, 3 + c] = truth[i, T_EULER_ACCEL + c]
        for c in range(3):  # own rows: the fleet step's arrays are the Python loop's (contiguous, compiled once)
            p_ref[c], v_ref[c], a_ref[c] = ref[j, c], ref[j, 3 + c], ref[j, 6 + c]
        # One run's formation_steps is its formation_step (the same computation).
        step(meas, n_run, leader, p_ref, v_ref, a_ref, yaw_ref, 0.0, L_d[j], dL_d[j], off_ff, yaw_only, estimator,
             feedforward, mem, G, C, P_nominal, h, out)
        write_row(k, t, meas, out, true_accel, wind_now, p_ref, L_d[j], T, MEAS, CMD, XI1, XI2, FBAR, TRUE, WIND,
                  PREF, OFF, SIND, VD, ERR, SAT, REST, true_state, TS)
        if k == last:
            return
        for i in range(n):
            for c in range(4):
                wrench[i, c] = out[i, O_THRUST + c]
        mix_fleet(wrench, P_true, W_cmd)
        s0 = 2 * sub * j
        step_fleet_winds(X, W_cmd, winds[s0:s0 + 2 * sub + 1], P_true, physics_dt_s)
        wind_now = winds[s0 + 2 * sub - 2]


# One compiled loop per law, so that a process compiles only the law it flies (both in one kernel
# cost a cold start 20 s more); `_periods` takes the law's step as a compiled function.
@kernel
def fly_periods_backstepping(chunk: tuple, ctrl: tuple, plant: tuple, rec: tuple) -> None:
    """`_periods` with `backstepping.formation_steps` (every controller but the PID)."""
    _periods(backstepping.formation_steps, chunk, ctrl, plant, rec)


@kernel
def fly_periods_pid(chunk: tuple, ctrl: tuple, plant: tuple, rec: tuple) -> None:
    """`_periods` with `pid.formation_steps`."""
    _periods(pid.formation_steps, chunk, ctrl, plant, rec)


def fly_chunk(rec: FlightRecord, k0: int, k1: int, last: int, period_s: float,
              refs: tuple[np.ndarray, np.ndarray, np.ndarray], args: StepArgs, plant: tuple[np.ndarray, ...],
              winds: np.ndarray, wind_now: np.ndarray, physics_dt_s: float, sub: int) -> None:
    """Periods k0 to k1 - 1 compiled, into the record's rows from k0 on (`Recorder.rows_ahead`), with
    the controller's step arguments (`FormationController.step_args`) and the plant's state, rotor
    commands and true parameter rows (written in place)."""
    ref, L_d, dL_d = refs
    fly = fly_periods_pid if args.law == LAW_PID else fly_periods_backstepping
    chunk = (k0, k1, last, period_s, ref, L_d, dL_d, winds, np.ascontiguousarray(wind_now, dtype=np.float64),
             physics_dt_s, sub)
    ctrl = (args.n_run, args.leader, args.yaw_ref_rad, args.yaw_only, args.estimator, args.feedforward, args.mem,
            args.gains, args.controller_gains, args.params, args.h, args.out)
    arrays = (rec.t_s, rec.meas, rec.cmd, rec.xi1, rec.xi2, rec.f_bar, rec.true_accel, rec.wind_enu, rec.p_ref,
              rec.offsets, rec.sin_d, rec.v_d, rec.error, rec.saturated, rec.resting,
              np.full((len(plant[0]), 12), np.nan), rec.true_state)
    fly(chunk, ctrl, plant, arrays)
