"""The plant as a system: N vehicles, their held commands, the wind, and simulated time.

Input: per vehicle a wrench command (thrust N, torque N.m body FLU), turned into rotor speeds by
the mixer and held until the next one. Output: the state rows of `dynamics`, the ground truth, and
what the vehicles' sensors measure of the state (`measured`).
The very same object runs in-process (a ground side's simulation) and behind MAVLink (`sitl_plant.wire.server`).
"""

from __future__ import annotations

import numpy as np

from sitl_plant.physics.dynamics import (
    EUL,
    N_STATE,
    POS,
    ROT,
    VEL,
    frame_outputs,
    resting_fleet,
    step_fleet,
    step_fleet_stages,
    step_fleet_winds,
    true_outputs,
)
from sitl_plant.physics.params import InitialState, VehicleParams, pack_params
from sitl_plant.physics.rotors import mix, mix_fleet, saturated_bits, wrench, wrench_fleet
from sitl_plant.physics.sensors import Sensors
from sitl_plant.physics.wind import NoWind, PureWind, WindSource

# Columns of `Plant.truth()`.
T_ACCEL, T_EULER_ACCEL, T_FORCE_AERO, T_TORQUE_AERO, T_THRUST = 0, 3, 6, 9, 12


class Plant:
    """N quadrotors integrated together with fixed-step RK4 (default 1 kHz)."""

    def __init__(self, params: list[VehicleParams], initial: list[InitialState] | None = None,
                 wind: WindSource | None = None, physics_dt_s: float = 0.001) -> None:
        if not params:
            raise ValueError("a plant needs at least one vehicle")
        if not physics_dt_s > 0.0:
            raise ValueError(f"physics_dt_s must be > 0, got {physics_dt_s}")
        self.params = list(params)
        self.initial = list(initial) if initial is not None else [InitialState() for _ in params]
        if len(self.initial) != len(self.params):
            raise ValueError("one initial state per vehicle")
        self._wind: WindSource = wind if wind is not None else NoWind()
        self._pure = isinstance(self._wind, PureWind)
        self.physics_dt_s = physics_dt_s
        self._P = pack_params(self.params)
        self._sensors: Sensors | None = None
        self.reset()

    @property
    def n(self) -> int:
        return len(self.params)

    @property
    def packed_params(self) -> np.ndarray:
        """(N, P) parameter rows the compiled kernels read (`params.pack_params`); do not write."""
        return self._P

    @property
    def t_s(self) -> float:
        """Simulated time, an exact multiple of the physics step."""
        return self.steps * self.physics_dt_s

    @property
    def wind(self) -> WindSource:
        return self._wind

    @wind.setter
    def wind(self, source: WindSource) -> None:
        self._wind = source
        self._pure = isinstance(source, PureWind)
        self._wind_end_step = -1  # the next step samples its start from the new source

    @property
    def wind_of_time_alone(self) -> bool:
        """The wind is a `wind.PureWind`: `stage_winds` gives it for any stretch of steps."""
        return self._pure

    @property
    def sensors(self) -> Sensors | None:
        """What the vehicles' sensors make of the state (`measured`); None: the state itself."""
        return self._sensors

    @sensors.setter
    def sensors(self, sensors: Sensors | None) -> None:
        self._sensors = sensors if sensors is not None and sensors.active else None
        self._measured_step = -1

    def measured(self) -> np.ndarray:
        """(N, 12): the state's first 12 columns as the vehicles' sensors measure them now, one sample
        per simulated instant however often it is asked for (the state itself without sensors)."""
        if self._sensors is None:
            return self.state[:, :12]
        if self._measured_step != self.steps:
            self._measured = self._sensors.measure(self.t_s, self.state[:, :12])
            self._measured_step = self.steps
        return self._measured

    def reset(self) -> None:
        """Back to the initial states, rotors stopped, time zero (the sensors' draws from their start)."""
        if self._sensors is not None:
            self._sensors.reset()
        self._measured_step = -1
        self.steps = 0
        self.state = np.zeros((self.n, N_STATE))
        for i, init in enumerate(self.initial):
            self.state[i, POS:POS + 3] = init.pos_enu_m
            self.state[i, VEL:VEL + 3] = init.vel_enu_mps
            self.state[i, EUL + 2] = init.yaw_rad
        self.rotor_cmd = np.zeros((self.n, 4))
        self.wind_now = self.wind.wind_enu(0.0, self.state[:, POS:POS + 3])
        self._wind_end_step = -1
        """The step whose start `_wind_end` is the wind of (the last step's end), -1 for none."""
        self._wind_end = self.wind_now

    def set_params(self, i: int, params: VehicleParams) -> None:
        self.params[i] = params
        self._P[i] = pack_params([params])[0]

    def place(self, i: int, init: InitialState) -> None:
        """Set vehicle i's initial state and put it there, at rest."""
        self.initial[i] = init
        self.state[i] = 0.0
        self.state[i, POS:POS + 3] = init.pos_enu_m
        self.state[i, VEL:VEL + 3] = init.vel_enu_mps
        self.state[i, EUL + 2] = init.yaw_rad
        self.rotor_cmd[i] = 0.0

    def set_command(self, i: int, thrust_n: float, torque_flu: np.ndarray) -> None:
        """Hold a wrench command for vehicle i; rotors saturate at [0, w_max] (see `applied`)."""
        self.rotor_cmd[i] = mix(float(thrust_n), np.asarray(torque_flu, dtype=np.float64), self._P[i])

    def set_commands(self, wrenches: np.ndarray) -> None:
        """Hold a wrench per vehicle at once: rows of (thrust N, torque N.m FLU)."""
        mix_fleet(np.ascontiguousarray(wrenches, dtype=np.float64), self._P, self.rotor_cmd)

    def stop_rotors(self, i: int) -> None:
        self.rotor_cmd[i] = 0.0

    def applied(self, i: int) -> tuple[float, np.ndarray]:
        """The wrench the held rotor command really produces (after saturation)."""
        return wrench(self.rotor_cmd[i], self._P[i])

    def applied_fleet(self) -> np.ndarray:
        """`applied` for every vehicle: rows of (thrust, torque FLU)."""
        return wrench_fleet(self.rotor_cmd, self._P)

    def saturated_rotors(self, i: int) -> int:
        """Bitmask of rotors at 0 or w_max in the held command, bit k = rotor k+1."""
        return int(saturated_bits(self.rotor_cmd[i], self._P[i]))

    def resting(self) -> np.ndarray:
        """Per vehicle: resting on the ground under the held command and the last step's wind."""
        return resting_fleet(self.state, self.rotor_cmd, self._wind_c(), self._P)

    def frame_outputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`truth()`, `applied_fleet()`, the saturated-rotor masks and `resting()`, in one compiled call."""
        return frame_outputs(self.state, self.rotor_cmd, self._wind_c(), self._P)

    def _wind_c(self) -> np.ndarray:
        return np.ascontiguousarray(self.wind_now, dtype=np.float64)

    def step(self, n_steps: int = 1) -> None:
        """Advance n_steps physics steps. The wind is sampled at each RK4 stage's time (the step's start,
        middle and end), so that a wind that varies in time is integrated to the method's order; at the
        vehicles' positions at the step's start (no wind model here varies in space within a step)."""
        if isinstance(self.wind, NoWind) and n_steps > 1:
            # Still air is the same at every step: one call (the steps inside are the same RK4 steps).
            self.wind_now = np.zeros((self.n, 3))
            step_fleet(self.state, self.rotor_cmd, self.wind_now, self._P, self.physics_dt_s, n_steps)
            self.steps += n_steps
            return
        h = self.physics_dt_s
        winds = self.stage_winds(n_steps)
        if winds is not None:
            # A wind of time alone: every stage's wind in one call, then the steps in one (same bits).
            step_fleet_winds(self.state, self.rotor_cmd, winds, self._P, h)
            self.stepped(n_steps, winds)
            return
        for _ in range(n_steps):
            pos = self.state[:, POS:POS + 3]
            t = self.t_s
            # The wind at this step's start is the last step's end, already sampled at the same time.
            w0 = self._wind_end if self._wind_end_step == self.steps else self._wind_at(t, pos)
            w_mid = self._wind_at(t + 0.5 * h, pos)
            w1 = self._wind_at((self.steps + 1) * h, pos)
            step_fleet_stages(self.state, self.rotor_cmd, w0, w_mid, w1, self._P, h)
            self.wind_now = w0
            self._wind_end, self._wind_end_step = w1, self.steps + 1
            self.steps += 1

    def stage_winds(self, n_steps: int) -> np.ndarray | None:
        """For a wind of time alone (`wind.PureWind`): the wind at every RK4 stage of the next n_steps
        steps, (2 n_steps + 1, N, 3) as `dynamics.step_fleet_winds` takes it, so that the steps may run
        in one compiled call, here or in a caller's compiled loop (which then says so: `stepped`).
        None for any other wind (or no step)."""
        if not self._pure or n_steps < 1:
            return None
        h = self.physics_dt_s
        ends = np.arange(self.steps, self.steps + n_steps + 1) * h
        times = np.empty(2 * n_steps + 1)
        times[0::2] = ends
        times[1::2] = ends[:-1] + 0.5 * h
        return self.wind.winds_at(times)

    def stepped(self, n_steps: int, winds: np.ndarray) -> None:
        """n_steps steps were flown on `stage_winds(n_steps)`: the clock and the wind they leave."""
        self.wind_now = winds[2 * n_steps - 2]
        self._wind_end, self._wind_end_step = winds[2 * n_steps], self.steps + n_steps
        self.steps += n_steps

    def _wind_at(self, t_s: float, pos_enu: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(self.wind.wind_enu(t_s, pos_enu), dtype=np.float64)

    def truth(self) -> np.ndarray:
        """(N, 16): true accel ENU, Euler accel, aero force ENU, aero torque FLU, thrust (T_* columns),
        for the current state under the held command and the wind of the last step."""
        return true_outputs(self.state, self.rotor_cmd, self.wind_now, self._P)

    def rotor_speeds(self, i: int) -> np.ndarray:
        return self.state[i, ROT:ROT + 4].copy()
