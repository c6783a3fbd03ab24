"""Controller gains, filter bandwidths and limits (SPEC 5, 5a), and their packed array form."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Gains:
    """Every gain positive (Hurwitz closed loop, Eq. 56-59). Defaults fly the paper scenario."""

    pos_k: Vec3 = (1.3, 1.3, 1.3)
    pos_k0: Vec3 = (0.25, 0.25, 0.25)
    vel_k: Vec3 = (2.0, 2.0, 2.0)
    vel_k0: Vec3 = (1.0, 1.0, 1.0)
    att_k: Vec3 = (8.0, 8.0, 3.0)
    """Sine-error attitude gains for roll, pitch and the yaw (angle) gain."""
    att_k0: Vec3 = (2.0, 2.0, 0.5)
    rate_k: Vec3 = (30.0, 30.0, 10.0)
    rate_k0: Vec3 = (60.0, 60.0, 10.0)
    hosm_l1: tuple[float, float, float, float, float, float] = (8.0, 8.0, 8.0, 30.0, 30.0, 30.0)
    hosm_l2: tuple[float, float, float, float, float, float] = (60.0, 60.0, 60.0, 1500.0, 1500.0, 1500.0)
    hosm_delta_rate_bound: tuple[float, float, float, float, float, float] = (10.0, 10.0, 10.0,
                                                                              200.0, 200.0, 200.0)
    """Stated bound D on |d delta / dt| per channel, against which Eq. 51 is checked."""
    vd_filter_radps: float = 8.0
    """Bandwidth of the V_d derivative filter (the leader's is set slower, see `leader_vd_filter_radps`)."""
    leader_vd_filter_radps: float = 3.0
    sin_filter_radps: float = 10.0
    rate_filter_radps: float = 20.0
    vel_correction_max_mps: float = 2.5
    rate_max_radps: float = 1.0
    tilt_max_deg: float = 35.0
    thrust_min_frac: float = 0.05
    thrust_max_frac: float = 0.85
    fz_min_g: float = 0.7
    windup_error_m: float = 0.3
    ground_clearance_m: float = 1e-9
    """Followers' desired points are lifted to at least this altitude (SPEC 5a: the ground, z = 0;
    the tuned mode lifts them higher so that followers take off and close in at once)."""
    ground_floor_m: float = 0.0
    """0: a follower's desired point is lifted only to the ground (SPEC 5a). > 0: to at least this
    altitude all flight long (the tuned mode), so that a formation the leader's tilt swings low
    yields a little height instead of putting the follower on the ground, where it cannot slide."""
    ground_ramp: float = 0.0
    """0: every integrator holds on the ground (SPEC 5a). > 0: on the ground, while the vertical loop
    asks to climb, its integrator ramps the demanded acceleration up at this rate (m/s^3) until
    lift-off, so that a vehicle heavier than the controller believes still lifts off, and soon."""
    accel_max_mps2: float = 100.0
    """Limit on the horizontal desired acceleration (norm). The default never binds (the paper has
    no such limit); lower, it keeps large transients inside the attitude loops' linear range."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            n = {"hosm_l1": 6, "hosm_l2": 6, "hosm_delta_rate_bound": 6}.get(f.name, 3) if isinstance(v, tuple) else 1
            if len(vals) != n:
                raise ValueError(f"gains.{f.name} needs {n} values, got {len(vals)}")
            zero_ok = f.name in ("ground_ramp", "ground_floor_m")
            lo_ok = (lambda x: x >= 0) if zero_ok else (lambda x: x > 0)
            if not all(isinstance(x, int | float) and math.isfinite(x) and lo_ok(x) for x in vals):
                raise ValueError(f"gains.{f.name} must be finite and {'>=' if zero_ok else '>'} 0, got {v!r}")
        if not self.thrust_min_frac < self.thrust_max_frac <= 1.0:
            raise ValueError("gains: need 0 < thrust_min_frac < thrust_max_frac <= 1")
        if self.tilt_max_deg >= 90.0:
            raise ValueError("gains.tilt_max_deg must be < 90")

    def hosm_violations(self) -> list[str]:
        """Channels whose gains fail Eq. 51 against the stated disturbance-rate bound."""
        from gcs_formation.control.hosm import gain_condition_holds

        names = ("x", "y", "z", "roll", "pitch", "yaw")
        out = []
        for j, name in enumerate(names):
            l1, l2, d = self.hosm_l1[j], self.hosm_l2[j], self.hosm_delta_rate_bound[j]
            if not gain_condition_holds(l1, l2, d):
                out.append(f"HOSM {name}: lambda2 = {l2:g} <= 3D + 2(D/lambda1)^2 = "
                           f"{3 * d + 2 * (d / l1) ** 2:g} with D = {d:g}, lambda1 = {l1:g} (Eq. 51)")
        return out


# Packed layout, read by the compiled controller.
G_POS_K, G_POS_K0, G_VEL_K, G_VEL_K0, G_ATT_K, G_ATT_K0, G_RATE_K, G_RATE_K0 = 0, 3, 6, 9, 12, 15, 18, 21
G_L1, G_L2 = 24, 30
G_VD_W, G_SIN_W, G_RATE_W, G_VCORR, G_RATE_MAX, G_TILT, G_TMIN, G_TMAX, G_FZMIN, G_WINDUP, G_AMAX = range(36, 47)
G_CLEAR, G_RAMP, G_FLOOR = 47, 48, 49
G_HOLD = 50
"""Not a gain: 1 while the tuned mode's assembly runs (set by `FormationController`), 0 otherwise."""
N_GAINS = 51


def pack_gains(g: Gains, leader: bool) -> np.ndarray:
    out = np.empty(N_GAINS)
    out[G_POS_K:G_POS_K + 3] = g.pos_k
    out[G_POS_K0:G_POS_K0 + 3] = g.pos_k0
    out[G_VEL_K:G_VEL_K + 3] = g.vel_k
    out[G_VEL_K0:G_VEL_K0 + 3] = g.vel_k0
    out[G_ATT_K:G_ATT_K + 3] = g.att_k
    out[G_ATT_K0:G_ATT_K0 + 3] = g.att_k0
    out[G_RATE_K:G_RATE_K + 3] = g.rate_k
    out[G_RATE_K0:G_RATE_K0 + 3] = g.rate_k0
    out[G_L1:G_L1 + 6] = g.hosm_l1
    out[G_L2:G_L2 + 6] = g.hosm_l2
    out[G_VD_W] = g.leader_vd_filter_radps if leader else g.vd_filter_radps
    out[G_SIN_W] = g.sin_filter_radps
    out[G_RATE_W] = g.rate_filter_radps
    out[G_VCORR] = g.vel_correction_max_mps
    out[G_RATE_MAX] = g.rate_max_radps
    out[G_TILT] = math.radians(g.tilt_max_deg)
    out[G_TMIN] = g.thrust_min_frac
    out[G_TMAX] = g.thrust_max_frac
    out[G_FZMIN] = g.fz_min_g
    out[G_WINDUP] = g.windup_error_m
    out[G_AMAX] = g.accel_max_mps2
    out[G_CLEAR] = g.ground_clearance_m
    out[G_RAMP] = g.ground_ramp
    out[G_FLOOR] = g.ground_floor_m
    out[G_HOLD] = 0.0
    return out
