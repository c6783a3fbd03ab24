"""An autopilot fleet on a plant, for the on-board tests: no process, an injected clock (`now`)."""

from __future__ import annotations

from sitl_plant.autopilot.fleet import Fleet
from sitl_plant.config import VehicleConfig
from sitl_plant.physics.params import InitialState, VehicleParams
from sitl_plant.physics.plant import Plant

P = VehicleParams()
TIMEOUT = 0.25  # exact in binary: now - last is exact for the times below
PERIOD = 0.01


class Env:
    seed = 0

    def set_seed(self, seed: int) -> None:
        self.seed = seed

    def wind_changed(self) -> None:
        pass


def make_fleet(n: int = 1, z: float = 5.0, timeout: float = TIMEOUT) -> tuple[Plant, Fleet]:
    plant = Plant([P] * n, [InitialState((float(i), 0.0, z)) for i in range(n)])
    cfgs = [VehicleConfig(sysid=i + 1, command_timeout_s=timeout) for i in range(n)]
    return plant, Fleet(plant, cfgs, Env(), PERIOD)
