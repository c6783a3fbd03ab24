"""One vehicle's autopilot: arming, command checks, failsafe, the held command (parameters: `param_access`).

States (`VehicleStatus`, reported as HEARTBEAT system_status):
  STANDBY   disarmed, rotors stopped, wrench commands refused.
  ACTIVE    armed, flying the held wrench (THRUST_TORQUE_TARGET) or attitude setpoint (SET_ATTITUDE_TARGET).
  CRITICAL  failsafe (real time only): no valid command for command_timeout_s; the attitude controller
            levels the vehicle and descends at ~0.5 m/s, then it lands and disarms. Commands stay
            refused until the ground re-arms or sends MAV_CMD_SKEIN_FAILSAFE_CLEAR.
  EMERGENCY non-finite state or a crash (touchdown faster than crash_speed_mps): rotors stopped,
            disarmed, arming refused until MAV_CMD_SKEIN_SIM_RESET.
"""

from __future__ import annotations

import math

import numpy as np

from mavlink_dialect.frames import GeoOrigin, rotation_body_to_world
from sitl_plant.autopilot.attitude import (
    AttitudeGains,
    AttitudeSetpoint,
    attitude_torque,
    gain_rows,
    setpoint_wrench,
)
from sitl_plant.autopilot.board import Board, boarded, mirrored
from sitl_plant.autopilot.modes import FlightMode
from sitl_plant.autopilot.navigator import Navigator, NavParams
from sitl_plant.autopilot.param_access import ParamAccess
from sitl_plant.autopilot.position import PositionGains, PositionState, PositionTarget, position_control
from sitl_plant.autopilot.status import (
    SEV_CRITICAL,
    SEV_EMERGENCY,
    SEV_INFO,
    SEV_NOTICE,
    STATE_LIMIT,
    CommandResult,
    ControlSource,
    Environment,
    VehicleStatus,
)
from sitl_plant.config import DEFAULT_ORIGIN, VehicleConfig
from sitl_plant.physics.dynamics import EUL, OMG, POS, VEL, resting
from sitl_plant.physics.params import pack_params
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.rotors import allocate, rotor_thrusts
from sitl_plant.physics.sensors import SensorParams
from sitl_plant.physics.wind import WindParams


class Autopilot(ParamAccess):
    """Onboard logic of vehicle `index` of `plant`. Call `control` before and `after_step` after every
    control period's physics (or `Fleet.control` / `Fleet.after_step` for all vehicles at once);
    everything else is driven by messages. `board` is the fleet's (default: one of its own)."""

    armed = mirrored("armed")
    failsafe = mirrored("failsafe")
    airborne = mirrored("airborne")
    last_command_wall = boarded("last_command_wall")

    def __init__(self, plant: Plant, index: int, cfg: VehicleConfig, env: Environment,
                 control_period_s: float, gains: AttitudeGains | None = None, board: Board | None = None,
                 origin: GeoOrigin = DEFAULT_ORIGIN) -> None:
        self.plant, self.i, self.env = plant, index, env
        self.board = board if board is not None else Board(plant.n)
        self.gains = gains or AttitudeGains()
        self._gain_rows = gain_rows(self.gains)
        self.board.airborne_m[index] = self.gains.airborne_m
        self.control_period_s = control_period_s
        self.wind: WindParams = cfg.wind
        self.sensors = SensorParams()
        """What its sensors add to the state it reports (SIM_SNS_*; none by default)."""
        self.command_timeout_s = cfg.command_timeout_s
        """FS_TIMEOUT (s)."""
        self.nav = Navigator(origin, NavParams(hover_thrust_norm=round(cfg.params.hover_thrust_n
                                                                         / cfg.params.thrust_max_n, 3)))
        self.pos_gains = PositionGains()
        self.max_tilt_rad = math.radians(35.0)
        """STABILIZED: the tilt of a full stick (PX4's MPC_MAN_TILT_MAX)."""
        self.pos_state = PositionState()
        self.news = False
        """Something for the link beyond events: an arming change, mission progress (`flush_events`)."""
        self.arming_changed = False
        """Set on every arming change (the link sends a HEARTBEAT at once and clears it)."""
        self.last_setpoint_wall = -math.inf
        """When the last standard offboard setpoint arrived (OFFBOARD may be entered within COM_OF_LOSS_T)."""
        self.events: list[tuple[int, str]] = []
        """(severity, text) worth a human's eye, drained by the link as STATUSTEXT."""
        self.sync_params()
        self.reset()

    def sync_params(self) -> None:
        self.p_row = pack_params([self.params])[0]
        self._f_max = self.params.rotor_thrust_max_n
        self.board.f_max[self.i] = self._f_max
        self.params_gen = getattr(self, "params_gen", 0) + 1
        """Counts parameter changes: a `Fleet.premix` result is only used with the parameters it saw."""

    def reset(self) -> None:
        """Disarmed, no failsafe or emergency; the plant row itself is reset by the caller."""
        self.armed = self.failsafe = self.emergency = False
        self.nav.mode = FlightMode.LOITER
        self.nav.hold = self.nav.offboard = None
        self.source = ControlSource.WRENCH
        self.setpoint: AttitudeSetpoint | None = None
        self.last_command_wall = -math.inf
        self._hold_yaw = 0.0
        self._ground_s = 0.0
        self.plant.stop_rotors(self.i)
        self._last_good = self.plant.state[self.i]
        self.airborne = self._last_good[POS + 2] > self.gains.airborne_m
        self.board.sink_mps[self.i] = 0.0
        self.set_home()

    def set_home(self) -> None:
        """Home is where the vehicle is: from the start (a 3D fix at once, as PX4 sets it at its first
        fix), again at every arming and when the initial state moves while disarmed."""
        x = self.plant.state[self.i]
        self.nav.home_enu_m = (float(x[POS]), float(x[POS + 1]), float(x[POS + 2]))

    @property
    def source(self) -> ControlSource:
        return self._source

    @source.setter
    def source(self, value: ControlSource) -> None:
        self._source = value
        self.update_board()

    @property
    def mode(self) -> FlightMode:
        return self.nav.mode

    def update_board(self) -> None:
        """The board's onboard flag and timeout in force, after a mode or source change."""
        offboard = self.nav.mode is FlightMode.OFFBOARD
        wrench = offboard and self._source is ControlSource.WRENCH
        self.board.attitude[self.i] = not wrench
        self.board.command_timeout_s[self.i] = (self.command_timeout_s if wrench else
                                                self.nav.p.offboard_loss_s if offboard else math.inf)

    @property
    def _last_good(self) -> np.ndarray:
        """This vehicle's row of the board (a view); assigning copies into it."""
        return self.board.last_good[self.i]

    @_last_good.setter
    def _last_good(self, value: np.ndarray) -> None:
        self.board.last_good[self.i] = value

    @property
    def status(self) -> VehicleStatus:
        if self.emergency:
            return VehicleStatus.EMERGENCY
        if self.failsafe:
            return VehicleStatus.CRITICAL
        return VehicleStatus.ACTIVE if self.armed else VehicleStatus.STANDBY

    def on_ground(self) -> bool:
        p = self.plant
        return bool(resting(p.state[self.i], p.rotor_cmd[self.i], p.wind_now[self.i], self.p_row))

    # --- commands -------------------------------------------------------------------------------

    def arm(self, now: float) -> str | None:
        """Arm (or, armed, leave failsafe). Returns the reason when refused."""
        if self.emergency:
            return "EMERGENCY: send SKEIN_SIM_RESET first"
        if self.failsafe:
            self.failsafe = False
            self.events.append((SEV_NOTICE, "failsafe cleared by arming"))
        if not self.armed:
            self.armed = True
            self.arming_changed = True
            self.source = ControlSource.WRENCH
            self.plant.stop_rotors(self.i)
            x = self.plant.state[self.i]
            self.set_home()
            self.nav.hold = None
            self.nav.armed()
            self.pos_state.reset(float(x[EUL + 2]))
            self.events.append((SEV_INFO, "armed"))
        self.last_command_wall = now  # the command timeout starts at arming
        return None

    def disarm(self, why: str = "") -> None:
        was = self.armed
        self.armed = self.failsafe = False
        self.arming_changed |= was
        self.news |= was
        self.setpoint = None
        self.plant.stop_rotors(self.i)
        if was:
            self.events.append((SEV_INFO, f"disarmed{': ' + why if why else ''}"))

    def clear_failsafe(self, now: float) -> str | None:
        if self.emergency:
            return "EMERGENCY: send SKEIN_SIM_RESET first"
        if self.failsafe:
            self.failsafe = False
            self.last_command_wall = now
            self.events.append((SEV_NOTICE, "failsafe cleared"))
        return None

    def _refusal(self) -> str | None:
        if self.emergency:
            return "EMERGENCY"
        if not self.armed:
            return "disarmed"
        if self.failsafe:
            return "failsafe: re-arm or FAILSAFE_CLEAR"
        return None

    def command_wrench(self, thrust_n: float, torque_flu: np.ndarray, now: float,
                       premixed: tuple[bool, np.ndarray, int] | None = None) -> tuple[CommandResult, str]:
        """THRUST_TORQUE_TARGET: hold this wrench; the mixer clamps what the rotors cannot do.
        `premixed`: (saturated, rotor speeds, params_gen) from `Fleet.premix` for this wrench, used
        when the parameters have not changed since (the same numbers, computed for a batch)."""
        # Scalar Python checks: this runs once per lockstep step, where numpy's per-call cost shows.
        if not all(map(math.isfinite, (thrust_n, *torque_flu.tolist()))):
            return CommandResult.BAD_VALUE, "non-finite thrust or torque"
        if thrust_n < 0.0:
            return CommandResult.BAD_VALUE, f"negative thrust {thrust_n:.3g} N"
        why = self._refusal()
        if why:
            return CommandResult.REFUSED, why
        if premixed is not None and premixed[2] == self.params_gen:
            saturated = premixed[0]
            self.plant.rotor_cmd[self.i] = premixed[1]
        else:
            f = rotor_thrusts(thrust_n, torque_flu, self.p_row).tolist()
            tol = 1e-9 * self._f_max
            saturated = min(f) < -tol or max(f) > self._f_max + tol
            self.plant.set_command(self.i, thrust_n, torque_flu)
        if self._source is not ControlSource.WRENCH or self.nav.mode is not FlightMode.OFFBOARD:
            self.nav.mode = FlightMode.OFFBOARD  # Skein's own rule: its wrench takes the vehicle offboard
            self.source = ControlSource.WRENCH
        self.last_command_wall = now
        return (CommandResult.SATURATED, "wrench beyond rotor limits") if saturated else (CommandResult.ACCEPTED, "")

    def command_attitude(self, sp: AttitudeSetpoint, now: float) -> tuple[CommandResult, str]:
        """SET_ATTITUDE_TARGET: fly it with the onboard controller, from the next control period."""
        vals = [*(sp.euler_enu or ()), *sp.rates_flu, sp.thrust_n]
        if not all(math.isfinite(v) for v in vals):
            return CommandResult.BAD_VALUE, "non-finite attitude target"
        if not 0.0 <= sp.thrust_n <= self.params.thrust_max_n * (1 + 1e-6):
            return CommandResult.BAD_VALUE, "thrust outside 0..1"
        if self.emergency or self.failsafe:
            return CommandResult.REFUSED, self._refusal() or ""
        self.setpoint = sp
        self.last_setpoint_wall = now
        if self.nav.mode is FlightMode.OFFBOARD:  # PX4's rule: streamed always, flown only offboard
            self.source = ControlSource.ATTITUDE
            self.last_command_wall = now
        return CommandResult.ACCEPTED, ""

    def command_position(self, target: PositionTarget, now: float) -> tuple[CommandResult, str]:
        """SET_POSITION_TARGET_*: fly it in OFFBOARD (streamed before, it allows entering OFFBOARD)."""
        vals = [*target.pos_enu_m, *target.vel_enu_mps, *target.acc_enu_mps2]
        if all(math.isnan(v) for v in vals) and target.yaw_enu_rad is None and target.yaw_rate_radps is None:
            return CommandResult.BAD_VALUE, "every field ignored"
        if any(math.isinf(v) for v in vals):
            return CommandResult.BAD_VALUE, "infinite position target"
        if self.emergency or self.failsafe:
            return CommandResult.REFUSED, self._refusal() or ""
        self.nav.offboard = target
        self.last_setpoint_wall = now
        if self.nav.mode is FlightMode.OFFBOARD:
            self.source = ControlSource.POSITION
            self.last_command_wall = now
        return CommandResult.ACCEPTED, ""

    def set_mode(self, mode: FlightMode, now: float) -> str | None:
        """Switch flight mode; returns why when denied (the mode then stays)."""
        if self.emergency:
            return "EMERGENCY"
        x = self.plant.state[self.i]
        if mode is FlightMode.OFFBOARD:
            if now - self.last_setpoint_wall > self.nav.p.offboard_loss_s:
                return "no offboard setpoints streaming"
            self.nav.enter(mode, x)
            self.source = ControlSource.ATTITUDE if self.nav.offboard is None else ControlSource.POSITION
            self.last_command_wall = now
        elif mode is FlightMode.MISSION and not self.nav.mission:
            return "no mission"
        elif mode is FlightMode.RTL and self.nav.home_enu_m is None:
            return "no home: arm first"
        elif mode is FlightMode.STABILIZED and self.nav.sticks is None:
            return "no manual control (MANUAL_CONTROL)"
        else:
            self.nav.enter(mode, x)
            self.update_board()
            self._hold_yaw = float(x[EUL + 2])
        if self.failsafe:
            self.failsafe = False
            self.events.append((SEV_NOTICE, "failsafe ended by a mode change"))
        self.events.append((SEV_INFO, f"mode {mode.value}"))
        return None

    # --- the control period ---------------------------------------------------------------------

    def control(self, now: float, realtime: bool) -> None:
        """Before the physics of one control period: timeout check, onboard controllers."""
        if not self.armed:
            return
        x = self.plant.state[self.i]
        if realtime and not self.failsafe and now - self.last_command_wall > self.board.command_timeout_s[self.i]:
            if self._source is not ControlSource.WRENCH:  # offboard setpoints lost: hold here (PX4)
                self.nav.enter(FlightMode.LOITER, x)
                self.update_board()
                self.events.append((SEV_CRITICAL, "offboard setpoints lost: LOITER"))
                return
            self.failsafe = True
            self._hold_yaw = float(x[EUL + 2])
            self._ground_s = 0.0
            self.events.append((SEV_CRITICAL, f"failsafe: no command for {self.command_timeout_s:g} s, "
                                              "landing"))
        if self.failsafe:
            p, g = self.params, self.gains
            tilt = max(math.cos(x[EUL]) * math.cos(x[EUL + 1]), 0.5)
            thrust = p.mass_kg * (p.gravity_mps2 + g.k_vz * (-g.descent_mps - x[VEL + 2])) / tilt
            thrust = min(max(thrust, 0.05 * p.thrust_max_n), 0.9 * p.thrust_max_n)
            r_des = rotation_body_to_world(0.0, 0.0, self._hold_yaw)
            self._fly(thrust, attitude_torque(x, r_des, np.zeros(3), p, g))
        elif self.nav.mode is FlightMode.STABILIZED:
            self._stabilized(x)
        elif self.nav.mode is FlightMode.OFFBOARD and self._source is ControlSource.ATTITUDE:
            if self.setpoint is not None:  # through the compiled law the in-process model flies too
                self.plant.set_command(self.i, *setpoint_wrench(x, self.setpoint, self.p_row, self._gain_rows))
        elif self.nav.mode is not FlightMode.OFFBOARD or self._source is not ControlSource.WRENCH:
            self._navigate(x)

    def _stabilized(self, x: np.ndarray) -> None:
        """STABILIZED: sticks as tilt (x, y), yaw rate (r) and normalised thrust (z) (modes.py); none:
        centred. On the ground with the thrust stick low the rotors stop (COM_DISARM_PRFLT applies)."""
        s = self.nav.sticks
        hover = self.nav.p.hover_thrust_norm
        sx, sy, sz, sr = (s.x, s.y, s.z, s.r) if s is not None else (0.0, 0.0, hover, 0.0)
        if not self.airborne and sz < 0.5 * hover:
            self.nav.target(x, True, self.control_period_s)  # the ground timer only
            if self.nav.disarm_request:
                self.nav.disarm_request = None
                self.disarm("no takeoff")
            self.plant.stop_rotors(self.i)
            return
        p = self.params
        rate = sr * self.gains.max_rate[2]
        self._hold_yaw = math.remainder(self._hold_yaw - rate * self.control_period_s, math.tau)
        r_des = rotation_body_to_world(sy * self.max_tilt_rad, sx * self.max_tilt_rad, self._hold_yaw)
        thrust = min(sz / hover * p.hover_thrust_n, p.thrust_max_n)
        self._fly(thrust, attitude_torque(x, r_des, np.array([0.0, 0.0, -rate]), p, self.gains))

    def _navigate(self, x: np.ndarray) -> None:
        """The modes that fly a position target: the navigator's target through the cascade."""
        dt = self.control_period_s
        nav = self.nav
        t = nav.target(x, not self.airborne, dt)
        if nav.reached or nav.current_changed:
            self.news = True
        if self.nav.disarm_request:
            why, self.nav.disarm_request = self.nav.disarm_request, None
            self.disarm(why)
            return
        if t is None:
            self.plant.stop_rotors(self.i)
            self.pos_state.reset(float(x[EUL + 2]))
            return
        out = position_control(x, t, self.params, self.pos_gains, self.pos_state, dt)
        self._fly(out.thrust_n, attitude_torque(x, out.r_des, np.array([0.0, 0.0, out.yaw_rate_ff_radps]),
                                                self.params, self.gains))

    def _fly(self, thrust_n: float, torque_flu: np.ndarray) -> None:
        # Prioritised allocation (SPEC 5a): keep thrust, then roll/pitch, then yaw, inside rotor limits.
        t, tau, _ = allocate(float(thrust_n), np.ascontiguousarray(torque_flu), self.p_row)
        self.plant.set_command(self.i, t, tau)

    def after_step(self) -> None:
        """After the physics of one control period: state sanity, touchdown, failsafe landing."""
        x = self.plant.state[self.i]
        biggest = np.abs(x).max()
        if not biggest <= STATE_LIMIT:  # NaN fails the comparison too
            # Should not happen; never let NaN reach the wire or the next step. A numerically diverging
            # state (e.g. absurd parameters) goes the same way before it leaves float32's range. Back to
            # the last good state, at rest, rotors stopped.
            x[:] = self._last_good
            x[VEL:VEL + 3] = 0.0
            x[OMG:OMG + 3] = 0.0
            self._emergency("non-finite plant state" if not np.isfinite(biggest) else "plant state diverged")
            return
        g = self.gains
        grounded = x[POS + 2] <= 1e-9 and self.on_ground()
        if self.airborne and grounded:
            self.airborne = False
            last = self._last_good
            # The last good state, unless the period that touched down already settled it at rest.
            impact = -float(last[VEL + 2]) if last[POS + 2] > 1e-9 else float(self.board.sink_mps[self.i])
            if impact > g.crash_speed_mps:
                self._emergency(f"crashed at {impact:.1f} m/s")
                return
            self.events.append((SEV_INFO, f"landed at {impact:.1f} m/s"))
        elif not self.airborne and x[POS + 2] > g.airborne_m:
            self.airborne = True
        if self.failsafe:
            self._ground_s = self._ground_s + self.control_period_s if grounded else 0.0
            if self._ground_s >= g.landed_s - 1e-9:
                self.events.append((SEV_NOTICE, "failsafe landing complete"))
                self.disarm("failsafe")
        if x[POS + 2] > 1e-9:
            self.board.sink_mps[self.i] = -float(x[VEL + 2])
        self._last_good = x

    def _emergency(self, why: str) -> None:
        self.emergency = True
        self.arming_changed |= self.armed
        self.news = True
        self.armed = self.failsafe = False
        self.plant.stop_rotors(self.i)
        self.events.append((SEV_EMERGENCY, f"EMERGENCY: {why}; rotors stopped"))
