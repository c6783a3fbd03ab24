"""The parameters of one vehicle read and set by name (`ParamAccess`, a part of `Autopilot`): the
physical ones through the plant, the initial state, the wind, the sensors, the seed, the navigator's and the
command timeout. Each set is checked first (finite, in range, allowed now) and refused whole."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from mavlink_dialect.frames import enu_to_ned, euler_enu_to_ned, euler_ned_to_enu, ned_to_enu
from sitl_plant.autopilot.attitude import AttitudeGains
from sitl_plant.autopilot.board import Board
from sitl_plant.autopilot.navigator import Navigator
from sitl_plant.autopilot.params import PARAM_INDEX, PARAMS, ParamRefusal
from sitl_plant.autopilot.status import Environment
from sitl_plant.physics.params import InitialState, VehicleParams
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.sensors import SensorParams
from sitl_plant.physics.wind import WindParams


class ParamAccess:
    """The parameter half of `Autopilot`: what it needs of the vehicle is declared here."""

    plant: Plant
    i: int
    env: Environment
    board: Board
    gains: AttitudeGains
    nav: Navigator
    wind: WindParams
    sensors: SensorParams
    command_timeout_s: float
    armed: bool
    airborne: bool

    @property
    def params(self) -> VehicleParams:
        return self.plant.params[self.i]

    def sync_params(self) -> None:
        """After a physical parameter changed: the packed row, the thrust limit, a new generation."""
        raise NotImplementedError

    def update_board(self) -> None:
        raise NotImplementedError

    def set_home(self) -> None:
        raise NotImplementedError

    def get_param(self, name: str) -> float:
        d = PARAMS[PARAM_INDEX[name]]
        if d.kind == "phys":
            if d.key.startswith("aero_centre_flu_m"):
                return float(self.params.aero_centre_flu_m[int(d.key[-2])])
            return float(getattr(self.params, d.key))
        if d.kind == "init":
            init = self.plant.initial[self.i]
            if d.key == "yaw":
                return float(euler_enu_to_ned([0.0, 0.0, init.yaw_rad])[2])
            return float(enu_to_ned(init.pos_enu_m)["ned".index(d.key)])
        if d.kind == "wind":
            return float(getattr(self.wind, d.key))
        if d.kind == "sens":
            return float(getattr(self.sensors, d.key))
        if d.kind == "seed":
            return float(self.env.seed)
        if d.kind == "nav":
            return float(getattr(self.nav.p, d.key))
        return float(self.command_timeout_s)

    def set_param(self, name: str, value: float) -> ParamRefusal | None:
        """Set a parameter; returns why when refused (the value then stays unchanged)."""
        d = PARAMS[PARAM_INDEX[name]]
        if not math.isfinite(value):
            return ParamRefusal(f"{name}: not a finite number", True)
        if not d.lo <= value <= d.hi:
            return ParamRefusal(f"{name}: {value:g} outside [{d.lo:g}, {d.hi:g}]", True)
        # The wire carries float32: a value equal to ours in float32 is ours, kept exact.
        if np.float32(value) == np.float32(self.get_param(name)):
            return None
        if d.kind == "phys":
            if self.armed:
                return ParamRefusal(f"{name}: refused while armed", False)
            if d.key.startswith("aero_centre_flu_m"):
                rc = list(self.params.aero_centre_flu_m)
                rc[int(d.key[-2])] = value
                kw: dict[str, object] = {"aero_centre_flu_m": tuple(rc)}
            else:
                kw = {d.key: value}
            try:
                new = replace(self.params, **kw)
            except ValueError as exc:
                return ParamRefusal(f"{name}: {exc}", True)
            self.plant.set_params(self.i, new)
            self.sync_params()
        elif d.kind == "init":
            init = self.plant.initial[self.i]
            ned = enu_to_ned(init.pos_enu_m)
            yaw = init.yaw_rad
            if d.key == "yaw":
                yaw = float(euler_ned_to_enu([0.0, 0.0, value])[2])
            else:
                ned["ned".index(d.key)] = value
            new_init = InitialState(tuple(float(v) for v in ned_to_enu(ned)), yaw, init.vel_enu_mps)
            if self.armed:
                self.plant.initial[self.i] = new_init  # used at the next reset
            else:
                self.plant.place(self.i, new_init)
                self.board.last_good[self.i] = self.plant.state[self.i]
                self.set_home()
                self.airborne = new_init.pos_enu_m[2] > self.gains.airborne_m
        elif d.kind in ("wind", "sens"):  # a field of the vehicle's wind or sensors, which the process rebuilds
            attr = "wind" if d.kind == "wind" else "sensors"
            try:
                setattr(self, attr, replace(getattr(self, attr), **{d.key: value}))
            except ValueError as exc:
                return ParamRefusal(f"{name}: {exc}", True)
            (self.env.wind_changed if d.kind == "wind" else self.env.sensors_changed)()
        elif d.kind == "seed":
            if value != int(value):
                return ParamRefusal(f"{name}: must be a whole number", True)
            self.env.set_seed(int(value))
        elif d.kind == "nav":
            self.nav.p = replace(self.nav.p, **{d.key: value})
            self.update_board()
        else:
            self.command_timeout_s = float(value)
            self.update_board()
        return None
