"""What each flight mode flies: the position target of every control period, from the mode, the
home, the go-to point, the offboard setpoint or the mission (`modes` names the modes).

Pure logic over the state row: `Navigator.target` is called once per control period (simulated
time, so lockstep runs stay deterministic) and returns a `PositionTarget`, or None for rotors
stopped (armed on the ground with nothing asking for a climb). Disarm requests (landed) and mission
progress are left in `disarm_request`, `reached` and `current_changed` for the autopilot and the link.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavlink_dialect.frames import GeoOrigin
from sitl_plant.autopilot.mission import (
    DO_CHANGE_SPEED,
    NAV_LAND,
    NAV_RETURN_TO_LAUNCH,
    NAV_TAKEOFF,
    MissionItem,
    item_pos_enu_m,
)
from sitl_plant.autopilot.modes import FlightMode
from sitl_plant.autopilot.position import PositionTarget
from sitl_plant.physics.dynamics import EUL, POS, VEL


@dataclass(frozen=True)
class NavParams:
    """The navigation parameters (PX4's names on the wire: MIS_TAKEOFF_ALT, MPC_TKO_SPEED, ...)."""

    takeoff_alt_m: float = 2.5
    takeoff_speed_mps: float = 1.5
    land_speed_mps: float = 0.7
    rtl_return_alt_m: float = 10.0
    cruise_speed_mps: float = 5.0
    acceptance_radius_m: float = 0.3
    disarm_land_s: float = 2.0
    disarm_preflight_s: float = 10.0
    offboard_loss_s: float = 1.0
    hover_thrust_norm: float = 0.5
    """MPC_THR_HOVER: the normalised thrust (SET_ATTITUDE_TARGET, MANUAL_CONTROL) that hovers."""


@dataclass(frozen=True)
class Sticks:
    """MANUAL_CONTROL, normalised: pitch (x, forward +), roll (y, right +), thrust 0..1 (z), yaw rate (r)."""

    x: float
    y: float
    z: float
    r: float


class Navigator:
    """The mode logic of one vehicle."""

    def __init__(self, origin: GeoOrigin, params: NavParams | None = None) -> None:
        self.origin = origin
        self.p = params or NavParams()
        self.mode = FlightMode.LOITER
        self.home_enu_m: tuple[float, float, float] | None = None
        self.hold: PositionTarget | None = None
        self.offboard: PositionTarget | None = None
        self.sticks: Sticks | None = None
        self.mission: list[MissionItem] = []
        self.current = 0
        self.current_changed = False
        self.reached: list[int] = []
        self.disarm_request: str | None = None
        self._speed: float | None = None
        self._phase = 0
        self._timer_s = 0.0
        self._ground_s = 0.0
        self._origin_xy: tuple[float, float] = (0.0, 0.0)
        self._rtl_alt = 0.0
        self.takeoff_z_m: float | None = None
        """A takeoff altitude given with the command (local ENU height, m); None: MIS_TAKEOFF_ALT."""

    # --- mode changes ------------------------------------------------------------------------------

    def enter(self, mode: FlightMode, x: np.ndarray) -> None:
        """Switch to `mode` from state x (the plant's row)."""
        self.mode = mode
        self._phase, self._timer_s = 0, 0.0
        pos = x[POS:POS + 3]
        self._origin_xy = (float(pos[0]), float(pos[1]))
        if mode in (FlightMode.LOITER, FlightMode.POSCTL):
            self.hold = PositionTarget(pos_enu_m=(float(pos[0]), float(pos[1]), float(pos[2])),
                                       yaw_enu_rad=float(x[EUL + 2]))
        elif mode is FlightMode.STABILIZED:
            self.hold = None  # the sticks fly it (`Autopilot`); nothing held
        if mode is FlightMode.MISSION:
            self._speed = None
            self.current_changed = True

    def goto(self, pos_enu_m: tuple[float, float, float], yaw_enu_rad: float | None, x: np.ndarray) -> None:
        """Reposition: fly to the point and hold it (LOITER)."""
        here = x[POS:POS + 3]
        pos = tuple(float(v) if math.isfinite(v) else float(here[k]) for k, v in enumerate(pos_enu_m))
        self.enter(FlightMode.LOITER, x)
        self.hold = PositionTarget(pos_enu_m=pos, yaw_enu_rad=yaw_enu_rad if yaw_enu_rad is not None
                                   else float(x[EUL + 2]))  # type: ignore[arg-type]

    def armed(self) -> None:
        """Just armed: the ground timers start again."""
        self._ground_s = 0.0
        self.disarm_request = None

    def set_current(self, seq: int) -> None:
        self.current, self._phase, self._timer_s = seq, 0, 0.0
        self.current_changed = True

    # --- the control period -------------------------------------------------------------------------

    def target(self, x: np.ndarray, grounded: bool, dt_s: float) -> PositionTarget | None:
        """The position target of this control period (None: rotors stopped)."""
        m = self.mode
        if m is FlightMode.TAKEOFF:
            t = self._takeoff(x)
        elif m is FlightMode.LAND:
            t = self._land(x, grounded, dt_s)
        elif m is FlightMode.RTL:
            t = self._rtl(x, grounded, dt_s)
        elif m is FlightMode.MISSION:
            t = self._mission(x, grounded, dt_s)
        elif m is FlightMode.OFFBOARD:
            t = self.offboard
        elif m is FlightMode.POSCTL:
            t = self._posctl(x)
        else:
            t = self.hold
        if t is None:
            t = self.hold
        if grounded and (t is None or not _wants_climb(t, x)):
            self._ground_s += dt_s
            limit = self.p.disarm_land_s if m in (FlightMode.LAND, FlightMode.RTL, FlightMode.MISSION) \
                else self.p.disarm_preflight_s
            if self._ground_s >= limit - 1e-9 and (m is not FlightMode.MISSION or self._mission_done()):
                self.disarm_request = "landed" if limit == self.p.disarm_land_s else "no takeoff"
            return None
        self._ground_s = 0.0
        return t

    def _takeoff(self, x: np.ndarray) -> PositionTarget:
        ground = self.home_enu_m[2] if self.home_enu_m is not None else 0.0
        alt = ground + self.p.takeoff_alt_m if self.takeoff_z_m is None else self.takeoff_z_m
        if abs(x[POS + 2] - alt) < 0.05 and abs(x[VEL + 2]) < 0.2:
            self.enter(FlightMode.LOITER, x)
            self.hold = PositionTarget(pos_enu_m=(*self._origin_xy, alt), yaw_enu_rad=float(x[EUL + 2]))
            return self.hold
        return PositionTarget(pos_enu_m=(*self._origin_xy, alt),
                              vel_enu_mps=(math.nan, math.nan, 0.0), speed_xy_mps=1.0,
                              speed_up_mps=self.p.takeoff_speed_mps, yaw_rate_radps=None, yaw_enu_rad=None)

    def _descend(self, xy: tuple[float, float], x: np.ndarray, grounded: bool) -> PositionTarget:
        return PositionTarget(pos_enu_m=(xy[0], xy[1], math.nan), vel_enu_mps=(math.nan, math.nan,
                                                                               -self.p.land_speed_mps))

    def _land(self, x: np.ndarray, grounded: bool, dt_s: float) -> PositionTarget:
        return self._descend(self._origin_xy, x, grounded)

    def _rtl(self, x: np.ndarray, grounded: bool, dt_s: float) -> PositionTarget:
        home = self.home_enu_m or (0.0, 0.0, 0.0)
        alt = max(float(x[POS + 2]) if self._phase == 0 else -math.inf, home[2] + self.p.rtl_return_alt_m)
        if self._phase == 0:  # climb
            self._rtl_alt = alt
            if x[POS + 2] >= alt - 0.3:
                self._phase = 1
            return PositionTarget(pos_enu_m=(*self._origin_xy, alt))
        if self._phase == 1:  # fly home
            t = PositionTarget(pos_enu_m=(home[0], home[1], self._rtl_alt), speed_xy_mps=self.p.cruise_speed_mps)
            if math.hypot(x[POS] - home[0], x[POS + 1] - home[1]) < self.p.acceptance_radius_m:
                self._phase = 2
            return t
        return self._descend((home[0], home[1]), x, grounded)

    def _posctl(self, x: np.ndarray) -> PositionTarget | None:
        s = self.sticks
        if s is None or (abs(s.x) < 0.05 and abs(s.y) < 0.05 and abs(s.z - 0.5) < 0.05 and abs(s.r) < 0.05):
            return self.hold
        yaw = float(x[EUL + 2])
        fwd, right = s.x * self.p.cruise_speed_mps, s.y * self.p.cruise_speed_mps
        ve = fwd * math.cos(yaw) + right * math.sin(yaw)
        vn = fwd * math.sin(yaw) - right * math.cos(yaw)
        self.hold = PositionTarget(pos_enu_m=(float(x[POS]), float(x[POS + 1]), float(x[POS + 2])),
                                   yaw_enu_rad=yaw)
        return PositionTarget(vel_enu_mps=(ve, vn, (s.z - 0.5) * 2.0 * 1.5), yaw_rate_radps=-s.r * 1.5)

    # --- the mission ----------------------------------------------------------------------------------

    def _mission_done(self) -> bool:
        return self.current >= len(self.mission)

    def _advance(self) -> None:
        self.set_current(self.current + 1)

    def _mission(self, x: np.ndarray, grounded: bool, dt_s: float) -> PositionTarget | None:
        for _ in range(len(self.mission) + 1):  # DO items take no time: the next one at once
            if self._mission_done():
                return self.hold
            item = self.mission[self.current]
            if item.command != DO_CHANGE_SPEED:
                break
            if item.param2 > 0 and math.isfinite(item.param2):
                self._speed = float(item.param2)
            elif item.param2 == -1:
                self._speed = None
            self._advance()
        home_alt = self.origin.alt_amsl_m + (self.home_enu_m[2] if self.home_enu_m else 0.0)
        speed = self._speed or self.p.cruise_speed_mps
        here = (float(x[POS]), float(x[POS + 1]), float(x[POS + 2]))
        if item.command == NAV_RETURN_TO_LAUNCH:  # flown as the RTL mode (as PX4 does)
            self.reached.append(item.seq)
            self._advance()
            self.enter(FlightMode.RTL, x)
            return self._rtl(x, grounded, dt_s)
        pos = item_pos_enu_m(item, self.origin, home_alt)
        goal = tuple(here[k] if not math.isfinite(pos[k]) else pos[k] for k in range(3))
        if item.command == NAV_TAKEOFF:
            goal = (self._origin_xy[0] if self._phase == 0 else goal[0], goal[1], goal[2])
            t = PositionTarget(pos_enu_m=(here[0], here[1], goal[2]) if math.isnan(pos[0]) else goal,
                               speed_xy_mps=speed, speed_up_mps=self.p.takeoff_speed_mps)
            if abs(here[2] - goal[2]) < max(self.p.acceptance_radius_m, 0.3):
                self._reach(t.pos_enu_m)  # type: ignore[arg-type]
            return t
        if item.command == NAV_LAND:
            if self._phase == 0:
                if math.hypot(here[0] - goal[0], here[1] - goal[1]) < self.p.acceptance_radius_m:
                    self._phase = 1
                return PositionTarget(pos_enu_m=(goal[0], goal[1], here[2] if self._phase == 0 else math.nan),
                                      speed_xy_mps=speed)
            if grounded:
                self._reach(here)
                return None
            return self._descend((goal[0], goal[1]), x, grounded)
        # NAV_WAYPOINT: param1 hold time (s), param2 acceptance radius (m).
        radius = item.param2 if item.param2 > 0 and math.isfinite(item.param2) else self.p.acceptance_radius_m
        t = PositionTarget(pos_enu_m=goal, speed_xy_mps=speed)  # type: ignore[arg-type]
        if self._phase == 0 and math.dist(here, goal) < radius:
            self._phase, self._timer_s = 1, 0.0
            self.reached.append(item.seq)
        if self._phase == 1:
            self._timer_s += dt_s
            hold = item.param1 if math.isfinite(item.param1) and item.param1 > 0 else 0.0
            if self._timer_s >= hold:
                self.hold = t
                self._advance()
        return t

    def _reach(self, pos: tuple[float, float, float]) -> None:
        self.reached.append(self.mission[self.current].seq)
        self.hold = PositionTarget(pos_enu_m=pos)
        self._advance()


def _wants_climb(t: PositionTarget, x: np.ndarray) -> bool:
    """A target that would lift the vehicle off the ground."""
    z = float(x[POS + 2])
    return (math.isfinite(t.pos_enu_m[2]) and t.pos_enu_m[2] > z + 0.2) or (
        math.isfinite(t.vel_enu_mps[2]) and t.vel_enu_mps[2] > 0.1) or (
        math.isfinite(t.acc_enu_mps2[2]) and t.acc_enu_mps2[2] > 0.5)

