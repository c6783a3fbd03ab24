"""The in-process control loop's periods, many in one compiled call: `simulate`'s loop where nothing in
a period needs Python (a wrench command, perfect sensors, a wind of time alone, references of time
alone, no sink). Each period is the very same sequence of compiled calls as the Python loop's, on the
same arrays: the truth, the controller's fleet step, the record's row, the mixer and the physics steps,
so that the record is the same, bit for bit (`tests/test_batch.py`, `tests/test_reference_runs.py`).
A period's Python costs about as much as a batch of 32 runs' compiled work in it, per run."""

from __future__ import annotations

import numpy as np
from numba import njit

from gcs_formation.control import backstepping, pid
from gcs_formation.control.outputs import O_THRUST
from gcs_formation.control.registry import LAW_PID
from gcs_formation.log.record import FlightRecord, write_row
from sitl_plant.physics.dynamics import step_fleet_winds, true_outputs
from sitl_plant.physics.plant import T_ACCEL, T_EULER_ACCEL
from sitl_plant.physics.rotors import mix_fleet


@njit(cache=True)
def _control(law: int, runs: int, meas: np.ndarray, n_run: int, leader: int, p_ref: np.ndarray, v_ref: np.ndarray,
             a_ref: np.ndarray, yaw_ref: float, L_d: np.ndarray, dL_d: np.ndarray, off_ff: np.ndarray, yaw_only: bool,
             estimator: int, feedforward: bool, mem: np.ndarray, G: np.ndarray, C: np.ndarray, P: np.ndarray, h: float,
             out: np.ndarray) -> None:
    """The fleet step `FormationController.update` calls for this law and layout."""
    if law == LAW_PID:
        if runs == 1:
            pid.formation_step(meas, leader, p_ref, v_ref, a_ref, yaw_ref, 0.0, L_d, dL_d, off_ff, yaw_only,
                               estimator, feedforward, mem, G, C, P, h, out)
        else:
            pid.formation_steps(meas, n_run, leader, p_ref, v_ref, a_ref, yaw_ref, 0.0, L_d, dL_d, off_ff, yaw_only,
                                estimator, feedforward, mem, G, C, P, h, out)
    elif runs == 1:
        backstepping.formation_step(meas, leader, p_ref, v_ref, a_ref, yaw_ref, 0.0, L_d, dL_d, off_ff, yaw_only,
                                    estimator, feedforward, mem, G, C, P, h, out)
    else:
        backstepping.formation_steps(meas, n_run, leader, p_ref, v_ref, a_ref, yaw_ref, 0.0, L_d, dL_d, off_ff,
                                     yaw_only, estimator, feedforward, mem, G, C, P, h, out)


@njit(cache=True)
def fly_periods(k0: int, k1: int, last: int, period_s: float, ref: np.ndarray, L_d: np.ndarray, dL_d: np.ndarray,
                law: int, runs: int, n_run: int, leader: int, yaw_ref: float, yaw_only: bool, estimator: int,
                feedforward: bool, mem: np.ndarray, G: np.ndarray, C: np.ndarray, P_nominal: np.ndarray, h: float,
                out: np.ndarray, X: np.ndarray, W_cmd: np.ndarray, P_true: np.ndarray, winds: np.ndarray,
                wind_now: np.ndarray, physics_dt_s: float, sub: int, T: np.ndarray, MEAS: np.ndarray, CMD: np.ndarray,
                XI1: np.ndarray, XI2: np.ndarray, FBAR: np.ndarray, TRUE: np.ndarray, WIND: np.ndarray,
                PREF: np.ndarray, OFF: np.ndarray, SIND: np.ndarray, VD: np.ndarray, ERR: np.ndarray, SAT: np.ndarray,
                REST: np.ndarray, true_state: np.ndarray, TS: np.ndarray) -> None:
    """Control periods k0 to k1 - 1 (rows k0 on of the record's arrays; ref, L_d, dL_d and the stage
    winds from the chunk's first period on), each as `simulate._fly` flies it: the truth under the held
    command and the wind of the last step's start, the fleet step on the state, the row, then (but
    after period `last`) the command mixed and `sub` physics steps on the period's stage winds."""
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
        _control(law, runs, meas, n_run, leader, p_ref, v_ref, a_ref, yaw_ref, L_d[j], dL_d[j], off_ff, yaw_only,
                 estimator, feedforward, mem, G, C, P_nominal, h, out)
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


def fly_chunk(rec: FlightRecord, k0: int, k1: int, last: int, period_s: float,
              refs: tuple[np.ndarray, np.ndarray, np.ndarray], args: tuple, plant_arrays: tuple, winds: np.ndarray,
              wind_now: np.ndarray, physics_dt_s: float, sub: int) -> None:
    """`fly_periods` with the record's arrays (rows from k0 on: `Recorder.rows_ahead`) and NaN true state."""
    ref, L_d, dL_d = refs
    fly_periods(k0, k1, last, period_s, ref, L_d, dL_d, *args, *plant_arrays, winds,
                np.ascontiguousarray(wind_now, dtype=np.float64), physics_dt_s, sub, rec.t_s, rec.meas, rec.cmd,
                rec.xi1, rec.xi2, rec.f_bar, rec.true_accel, rec.wind_enu, rec.p_ref, rec.offsets, rec.sin_d, rec.v_d,
                rec.error, rec.saturated, rec.resting, np.full((len(plant_arrays[0]), 12), np.nan), rec.true_state)
