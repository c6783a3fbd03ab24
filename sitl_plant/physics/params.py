"""Physical parameters of one quadrotor (SPEC section 2, Table 1).

`VehicleParams` is the typed, documented view; `pack_params` turns a list of them into the
(N, P) float array that the compiled dynamics kernels read, with the column indices below.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters, SI units. Defaults are the paper's nominal vehicle (Table 1, SPEC 2)."""

    mass_kg: float = 1.3
    ixx_kgm2: float = 0.081
    iyy_kgm2: float = 0.081
    izz_kgm2: float = 0.142
    c_thrust: float = 0.0048
    """Rotor thrust coefficient C_tau: thrust = c_thrust * w^2, N per (rotor-speed unit)^2."""
    c_rotor_drag: float = 0.0002351
    """Rotor reaction-torque coefficient C_D: torque = c_rotor_drag * w^2, N.m per (unit)^2."""
    arm_m: float = 0.23
    """Centre-to-rotor distance l (X configuration: each rotor 45 deg off the body axes)."""
    rotor_inertia_kgm2: float = 5e-4
    rotor_speed_max: float = 36.5
    """Rotor speed limit w_max, rotor-speed units (thrust-to-weight 2 at the nominal mass)."""
    air_density_kgm3: float = 1.225
    drag_coeff: float = 1.0
    area_x_m2: float = 0.05
    area_y_m2: float = 0.05
    area_z_m2: float = 0.0
    """Vertical drag area; 0 in the paper (it models horizontal drag only)."""
    area_z_wind_m2: float = 0.1
    """Vertical drag area when area_z_m2 is 0 and the air moves vertically (a vertical wind, turbulence):
    the frame's top view. Still air keeps the paper's model, bit for bit."""
    aero_centre_flu_m: tuple[float, float, float] = (0.01, 0.01, -0.02)
    """Aerodynamic centre r_c relative to the centre of mass, body FLU."""
    motor_time_constant_s: float = 0.0
    """First-order motor lag; 0 disables it (the paper scenario)."""
    gravity_mps2: float = GRAVITY_MPS2

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
        positive = ("mass_kg", "ixx_kgm2", "iyy_kgm2", "izz_kgm2", "c_thrust", "c_rotor_drag",
                    "arm_m", "rotor_speed_max", "gravity_mps2")
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("rotor_inertia_kgm2", "air_density_kgm3", "drag_coeff", "area_x_m2", "area_y_m2",
                     "area_z_m2", "area_z_wind_m2", "motor_time_constant_s"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if len(self.aero_centre_flu_m) != 3:
            raise ValueError("aero_centre_flu_m must have 3 components")

    @property
    def rotor_thrust_max_n(self) -> float:
        return self.c_thrust * self.rotor_speed_max**2

    @property
    def thrust_max_n(self) -> float:
        """Collective thrust with every rotor at w_max."""
        return 4.0 * self.rotor_thrust_max_n

    @property
    def hover_thrust_n(self) -> float:
        return self.mass_kg * self.gravity_mps2

    def varied(self, mass_factor: float = 1.0, inertia_factor: float = 1.0) -> VehicleParams:
        """The same vehicle with mass and inertias scaled (Table 1's 1.05 variation)."""
        return replace(self, mass_kg=self.mass_kg * mass_factor, ixx_kgm2=self.ixx_kgm2 * inertia_factor,
                       iyy_kgm2=self.iyy_kgm2 * inertia_factor, izz_kgm2=self.izz_kgm2 * inertia_factor)

    def to_dict(self) -> dict[str, float | list[float]]:
        d = asdict(self)
        d["aero_centre_flu_m"] = list(self.aero_centre_flu_m)
        return d


PAPER_VARIATION = 1.05
"""Table 1: the true mass and inertias are 1.05 times the nominal ones."""

# Column indices of the packed parameter array read by the kernels.
P_MASS, P_IXX, P_IYY, P_IZZ, P_CT, P_CD, P_ARM, P_IR, P_WMAX = range(9)
P_RHO, P_CDRAG, P_AX, P_AY, P_AZ, P_RCX, P_RCY, P_RCZ, P_TAU_M, P_G, P_AZW = range(9, 20)
N_PARAMS = 20


def pack_params(params: list[VehicleParams]) -> np.ndarray:
    """(N, N_PARAMS) float64 array, one row per vehicle, columns P_*."""
    out = np.empty((len(params), N_PARAMS))
    for i, p in enumerate(params):
        out[i] = (p.mass_kg, p.ixx_kgm2, p.iyy_kgm2, p.izz_kgm2, p.c_thrust, p.c_rotor_drag, p.arm_m,
                  p.rotor_inertia_kgm2, p.rotor_speed_max, p.air_density_kgm3, p.drag_coeff,
                  p.area_x_m2, p.area_y_m2, p.area_z_m2, *p.aero_centre_flu_m, p.motor_time_constant_s,
                  p.gravity_mps2, p.area_z_wind_m2)
    return out


@dataclass
class InitialState:
    """Where a vehicle starts: world ENU position (m), yaw (rad, ENU: 0 = facing east), at rest."""

    pos_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    vel_enu_mps: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        vals = (*self.pos_enu_m, self.yaw_rad, *self.vel_enu_mps)
        if len(self.pos_enu_m) != 3 or len(self.vel_enu_mps) != 3:
            raise ValueError("pos_enu_m and vel_enu_mps need 3 components")
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in vals):
            raise ValueError(f"initial state must be finite numbers, got {vals}")
        if self.pos_enu_m[2] < 0.0:
            raise ValueError(f"initial altitude must be >= 0 (ground is z = 0), got {self.pos_enu_m[2]}")


def vehicle_seeds(seed: int | Sequence[int], n: int) -> list[int]:
    """A fleet's seeds, one per vehicle: one seed for all of them, or one each (a batch of runs flown as
    one fleet, each run's vehicles with its seed). The rule of every seeded model here (wind,
    turbulence, sensors)."""
    seeds = [int(seed)] * n if np.ndim(seed) == 0 else [int(x) for x in seed]  # type: ignore[union-attr]
    if len(seeds) != n:
        raise ValueError(f"one seed, or one per vehicle: {n} vehicles, {len(seeds)} seeds")
    return seeds
