"""The formation controller as a system: measurements in, wrench commands out, explicit state.

    update(t_s, meas (N, 12)) -> out (N, N_OUT)   # out[:, O_THRUST:O_THRUST + 4] is the command

It wraps a compiled fleet step (`backstepping.formation_step` or `pid.formation_step`, with the
estimator mode of `control.registry`), samples the leader's reference and the followers' offsets,
and owns the per-vehicle memory. Both `simulate` and the ground station use it, and both fly the
scenario's `controller` unless told otherwise.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from gcs_formation.control import backstepping, pid
from gcs_formation.control.formation import leader_frame
from gcs_formation.control.gains import G_CLEAR, G_HOLD, pack_gains
from gcs_formation.control.outputs import N_MEM, N_OUT, O_REST
from gcs_formation.control.registry import LAW_PID, pack_controller_gains, resolve_controller
from gcs_formation.scenario.model import Scenario
from gcs_formation.scenario.trajectory import WaypointTrajectory
from sitl_plant.physics.params import pack_params


class FormationController:
    def __init__(self, scenario: Scenario, estimation: bool = True, feedforward: bool | None = None,
                 controller: str | None = None, runs: int = 1) -> None:
        """controller: a `registry.CONTROLLERS` name (default: the scenario's); estimation False flies its
        variant without an estimator (backstepping-hosm -> backstepping). runs: fly that many copies of
        the scenario's formation side by side (a batched study): rows r * n_run to (r + 1) * n_run are
        run r's vehicles, each run on its own measurements, all on the same reference."""
        if runs < 1:
            raise ValueError(f"runs must be >= 1, got {runs}")
        self.scenario = scenario
        self.spec = resolve_controller(scenario.controller if controller is None else controller, estimation)
        self.controller = self.spec.name
        self.estimation = self.spec.estimates
        law = pid if self.spec.law == LAW_PID else backstepping
        self._step = law.formation_step
        self._steps = law.formation_steps
        self._n_mem = pid.N_MEM if self.spec.law == LAW_PID else N_MEM  # pid's memory extends the shared layout
        self.feedforward = scenario.feedforward if feedforward is None else feedforward
        self.assembly_s = scenario.assembly_s
        self.leader = scenario.leader_index
        self.h = scenario.control_period_s
        self.yaw_only = scenario.frame == "yaw"
        vs = scenario.vehicles
        self.runs = runs
        self.n_run = len(vs)
        """Vehicles per run: the scenario's."""
        self.n = runs * len(vs)
        self._P = np.tile(pack_params([v.nominal_params for v in vs]), (runs, 1))
        self._C = np.stack([pack_controller_gains(self.spec, scenario.pid, scenario.eso) for _ in range(self.n)])
        self.trajectory: WaypointTrajectory = scenario.trajectory
        self.offsets: list[WaypointTrajectory | None] = [v.offsets for v in vs] * runs
        self._timed = [i for i, off in enumerate(self.offsets) if off is not None and len(off.times_s) > 1]
        """Followers whose L_d changes in time: the constant ones are set once (a hundred followers'
        per-period sampling was a tenth of the station's time)."""
        self.yaw_ref_rad = scenario.yaw_ref_rad
        self.reset()

    def reset(self) -> None:
        self._G = np.tile(np.stack([pack_gains(v.gains, v.role == "leader") for v in self.scenario.vehicles]),
                          (self.runs, 1))
        self._clearance = self._G[:, G_CLEAR].copy()
        self.mem = np.zeros((self.n, self._n_mem))
        self.out = np.zeros((self.n, N_OUT))
        self.L_d = np.zeros((self.n, 3))
        self.dL_d = np.zeros((self.n, 3))
        for i, off in enumerate(self.offsets):
            if off is not None:
                self.L_d[i], self.dL_d[i] = off.sample(0.0)
        self._L_cmd = np.zeros((self.n, 3))
        self._dL_cmd = np.zeros((self.n, 3))
        self._off_ff = np.zeros((self.n, 6))
        self._assembly: dict[int, tuple[float, np.ndarray]] = {}
        """Follower -> (lift-off time, world offset P_L - P_F then)."""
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
        self.L_d[i], self.dL_d[i] = offsets.sample(0.0)
        self._timed = [j for j, off in enumerate(self.offsets) if off is not None and len(off.times_s) > 1]

    def references(self, t_s: float, meas: np.ndarray | None = None) -> None:
        """The leader's reference and the followers' L_d (the scenario's, as recorded and scored), and
        what the followers are commanded: L_d itself, or during the assembly a minimum-jerk blend
        from where each follower started to its slot (a smooth, exact reference instead of a step).

        The blend is anchored in the world, not in the leader's frame: the commanded world offset is
        D(t) = (1 - s) D0 + s R_L L_d, with D0 = P_L - P_F at lift-off. A blend in the leader's frame
        would swing with the leader's take-off tilt (in the full-attitude frame 10-20 deg within a
        second, which moves a point 1.4 m away by 0.25-0.5 m) while the follower is still far from
        its slot; anchored, only the s R_L L_d part turns with the leader. The blend's own velocity
        and acceleration, s' (R_L L_d - D0) and its exact derivative, are fed forward (`off_ff`)."""
        self.p_ref, self.v_ref, self.a_ref = self.trajectory.sample_acc(t_s)
        for i in self._timed:
            self.L_d[i], self.dL_d[i] = self.offsets[i].sample(t_s)
        self._L_cmd[:] = self.L_d
        self._dL_cmd[:] = self.dL_d
        self._off_ff[:] = 0.0
        if self.assembly_s <= 0.0 or meas is None:
            return
        for i in range(self.n):
            if i % self.n_run == 0:  # a run's first row: its leader (every run in a batch has its own)
                lead = meas[i + self.leader]
                R, w = leader_frame(lead[6:9], lead[9:12], self.yaw_only)
            if i % self.n_run == self.leader:
                continue
            if i not in self._assembly:
                # Each follower's assembly starts when it leaves the ground, from where it is then.
                if self._updated and self.out[i, O_REST] < 0.5:
                    self._assembly[i] = (t_s, lead[0:3] - meas[i, 0:3])
                else:
                    self._L_cmd[i] = R.T @ (lead[0:3] - meas[i, 0:3])
                    self._dL_cmd[i] = 0.0
                    continue
            t0, D0 = self._assembly[i]
            # The formation is assembled by t = assembly_s whenever a follower lifts off (a heavier one
            # lifts off later), so that the tail of the blend does not move with the lift-off time.
            T = max(self.assembly_s - t0, 0.5 * self.assembly_s)
            u = (t_s - t0) / T
            sb, ds, dds = _min_jerk(min(max(u, 0.0), 1.0))
            # The take-off clearance fades out with the assembly: then only the floor (gains
            # ground_floor_m; SPEC 5a: the ground) lifts a desired point that the leader's tilt swings low.
            self._G[i, G_CLEAR] = self._clearance[i] * (1.0 - sb)
            # Integrators of the position and velocity loops hold while the blend runs.
            self._G[i, G_HOLD] = 1.0 if u < 1.0 else 0.0
            if u < 1.0:
                ds, dds = ds / T, dds / T**2
                s0 = R.T @ D0  # D0 in the formation frame
                gap = self.L_d[i] - s0
                self._L_cmd[i] = s0 + sb * gap
                # d/dt (R^T D0) = -w x R^T D0: the anchored part turns backwards in the leader frame.
                self._dL_cmd[i] = sb * self.dL_d[i] + ds * gap - (1.0 - sb) * np.cross(w, s0)
                RLd = R @ self.L_d[i]
                self._off_ff[i, 0:3] = ds * (RLd - D0)
                self._off_ff[i, 3:6] = dds * (RLd - D0) + ds * (R @ (np.cross(w, self.L_d[i]) + self.dL_d[i]))

    def reference_rows(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The references `update` would fly at each of these times, where they are of time alone (no
        assembly, which follows the measured lift-off): rows (K, 9) of the leader's p_ref, v_ref,
        a_ref, and rows (K, N, 3) of L_d and dL_d (commanded as they are). None with an assembly. The
        controller is left as `references` leaves it at the last time."""
        if self.assembly_s > 0.0:
            return None
        ref = np.empty((len(times_s), 9))
        L_d, dL_d = np.empty((len(times_s), self.n, 3)), np.empty((len(times_s), self.n, 3))
        for j, t in enumerate(times_s.tolist()):
            self.references(t)
            ref[j, 0:3], ref[j, 3:6], ref[j, 6:9] = self.p_ref, self.v_ref, self.a_ref
            L_d[j], dL_d[j] = self.L_d, self.dL_d
        return ref, L_d, dL_d

    def step_args(self) -> StepArgs:
        """The compiled fleet step's arguments but the period's measurements and references; a loop
        that runs the step itself then calls `stepped`."""
        return StepArgs(self.spec.law, self.n_run, self.leader, self.yaw_ref_rad, self.yaw_only,
                        self.spec.estimator, self.feedforward, self.mem, self._G, self._C, self._P, self.h, self.out)

    def stepped(self) -> None:
        """The compiled step has run (`step_args`)."""
        self._updated = True

    def update(self, t_s: float, meas: np.ndarray) -> np.ndarray:
        """One control period: meas rows are pos_enu, vel_enu, euler, omega_flu per vehicle."""
        meas = np.ascontiguousarray(meas, dtype=np.float64)
        self.references(t_s, meas)
        if self.runs == 1:
            self._step(meas, self.leader, self.p_ref, self.v_ref, self.a_ref, self.yaw_ref_rad, 0.0, self._L_cmd,
                       self._dL_cmd, self._off_ff, self.yaw_only, self.spec.estimator, self.feedforward, self.mem,
                       self._G, self._C, self._P, self.h, self.out)
        else:
            self._steps(meas, self.n_run, self.leader, self.p_ref, self.v_ref, self.a_ref, self.yaw_ref_rad, 0.0,
                        self._L_cmd, self._dL_cmd, self._off_ff, self.yaw_only, self.spec.estimator, self.feedforward,
                        self.mem, self._G, self._C, self._P, self.h, self.out)
        self._updated = True
        return self.out


class StepArgs(NamedTuple):
    """What a compiled loop needs to run the controller's fleet step itself, period after period
    (`simulate`'s compiled periods): the law, the layout, and the controller's own arrays (its state,
    written in place, and its output rows)."""

    law: int
    n_run: int
    leader: int
    yaw_ref_rad: float
    yaw_only: bool
    estimator: int
    feedforward: bool
    mem: np.ndarray
    gains: np.ndarray
    controller_gains: np.ndarray
    params: np.ndarray
    h: float
    out: np.ndarray


def _min_jerk(u: float) -> tuple[float, float, float]:
    """s(u) = 10u^3 - 15u^4 + 6u^5 and its first two derivatives, for u in [0, 1]."""
    return (u**3 * (10.0 - 15.0 * u + 6.0 * u * u), 30.0 * u * u * (1.0 - 2.0 * u + u * u),
            60.0 * u * (1.0 - 3.0 * u + 2.0 * u * u))
