"""The controllers a formation can fly, behind one small interface (issue 6).

Every controller is a compiled fleet step with the same signature and the same per-vehicle output
layout (`outputs.O_*`), wrapped by `FormationController`:

    FormationController(scenario, controller=NAME).update(t_s, meas (N, 12)) -> out (N, N_OUT)

They share the position loops (the leader tracks P_ref, the followers the exact V_F,d law), the
formation geometry, the filters and the prioritised allocation; they differ in what turns the
desired velocity into a wrench (`law`) and in the disturbance estimator (`estimator`):

| name | law | estimator |
| --- | --- | --- |
| backstepping-hosm | backstepping (SPEC 5) | super-twisting HOSM (the paper; the default) |
| backstepping | backstepping | none (the paper's comparison) |
| backstepping-eso | backstepping | linear extended state observer (ADRC family) |
| pid | cascaded PID, PX4 style | none |

This module is plain Python (no numba): the scenario parser and the command line read it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]

# Integer modes read by the compiled kernels (module constants: numba freezes them at compile time).
LAW_BACKSTEPPING, LAW_PID = 0, 1
EST_NONE, EST_HOSM, EST_ESO = 0, 1, 2


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    law: int
    estimator: int
    without_estimation: str
    """The same controller with its estimator removed (what `--no-estimation` flies)."""
    description: str

    @property
    def estimates(self) -> bool:
        """Whether xi1/xi2 are a real estimate (the summary's estimator_rms_error is null otherwise)."""
        return self.estimator != EST_NONE


DEFAULT_CONTROLLER = "backstepping-hosm"
CONTROLLERS: dict[str, ControllerSpec] = {s.name: s for s in (
    ControllerSpec("backstepping-hosm", LAW_BACKSTEPPING, EST_HOSM, "backstepping",
                   "the paper's backstepping with super-twisting HOSM estimators"),
    ControllerSpec("backstepping", LAW_BACKSTEPPING, EST_NONE, "backstepping",
                   "the same backstepping without estimation (the paper's comparison)"),
    ControllerSpec("pid", LAW_PID, EST_NONE, "pid",
                   "cascaded PID velocity / attitude / rate control in the style of PX4, same formation law"),
    ControllerSpec("backstepping-eso", LAW_BACKSTEPPING, EST_ESO, "backstepping",
                   "backstepping with a linear extended state observer in place of HOSM"),
)}


class UnknownControllerError(ValueError):
    """A controller name that is not in `CONTROLLERS`."""


def get_controller(name: str) -> ControllerSpec:
    try:
        return CONTROLLERS[name]
    except (KeyError, TypeError):
        raise UnknownControllerError(f"unknown controller {name!r} (known: {', '.join(CONTROLLERS)})") from None


def resolve_controller(name: str, estimation: bool = True) -> ControllerSpec:
    """The controller to fly: `name`, or its variant without an estimator when estimation is off."""
    spec = get_controller(name)
    return spec if estimation else CONTROLLERS[spec.without_estimation]


def _check_positive(obj: object, section: str, allow_zero: tuple[str, ...] = ()) -> None:
    for f in fields(obj):  # type: ignore[arg-type]
        v = getattr(obj, f.name)
        vals = v if isinstance(v, tuple) else (v,)
        zero_ok = f.name in allow_zero
        if not all(isinstance(x, int | float) and math.isfinite(x) and (x >= 0 if zero_ok else x > 0) for x in vals):
            raise ValueError(f"{section}.{f.name} must be finite and {'>=' if zero_ok else '>'} 0, got {v!r}")


@dataclass(frozen=True)
class EsoGains:
    """Linear ESO bandwidths omega_o per channel (x, y, z, roll, pitch, yaw); observer gains 2 omega_o and
    omega_o^2, i.e. both error poles at -omega_o. Chosen by a sweep on the paper scenario (README)."""

    bandwidth_radps: Vec6 = (20.0, 20.0, 20.0, 160.0, 160.0, 160.0)

    def __post_init__(self) -> None:
        if len(self.bandwidth_radps) != 6:
            raise ValueError(f"eso.bandwidth_radps needs 6 values, got {len(self.bandwidth_radps)}")
        _check_positive(self, "eso")


@dataclass(frozen=True)
class PidGains:
    """Cascaded PID in the style of PX4's multicopter controller (mc_pos_control, mc_att_control,
    mc_rate_control), below the shared formation position loop.

    velocity PID (world, acceleration units), attitude P on the quaternion error with yaw weighting,
    body-rate PID in angular-acceleration units (scaled by the nominal inertia into torque). Defaults:
    PX4's vertical, yaw and structure; the horizontal velocity and attitude gains from a grid search on
    the paper scenario around PX4's defaults (1.8 / 0.4 / 0.2 and 6.5, which leave the leader 31 cm
    off in 10 m/s wind: their velocity integrator is too slow for that gust), see the README."""

    vel_p: Vec3 = (3.0, 3.0, 4.0)
    vel_i: Vec3 = (2.0, 2.0, 2.0)
    vel_d: Vec3 = (0.4, 0.4, 0.0)
    att_p: Vec3 = (8.0, 8.0, 2.8)
    yaw_weight: float = 0.4
    """PX4's MC_YAW_WEIGHT: how much of the yaw error the reduced-attitude controller corrects at once."""
    rate_p: Vec3 = (30.0, 30.0, 10.0)
    rate_i: Vec3 = (30.0, 30.0, 10.0)
    rate_d: Vec3 = (0.02, 0.02, 0.0)
    rate_int_max: Vec3 = (10.0, 10.0, 5.0)
    """Rate integrator limit, rad/s^2 (PX4's MC_*R_INT_LIM, in this module's units)."""
    rate_max_radps: Vec3 = (3.84, 3.84, 3.49)
    """PX4's 220, 220 and 200 deg/s."""
    vel_deriv_filter_radps: float = 30.0
    rate_deriv_filter_radps: float = 100.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple) and len(v) != 3:
                raise ValueError(f"pid.{f.name} needs 3 values, got {len(v)}")
        _check_positive(self, "pid", allow_zero=("vel_i", "vel_d", "rate_i", "rate_d"))
        if self.yaw_weight > 1.0:
            raise ValueError(f"pid.yaw_weight must be in (0, 1], got {self.yaw_weight!r}")


# Packed layout of the controller-specific gains row (C), read by the compiled kernels.
C_VEL_P, C_VEL_I, C_VEL_D, C_ATT_P, C_RATE_P, C_RATE_I, C_RATE_D, C_RATE_IMAX, C_RATE_MAX = range(0, 27, 3)
C_YAW_W, C_VEL_DW, C_RATE_DW = 27, 28, 29
C_ESO_W = 30  # 6 bandwidths
N_CGAINS = 36


def pack_controller_gains(spec: ControllerSpec, pid: PidGains, eso: EsoGains) -> np.ndarray:
    """The C row for one vehicle: the ESO bandwidths or the PID gains (the rest zero)."""
    out = np.zeros(N_CGAINS)
    if spec.estimator == EST_ESO:
        out[C_ESO_W:C_ESO_W + 6] = eso.bandwidth_radps
    if spec.law == LAW_PID:
        for idx, v in ((C_VEL_P, pid.vel_p), (C_VEL_I, pid.vel_i), (C_VEL_D, pid.vel_d), (C_ATT_P, pid.att_p),
                       (C_RATE_P, pid.rate_p), (C_RATE_I, pid.rate_i), (C_RATE_D, pid.rate_d),
                       (C_RATE_IMAX, pid.rate_int_max), (C_RATE_MAX, pid.rate_max_radps)):
            out[idx:idx + 3] = v
        out[C_YAW_W] = pid.yaw_weight
        out[C_VEL_DW] = pid.vel_deriv_filter_radps
        out[C_RATE_DW] = pid.rate_deriv_filter_radps
    return out
