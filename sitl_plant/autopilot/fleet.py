"""The autopilots of a whole plant stepped together: compiled checks over every vehicle's row."""

from __future__ import annotations

import numpy as np

from mavlink_dialect.compiled import kernel
from mavlink_dialect.frames import GeoOrigin
from sitl_plant.autopilot.attitude import AttitudeGains
from sitl_plant.autopilot.board import Board
from sitl_plant.autopilot.status import STATE_LIMIT, Environment
from sitl_plant.autopilot.vehicle import Autopilot
from sitl_plant.config import DEFAULT_ORIGIN, VehicleConfig
from sitl_plant.physics.dynamics import POS, VEL, resting
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.rotors import mix_checked


@kernel
def _control_attention(armed: np.ndarray, failsafe: np.ndarray, attitude: np.ndarray, last_command_wall: np.ndarray,
                       timeout_s: np.ndarray, now: float, realtime: bool) -> np.ndarray:
    """Vehicles whose `Autopilot.control` does something: armed, and in failsafe, flying an attitude
    setpoint, or (real time) timed out. For the others it returns at once."""
    out = np.empty(armed.shape[0], dtype=np.int64)
    k = 0
    for i in range(armed.shape[0]):
        if armed[i] and (failsafe[i] or attitude[i] or (realtime and now - last_command_wall[i] > timeout_s[i])):
            out[k] = i
            k += 1
    return out[:k]


@kernel
def _after_step_attention(X: np.ndarray, W_cmd: np.ndarray, wind_enu: np.ndarray, P: np.ndarray,
                          last_good: np.ndarray, airborne: np.ndarray, failsafe: np.ndarray,
                          airborne_m: np.ndarray, limit: float, sink_mps: np.ndarray) -> np.ndarray:
    """`Autopilot.after_step`'s checks for every vehicle: the ones with something to do (state not
    sane, touching down, taking off, in failsafe) are returned; the others only keep their state as
    the last good one, done here."""
    out = np.empty(X.shape[0], dtype=np.int64)
    k = 0
    for i in range(X.shape[0]):
        x = X[i]
        sane = True
        for j in range(x.shape[0]):
            if not abs(x[j]) <= limit:  # NaN fails the comparison too
                sane = False
        attention = not sane or failsafe[i]
        if not attention:
            z = x[POS + 2]
            grounded = z <= 1e-9 and resting(x, W_cmd[i], wind_enu[i], P[i])
            attention = (airborne[i] and grounded) or (not airborne[i] and z > airborne_m[i])
        if attention:
            out[k] = i
            k += 1
        else:
            last_good[i, :] = x
            if x[POS + 2] > 1e-9:
                sink_mps[i] = -x[VEL + 2]
    return out[:k]


@kernel
def _ordinary_wrenches(thrust: np.ndarray, torque_flu: np.ndarray, vehicles: np.ndarray, P: np.ndarray,
                       f_max: np.ndarray, armed: np.ndarray, failsafe: np.ndarray) -> tuple[bool, np.ndarray]:
    """Whether every wrench command j (for vehicles[j]) is one `Autopilot.command_wrench` takes without
    a word, as far as the board tells (finite, thrust >= 0, within the rotors' limits, for an armed
    vehicle out of failsafe), and the rotor speeds `mix` gives each (valid when it is)."""
    k = thrust.shape[0]
    for j in range(k):
        v = vehicles[j]
        if not (np.isfinite(thrust[j]) and thrust[j] >= 0.0 and armed[v] and not failsafe[v]):
            return False, np.empty((0, 4))
        for q in range(3):
            if not np.isfinite(torque_flu[j, q]):
                return False, np.empty((0, 4))
    saturated, w = mix_checked(thrust, torque_flu, vehicles, P, f_max)
    for j in range(k):
        if saturated[j]:
            return False, w
    return True, w


@kernel
def _take_ordinary(thrust: np.ndarray, torque_flu: np.ndarray, vehicles: np.ndarray, P: np.ndarray,
                   f_max: np.ndarray, armed: np.ndarray, failsafe: np.ndarray, rotor_cmd: np.ndarray,
                   last_command_wall: np.ndarray, now: float) -> bool:
    """If every wrench command j is ordinary (`_ordinary_wrenches`): each in order, vehicles[j] holds
    its rotor speeds, commanded at `now`, and True; else nothing changes, and False. One compiled
    call: at a few vehicles a lockstep turn's receive is mostly the calls' own cost."""
    ok, speeds = _ordinary_wrenches(thrust, torque_flu, vehicles, P, f_max, armed, failsafe)
    if not ok:
        return False
    for j in range(vehicles.shape[0]):
        v = vehicles[j]
        for i in range(4):
            rotor_cmd[v, i] = speeds[j, i]
        last_command_wall[v] = now
    return True


class Fleet:
    """The autopilots of every vehicle of a plant, sharing one `Board`: the per-control-period work
    (`control`, `after_step`) is one compiled check over the fleet, then Python only for the
    vehicles that need it (same results as calling each autopilot's method)."""

    def __init__(self, plant: Plant, cfgs: list[VehicleConfig] | tuple[VehicleConfig, ...], env: Environment,
                 control_period_s: float, gains: AttitudeGains | None = None,
                 origin: GeoOrigin = DEFAULT_ORIGIN) -> None:
        self.plant = plant
        self.board = Board(plant.n)
        self.autopilots = [Autopilot(plant, i, c, env, control_period_s, gains, self.board, origin)
                           for i, c in enumerate(cfgs)]

    def control(self, now: float, realtime: bool) -> None:
        """`Autopilot.control` of every vehicle."""
        b = self.board
        aps = self.autopilots
        for i in _control_attention(b.armed, b.failsafe, b.attitude, b.last_command_wall, b.command_timeout_s,
                                    float(now), realtime).tolist():
            aps[i].control(now, realtime)

    def premix(self, vehicles: np.ndarray, thrust: np.ndarray, torque_flu: np.ndarray
               ) -> list[tuple[bool, np.ndarray, int]]:
        """For a batch of wrench commands (command j for vehicle vehicles[j]), what `command_wrench`
        computes for each, in one compiled call: its `premixed` argument."""
        sat, w = mix_checked(np.ascontiguousarray(thrust, dtype=np.float64),
                             np.ascontiguousarray(torque_flu, dtype=np.float64), vehicles, self.plant.packed_params,
                             self.board.f_max)
        aps = self.autopilots
        return [(s, w[j], aps[v].params_gen) for j, (s, v) in enumerate(zip(sat.tolist(), vehicles.tolist(),
                                                                             strict=True))]

    def take_ordinary(self, vehicles: np.ndarray, thrust: np.ndarray, torque_flu: np.ndarray, now: float) -> bool:
        """A batch of wrench commands (command j for vehicle vehicles[j]), if every one is taken without
        a word as far as the board tells (`_ordinary_wrenches`; the caller checks the rest first:
        target, lockstep stamp, emergency, mode): each vehicle holds its command's rotor speeds, in
        order, commanded at `now` (what `command_wrench` does with it), and True; else nothing changes,
        and False."""
        b = self.board
        return bool(_take_ordinary(np.ascontiguousarray(thrust, dtype=np.float64),
                                   np.ascontiguousarray(torque_flu, dtype=np.float64), vehicles,
                                   self.plant.packed_params, b.f_max, b.armed, b.failsafe, self.plant.rotor_cmd,
                                   b.last_command_wall, float(now)))

    def after_step(self) -> None:
        """`Autopilot.after_step` of every vehicle."""
        p, b = self.plant, self.board
        aps = self.autopilots
        wind = np.ascontiguousarray(p.wind_now, dtype=np.float64)
        for i in _after_step_attention(p.state, p.rotor_cmd, wind, p.packed_params, b.last_good, b.airborne,
                                       b.failsafe, b.airborne_m, STATE_LIMIT, b.sink_mps).tolist():
            aps[i].after_step()
