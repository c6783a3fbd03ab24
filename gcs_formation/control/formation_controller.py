"""The formation controller as a system: measurements in, wrench commands out, explicit state.

    update(t_s, meas (N, 12)) -> out (N, N_OUT)   # out[:, O_THRUST:O_THRUST + 4] is the command

It wraps the compiled `backstepping.formation_step`, samples the leader's reference and the
followers' offsets, and owns the per-vehicle memory. Both `simulate` and the ground station use it.
"""

from __future__ import annotations

import numpy as np

from gcs_formation.control.backstepping import N_MEM, N_OUT, formation_step
from gcs_formation.control.gains import pack_gains
from gcs_formation.scenario import Scenario
from gcs_formation.trajectory import WaypointTrajectory
from sitl_plant.params import pack_params


class FormationController:
    def __init__(self, scenario: Scenario, estimation: bool = True, feedforward: bool | None = None) -> None:
        self.scenario = scenario
        self.estimation = estimation
        self.feedforward = scenario.feedforward if feedforward is None else feedforward
        self.leader = scenario.leader_index
        self.h = scenario.control_period_s
        self.yaw_only = scenario.frame == "yaw"
        vs = scenario.vehicles
        self.n = len(vs)
        self._G = np.stack([pack_gains(v.gains, v.role == "leader") for v in vs])
        self._P = pack_params([v.nominal_params for v in vs])
        self.trajectory: WaypointTrajectory = scenario.trajectory
        self.offsets: list[WaypointTrajectory | None] = [v.offsets for v in vs]
        self.yaw_ref_rad = scenario.yaw_ref_rad
        self.reset()

    def reset(self) -> None:
        self.mem = np.zeros((self.n, N_MEM))
        self.out = np.zeros((self.n, N_OUT))
        self.L_d = np.zeros((self.n, 3))
        self.dL_d = np.zeros((self.n, 3))
        self.p_ref = np.zeros(3)
        self.v_ref = np.zeros(3)
        self.a_ref = np.zeros(3)

    def set_trajectory(self, trajectory: WaypointTrajectory) -> None:
        self.trajectory = trajectory

    def set_offsets(self, i: int, offsets: WaypointTrajectory) -> None:
        if i == self.leader:
            raise ValueError("the leader has no formation offset")
        self.offsets[i] = offsets

    def references(self, t_s: float) -> None:
        self.p_ref, self.v_ref, self.a_ref = self.trajectory.sample_acc(t_s)
        for i, off in enumerate(self.offsets):
            if off is not None:
                self.L_d[i], self.dL_d[i] = off.sample(t_s)

    def update(self, t_s: float, meas: np.ndarray) -> np.ndarray:
        """One control period: meas rows are pos_enu, vel_enu, euler, omega_flu per vehicle."""
        self.references(t_s)
        formation_step(np.ascontiguousarray(meas, dtype=np.float64), self.leader, self.p_ref, self.v_ref,
                       self.a_ref, self.yaw_ref_rad, 0.0, self.L_d, self.dL_d, self.yaw_only, self.estimation,
                       self.feedforward, self.mem, self._G, self._P, self.h, self.out)
        return self.out
