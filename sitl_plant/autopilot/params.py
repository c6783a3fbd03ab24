"""The vehicle's settable parameters: names, ranges, and what a refused set says."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ParamRefusal:
    """Why a PARAM_SET was refused; `bad_value` for NaN/out-of-range (else: not allowed now)."""

    reason: str
    bad_value: bool


@dataclass(frozen=True)
class ParamDef:
    name: str
    kind: str
    """'phys' (VehicleParams field), 'init' (NED initial state), 'wind' (WindParams field), 'sens'
    (SensorParams field), 'seed', 'fs', 'nav' (NavParams field: PX4's names and meanings)."""
    key: str
    lo: float
    hi: float
    doc: str


PARAMS: tuple[ParamDef, ...] = (
    ParamDef("SIM_MASS", "phys", "mass_kg", 0.05, 100.0, "true mass, kg"),
    ParamDef("SIM_IXX", "phys", "ixx_kgm2", 1e-5, 10.0, "inertia about body x, kg m^2"),
    ParamDef("SIM_IYY", "phys", "iyy_kgm2", 1e-5, 10.0, "inertia about body y, kg m^2"),
    ParamDef("SIM_IZZ", "phys", "izz_kgm2", 1e-5, 10.0, "inertia about body z, kg m^2"),
    ParamDef("SIM_CT", "phys", "c_thrust", 1e-7, 1.0, "rotor thrust coefficient, N/unit^2"),
    ParamDef("SIM_CD", "phys", "c_rotor_drag", 1e-9, 0.1, "rotor drag coefficient, N m/unit^2"),
    ParamDef("SIM_ARM", "phys", "arm_m", 0.01, 5.0, "arm length, m"),
    ParamDef("SIM_IR", "phys", "rotor_inertia_kgm2", 0.0, 0.1, "rotor inertia, kg m^2"),
    ParamDef("SIM_WMAX", "phys", "rotor_speed_max", 1.0, 1e5, "rotor speed limit"),
    ParamDef("SIM_RHO", "phys", "air_density_kgm3", 0.0, 5.0, "air density, kg/m^3"),
    ParamDef("SIM_CDRAG", "phys", "drag_coeff", 0.0, 5.0, "body drag coefficient"),
    ParamDef("SIM_AX", "phys", "area_x_m2", 0.0, 10.0, "frontal area, m^2"),
    ParamDef("SIM_AY", "phys", "area_y_m2", 0.0, 10.0, "lateral area, m^2"),
    ParamDef("SIM_AZ", "phys", "area_z_m2", 0.0, 10.0, "vertical area, m^2"),
    ParamDef("SIM_RCX", "phys", "aero_centre_flu_m[0]", -1.0, 1.0, "aero centre x (FLU), m"),
    ParamDef("SIM_RCY", "phys", "aero_centre_flu_m[1]", -1.0, 1.0, "aero centre y (FLU), m"),
    ParamDef("SIM_RCZ", "phys", "aero_centre_flu_m[2]", -1.0, 1.0, "aero centre z (FLU), m"),
    ParamDef("SIM_TAU_M", "phys", "motor_time_constant_s", 0.0, 1.0, "motor lag, s (0 = none)"),
    ParamDef("SIM_INIT_N", "init", "n", -1e4, 1e4, "initial north, m"),
    ParamDef("SIM_INIT_E", "init", "e", -1e4, 1e4, "initial east, m"),
    ParamDef("SIM_INIT_D", "init", "d", -1e4, 0.0, "initial down, m (<= 0: on or above ground)"),
    ParamDef("SIM_INIT_YAW", "init", "yaw", -math.pi, math.pi, "initial yaw NED, rad"),
    ParamDef("SIM_WIND_SPD", "wind", "speed_mps", 0.0, 50.0, "mean wind speed V_w0, m/s"),
    ParamDef("SIM_WIND_DIR", "wind", "direction_rad", -2 * math.pi, 2 * math.pi,
             "beta0, ENU direction of the wind velocity, rad (not wrapped: dbeta = 0.2 beta0)"),
    ParamDef("SIM_WIND_OMG", "wind", "omega_radps", 0.0, 10.0, "gust frequency, rad/s"),
    ParamDef("SIM_WIND_NOISE", "wind", "noise_mps", 0.0, 10.0, "uniform noise amplitude, m/s"),
    ParamDef("SIM_WIND_VZ", "wind", "vertical_mps", -10.0, 10.0, "vertical wind (ENU up), m/s"),
    ParamDef("SIM_WIND_SEED", "seed", "seed", 0.0, float(2**24), "noise seed (whole process)"),
    ParamDef("FS_TIMEOUT", "fs", "command_timeout_s", 0.05, 60.0, "command timeout before failsafe, s"),
    ParamDef("SIM_AZW", "phys", "area_z_wind_m2", 0.0, 10.0, "vertical area under vertical air motion, m^2"),
    ParamDef("SIM_TURB_W20", "wind", "turbulence_w20_mps", 0.0, 50.0, "Dryden turbulence: wind at 6 m, m/s"),
    ParamDef("SIM_TURB_ALT", "wind", "turbulence_altitude_m", 0.1, 1000.0, "Dryden turbulence: altitude, m"),
    ParamDef("SIM_SNS_POS", "sens", "pos_std_m", 0.0, 10.0, "sensors: position white noise std, m"),
    ParamDef("SIM_SNS_VEL", "sens", "vel_std_mps", 0.0, 10.0, "sensors: velocity white noise std, m/s"),
    ParamDef("SIM_SNS_ATT", "sens", "att_std_rad", 0.0, 1.0, "sensors: attitude white noise std, rad"),
    ParamDef("SIM_SNS_RATE", "sens", "rate_std_radps", 0.0, 10.0, "sensors: body rate white noise std, rad/s"),
    ParamDef("SIM_SNS_DELAY", "sens", "delay_s", 0.0, 1.0, "sensors: delay, s (whole control periods, up)"),
    ParamDef("SIM_SNS_JITTER", "sens", "delay_jitter_s", 0.0, 1.0, "sensors: random extra delay, up to s"),
    ParamDef("SIM_SNS_DROP", "sens", "drop_prob", 0.0, 1.0, "sensors: probability a sample is dropped"),
    *(ParamDef(f"SIM_SNS_{q.upper()}_{code}", "sens", f"{q}_{field}_{unit}{tail}", 0.0, hi, f"sensors: {q} {what}")
      for q, unit, hi in (("pos", "m", 10.0), ("vel", "mps", 10.0), ("att", "rad", 1.0), ("rate", "radps", 10.0))
      for code, field, tail, what in (("B", "bias", "", "bias std (drawn once per run)"),
                                      ("W", "walk", "_per_sqrt_s", "bias random walk, per sqrt(s)"),
                                      ("Q", "quant", "", "quantisation step (0: none)"))),
    ParamDef("MIS_TAKEOFF_ALT", "nav", "takeoff_alt_m", 0.5, 100.0, "takeoff altitude above home, m"),
    ParamDef("MPC_TKO_SPEED", "nav", "takeoff_speed_mps", 0.2, 3.0, "takeoff climb speed, m/s"),
    ParamDef("MPC_LAND_SPEED", "nav", "land_speed_mps", 0.2, 1.5, "landing descent speed, m/s"),
    ParamDef("RTL_RETURN_ALT", "nav", "rtl_return_alt_m", 1.0, 150.0, "return altitude above home, m"),
    ParamDef("MPC_XY_CRUISE", "nav", "cruise_speed_mps", 0.5, 8.0, "horizontal cruise speed, m/s"),
    ParamDef("NAV_ACC_RAD", "nav", "acceptance_radius_m", 0.05, 50.0, "waypoint acceptance radius, m"),
    ParamDef("COM_DISARM_LAND", "nav", "disarm_land_s", 0.1, 20.0, "disarm after landing, s"),
    ParamDef("COM_DISARM_PRFLT", "nav", "disarm_preflight_s", 0.5, 60.0, "disarm without takeoff, s"),
    ParamDef("COM_OF_LOSS_T", "nav", "offboard_loss_s", 0.1, 60.0, "offboard setpoint loss timeout, s"),
    ParamDef("MPC_THR_HOVER", "nav", "hover_thrust_norm", 0.05, 0.95, "normalised thrust that hovers"),
)

PARAM_INDEX = {d.name: i for i, d in enumerate(PARAMS)}
