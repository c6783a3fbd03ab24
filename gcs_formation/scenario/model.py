"""A scenario, typed: the vehicles (true and nominal parameters, initial state, wind, gains, offsets),
the leader's reference, rates, duration and the controller, with units in the names."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from gcs_formation.control.gains import Gains
from gcs_formation.control.registry import (
    DEFAULT_CONTROLLER,
    LAW_BACKSTEPPING,
    EsoGains,
    PidGains,
    UnknownControllerError,
    get_controller,
)
from gcs_formation.control.setpoints import COMMANDS, WRENCH
from gcs_formation.scenario.shapes import ShapeError, formation_offsets
from gcs_formation.scenario.trajectory import WaypointTrajectory
from sitl_plant.common.validate import Checks
from sitl_plant.physics.params import InitialState, VehicleParams
from sitl_plant.physics.sensors import SensorParams
from sitl_plant.physics.wind import WindParams

BUILTIN = ("paper", "paper-yaw", "paper-tuned", "swarm21")


class ScenarioError(ValueError):
    """A scenario file that cannot be flown, with the key at fault."""


CHECK = Checks(ScenarioError)
"""The project's validators, raising ScenarioError naming the key."""


def check_command(command: object, controller: str, key: str = "command") -> str:
    """The command level a scenario flies (`control.setpoints.COMMANDS`), checked against its controller:
    an attitude or rate command needs the yaw and rate references only the backstepping law writes."""
    if command not in COMMANDS:
        raise CHECK.fail(key, f"must be one of {', '.join(COMMANDS)}, got {command!r}")
    if command != WRENCH and get_controller(controller).law != LAW_BACKSTEPPING:
        raise CHECK.fail(key, f"{command!r} needs a backstepping controller (backstepping-hosm, backstepping, "
                              f"backstepping-eso), not {controller!r}")
    return str(command)


@dataclass(frozen=True)
class VehicleSpec:
    sysid: int
    role: str
    """"leader" or "follower"."""
    initial: InitialState
    true_params: VehicleParams
    nominal_params: VehicleParams
    wind: WindParams
    gains: Gains
    offsets: WaypointTrajectory | None
    """Followers: the desired distance L_d (leader frame) against time; None for the leader."""
    address: str | None = None
    """host:port of the vehicle's MAVLink endpoint, for `fly`."""
    sensors: SensorParams = field(default_factory=SensorParams)
    """What the station's measurements of this vehicle add to the truth (`physics.sensors`); off by default."""


@dataclass(frozen=True)
class Scenario:
    name: str
    vehicles: tuple[VehicleSpec, ...]
    trajectory: WaypointTrajectory
    yaw_ref_rad: float = 0.0
    frame: str = "full"
    duration_s: float = 20.0
    seed: int = 0
    physics_dt_s: float = 0.001
    control_period_s: float = 0.002
    metrics_from_s: float = 3.0
    feedforward: bool = False
    """Feed the leader's reference acceleration forward into every dV_d/dt (issue 8's tuned mode)."""
    assembly_s: float = 0.0
    """> 0: the followers are commanded from where they start to their L_d along a minimum-jerk
    blend of this duration (the formation assembles smoothly); 0: L_d from the start (the paper)."""
    source: str = ""
    """The TOML text the scenario came from (kept as log metadata)."""
    controller: str = DEFAULT_CONTROLLER
    """Which controller flies it (`control.registry.CONTROLLERS`); every path picks it up."""
    pid: PidGains = field(default_factory=PidGains)
    eso: EsoGains = field(default_factory=EsoGains)
    command: str = WRENCH
    """What the ground sends (`control.setpoints`): the wrench, or an attitude or rate target that the
    vehicle's own inner loop flies."""

    @property
    def leader_index(self) -> int:
        return next(i for i, v in enumerate(self.vehicles) if v.role == "leader")

    @property
    def steps_per_control(self) -> int:
        return round(self.control_period_s / self.physics_dt_s)

    def varied(self, mass_factor: float = 1.0, wind_factor: float = 1.0) -> Scenario:
        """Every vehicle's true mass and inertias times mass_factor (on top of its own variation), and
        its wind speed times wind_factor: a corner of a robustness spread. The controller's nominal
        parameters stay as they are."""
        vs = tuple(replace(v, true_params=v.true_params.varied(mass_factor, mass_factor),
                           wind=replace(v.wind, speed_mps=v.wind.speed_mps * wind_factor)) for v in self.vehicles)
        return replace(self, vehicles=vs)

    def with_frame(self, frame: str) -> Scenario:
        if frame not in ("full", "yaw"):
            raise ScenarioError(f"frame: must be 'full' or 'yaw', got {frame!r}")
        return replace(self, frame=frame)

    def with_followers(self, n: int, shape: str = "grid", spacing_m: float = 1.0) -> Scenario:
        """The same scenario with its followers replaced by `n` generated ones in `shape` (shapes.py),
        `spacing_m` apart. Each is a copy of the scenario's first follower (true and nominal parameters,
        wind, gains; the leader's if it has none) with its own system id, its slot as L_d, and a start
        on the ground under its slot at the leader's start (formation frame = the leader's start yaw)."""
        try:
            offsets = formation_offsets(shape, n, spacing_m)
        except ShapeError as exc:
            raise ScenarioError(str(exc)) from None
        lead = self.vehicles[self.leader_index]
        template = next((v for v in self.vehicles if v.role == "follower"), None)
        if template is None:
            template = replace(lead, role="follower", gains=Gains())
        ids = [s for s in range(1, 255) if s != lead.sysid][:n]
        c, s = math.cos(lead.initial.yaw_rad), math.sin(lead.initial.yaw_rad)
        p0 = lead.initial.pos_enu_m
        followers = []
        for sysid, off in zip(ids, offsets, strict=True):
            # P_F = P_L - R(yaw) L_d, on the template's ground height.
            pos = (p0[0] - (c * off[0] - s * off[1]), p0[1] - (s * off[0] + c * off[1]), template.initial.pos_enu_m[2])
            followers.append(replace(template, sysid=sysid, address=None,
                                     initial=replace(template.initial, pos_enu_m=tuple(float(x) for x in pos),
                                                     yaw_rad=lead.initial.yaw_rad),
                                     offsets=WaypointTrajectory.constant(tuple(float(x) for x in off))))
        return replace(self, name=f"{self.name}-{shape}{n}", vehicles=(replace(lead, address=None), *followers))

    def with_controller(self, name: str) -> Scenario:
        try:
            get_controller(name)
        except UnknownControllerError as exc:
            raise ScenarioError(f"controller: {exc}") from None
        check_command(self.command, name, "--command")
        return replace(self, controller=name)

    def with_command(self, command: str) -> Scenario:
        return replace(self, command=check_command(command, self.controller, "--command"))
