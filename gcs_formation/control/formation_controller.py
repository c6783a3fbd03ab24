"""The formation controller as a system: measurements in, wrench commands out, explicit state.

    update(t_s, meas (N, 12)) -> out (N, N_OUT)   # out[:, O_THRUST:O_THRUST + 4] is the command

It wraps a compiled fleet step (`backstepping.formation_step` or `pid.formation_step`, with the
estimator mode of `control.registry`), samples the leader's reference and the followers' offsets,
and owns the per-vehicle memory. Both `simulate` and the ground station use it, and both fly the
scenario's `controller` unless told otherwise.
"""

from __future__ import annotations

import numpy as np

from gcs_formation.control import backstepping, pid
from gcs_formation.control.backstepping import N_OUT, O_REST
from gcs_formation.control.gains import G_CLEAR, pack_gains
from gcs_formation.control.registry import LAW_PID, pack_controller_gains, resolve_controller
from gcs_formation.scenario import Scenario
from gcs_formation.trajectory import WaypointTrajectory
from mavlink_dialect.frames import rotation_body_to_world
from sitl_plant.params import pack_params


class FormationController:
    def __init__(self, scenario: Scenario, estimation: bool = True, feedforward: bool | None = None,
                 controller: str | None = None) -> None:
        """controller: a `registry.CONTROLLERS` name (default: the scenario's); estimation False flies its
        variant without an estimator (backstepping-hosm -> backstepping)."""
        self.scenario = scenario
        self.spec = resolve_controller(scenario.controller if controller is None else controller, estimation)
        self.controller = self.spec.name
        self.estimation = self.spec.estimates
        law = pid if self.spec.law == LAW_PID else backstepping
        self._step = law.formation_step
        self._n_mem = law.N_MEM
        self.feedforward = scenario.feedforward if feedforward is None else feedforward
        self.assembly_s = scenario.assembly_s
        self.leader = scenario.leader_index
        self.h = scenario.control_period_s
        self.yaw_only = scenario.frame == "yaw"
        vs = scenario.vehicles
        self.n = len(vs)
        self._G = np.stack([pack_gains(v.gains, v.role == "leader") for v in vs])
        self._P = pack_params([v.nominal_params for v in vs])
        self._C = np.stack([pack_controller_gains(self.spec, scenario.pid, scenario.eso) for _ in vs])
        self.trajectory: WaypointTrajectory = scenario.trajectory
        self.offsets: list[WaypointTrajectory | None] = [v.offsets for v in vs]
        self.yaw_ref_rad = scenario.yaw_ref_rad
        self.reset()

    def reset(self) -> None:
        self._G = np.stack([pack_gains(v.gains, v.role == "leader") for v in self.scenario.vehicles])
        self._clearance = self._G[:, G_CLEAR].copy()
        self.mem = np.zeros((self.n, self._n_mem))
        self.out = np.zeros((self.n, N_OUT))
        self.L_d = np.zeros((self.n, 3))
        self.dL_d = np.zeros((self.n, 3))
        self._L_cmd = np.zeros((self.n, 3))
        self._dL_cmd = np.zeros((self.n, 3))
        self._assembly: dict[int, tuple[float, np.ndarray]] = {}
        self._updated = False
        self.p_ref = np.zeros(3)
        self.v_ref = np.zeros(3)
        self.a_ref = np.zeros(3)

    def set_trajectory(self, trajectory: WaypointTrajectory) -> None:
        self.trajectory = trajectory

    def set_offsets(self, i: int, offsets: WaypointTrajectory) -> None:
        if i == self.leader:
            raise ValueError("the leader has no formation offset")
        self.offsets[i] = offsets

    def references(self, t_s: float, meas: np.ndarray | None = None) -> None:
        """The leader's reference and the followers' L_d (the scenario's, as recorded and scored), and
        what the followers are commanded: L_d itself, or during the assembly a minimum-jerk blend
        from where each follower started to L_d (a smooth, exact reference instead of a step)."""
        self.p_ref, self.v_ref, self.a_ref = self.trajectory.sample_acc(t_s)
        for i, off in enumerate(self.offsets):
            if off is not None:
                self.L_d[i], self.dL_d[i] = off.sample(t_s)
        self._L_cmd[:] = self.L_d
        self._dL_cmd[:] = self.dL_d
        if self.assembly_s <= 0.0 or meas is None:
            return
        lead = meas[self.leader]
        R = rotation_body_to_world(*((0.0, 0.0, lead[8]) if self.yaw_only else lead[6:9]))
        for i in range(self.n):
            if i == self.leader:
                continue
            if i not in self._assembly:
                # Each follower's assembly starts when it leaves the ground, from where it is then.
                if self._updated and self.out[i, O_REST] < 0.5:
                    self._assembly[i] = (t_s, R.T @ (lead[0:3] - meas[i, 0:3]))
                else:
                    self._L_cmd[i] = R.T @ (lead[0:3] - meas[i, 0:3])
                    self._dL_cmd[i] = 0.0
                    continue
            t0, start = self._assembly[i]
            u = (t_s - t0) / self.assembly_s
            sb, ds = _min_jerk(min(max(u, 0.0), 1.0))
            # The take-off clearance fades out with the assembly: then only the ground itself lifts a
            # desired point (SPEC 5a), so a formation that the leader's tilt swings low stays as it is.
            self._G[i, G_CLEAR] = self._clearance[i] * (1.0 - sb)
            if u < 1.0:
                gap = self.L_d[i] - start
                self._L_cmd[i] = start + sb * gap
                self._dL_cmd[i] = sb * self.dL_d[i] + ds / self.assembly_s * gap

    def update(self, t_s: float, meas: np.ndarray) -> np.ndarray:
        """One control period: meas rows are pos_enu, vel_enu, euler, omega_flu per vehicle."""
        meas = np.ascontiguousarray(meas, dtype=np.float64)
        self.references(t_s, meas)
        self._step(meas, self.leader, self.p_ref, self.v_ref, self.a_ref, self.yaw_ref_rad, 0.0, self._L_cmd,
                   self._dL_cmd, self.yaw_only, self.spec.estimator, self.feedforward, self.mem, self._G, self._C,
                   self._P, self.h, self.out)
        self._updated = True
        return self.out


def _min_jerk(u: float) -> tuple[float, float]:
    """s(u) = 10u^3 - 15u^4 + 6u^5 and its derivative, for u in [0, 1]."""
    return u**3 * (10.0 - 15.0 * u + 6.0 * u * u), 30.0 * u * u * (1.0 - 2.0 * u + u * u)
