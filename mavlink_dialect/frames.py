"""The one place for frame conversions between the controller's ENU/FLU and MAVLink's NED/FRD.

Conventions:
  * world ENU (x east, y north, z up) <-> world NED (x north, y east, z down);
  * body FLU (x forward, y left, z up) <-> body FRD (x forward, y right, z down);
  * Euler angles (roll, pitch, yaw) are ZYX in both worlds: R_body_to_world = Rz(yaw) Ry(pitch) Rx(roll).
    Yaw is measured from the world x axis, so yaw_enu = 0 faces east and yaw_ned = 0 faces north.

Every function takes a single 3-vector or an (N, 3) array (last axis = components) and returns a new
float64 array of the same shape. Both world swaps and both body flips are involutions, so each pair of
functions shares one formula; the pairs exist so call sites say which way they convert.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavlink_dialect.compiled import kernel

__all__ = [
    "BODY_FLU_FRD",
    "EARTH_RADIUS_M",
    "EULER_ENU_NED",
    "EULER_YAW_OFFSET",
    "WORLD_ENU_NED",
    "GeoOrigin",
    "SignedAxes",
    "body_rates_flu_to_frd",
    "body_rates_frd_to_flu",
    "column_map",
    "convert_component",
    "enu_to_ned",
    "euler_enu_to_ned",
    "euler_ned_to_enu",
    "euler_rates_enu_to_ned",
    "euler_rates_ned_to_enu",
    "euler_to_quaternion",
    "flu_to_frd",
    "frd_to_flu",
    "geodetic_to_ned",
    "ned_to_enu",
    "ned_to_geodetic",
    "normalised_to_thrust",
    "quaternion_to_euler",
    "rotation_body_to_world",
    "rotation_zyx",
    "thrust_to_normalised",
    "wrap_pi",
    "wrap_pi_core",
]

FloatArray = NDArray[np.float64]

_TWO_PI = 2.0 * np.pi


def _vec3(v: ArrayLike) -> FloatArray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected a 3-vector or an (N, 3) array, got shape {a.shape}")
    return a


class SignedAxes(NamedTuple):
    """A conversion that is a signed permutation of the axes: out[k] = sign[k] * v[index[k]]. Every
    conversion here is one (Euler angles also add EULER_YAW_OFFSET to yaw, then wrap): compiled
    kernels that convert whole frames read these instead of restating the conventions."""

    index: tuple[int, int, int]
    sign: tuple[float, float, float]


WORLD_ENU_NED = SignedAxes((1, 0, 2), (1.0, 1.0, -1.0))
"""World ENU <-> NED, both ways: (y, x, -z)."""
BODY_FLU_FRD = SignedAxes((0, 1, 2), (1.0, -1.0, -1.0))
"""Body FLU <-> FRD, body rates, and Euler angle rates, both ways: (x, -y, -z)."""
EULER_ENU_NED = BODY_FLU_FRD
"""Euler angles ENU/FLU <-> NED/FRD, both ways: (roll, -pitch, wrap(EULER_YAW_OFFSET - yaw))."""
EULER_YAW_OFFSET = np.pi / 2

def column_map(axes: SignedAxes, first: int, euler: bool = False) -> list[tuple[int, float, bool]]:
    """The conversion of a 3-vector stored from column `first` as data for a compiled kernel: per
    output component, (source column, sign, wrapped); `euler`: the third is yaw, wrapped with the
    offset. A kernel converts each value with `convert_component`."""
    return [(first + i, s, euler and k == 2) for k, (i, s) in enumerate(zip(axes.index, axes.sign, strict=True))]


# Index, then multiply: two numpy calls, cheap enough for the per-message hot path of the station.
_SWAP_XY, _NEG_Z = np.array(WORLD_ENU_NED.index), np.array(WORLD_ENU_NED.sign)
_KEEP, _NEG_YZ = np.array(BODY_FLU_FRD.index), np.array(BODY_FLU_FRD.sign)


def _swap_xy_neg_z(v: ArrayLike) -> FloatArray:
    return _vec3(v)[..., _SWAP_XY] * _NEG_Z


def _neg_yz(v: ArrayLike) -> FloatArray:
    return _vec3(v)[..., _KEEP] * _NEG_YZ


def enu_to_ned(v: ArrayLike) -> FloatArray:
    """World vector ENU -> NED: (y, x, -z)."""
    return _swap_xy_neg_z(v)


def ned_to_enu(v: ArrayLike) -> FloatArray:
    """World vector NED -> ENU: (y, x, -z)."""
    return _swap_xy_neg_z(v)


def flu_to_frd(v: ArrayLike) -> FloatArray:
    """Body vector FLU -> FRD: (x, -y, -z)."""
    return _neg_yz(v)


def frd_to_flu(v: ArrayLike) -> FloatArray:
    """Body vector FRD -> FLU: (x, -y, -z)."""
    return _neg_yz(v)


def wrap_pi(a: ArrayLike) -> FloatArray:
    """Wrap angles to (-pi, pi]; pi stays pi and -pi becomes pi."""
    return wrap_pi_core(np.asarray(a, dtype=np.float64))  # type: ignore[no-any-return]


def wrap_pi_core(x):  # type: ignore[no-untyped-def]  # float64 array or float; numba compiles it as is
    """`wrap_pi` of a float64 array or a float, nothing checked: the one formula, also inside the
    compiled frame kernels (plant and station), so all of them wrap the same way to the bit."""
    # For x just past +-pi, x - 2*pi is exact (Sterbenz), so pi + eps maps to -pi + eps instead of to pi.
    # rint is numpy's round to 0 decimals (half-way cases go to even k), in numpy and numba alike.
    r = x - _TWO_PI * np.rint(x / _TWO_PI)
    # That leaves [-pi, pi]; fold -pi, and any rounding spill, inside.
    return r + _TWO_PI * (r <= -np.pi) - _TWO_PI * (r > np.pi)


_wrap_pi_compiled = kernel(wrap_pi_core)


@kernel
def convert_component(x: float, sign: float, wrapped: bool) -> float:
    """One converted value, as `column_map` describes it: the functions above, to the bit, in numba."""
    v = sign * x
    return _wrap_pi_compiled(EULER_YAW_OFFSET + v) if wrapped else v  # type: ignore[no-any-return]


def _flip_euler(euler: ArrayLike) -> FloatArray:
    """(roll, -pitch, wrap(pi/2 - yaw)): the same map in both directions."""
    out = _vec3(euler)[..., _KEEP] * _NEG_YZ
    out[..., 2] = wrap_pi(EULER_YAW_OFFSET + out[..., 2])
    return out


def euler_enu_to_ned(euler: ArrayLike) -> FloatArray:
    """(roll, pitch, yaw) ENU/FLU -> NED/FRD: (roll, -pitch, wrap(pi/2 - yaw))."""
    return _flip_euler(euler)


def euler_ned_to_enu(euler: ArrayLike) -> FloatArray:
    """(roll, pitch, yaw) NED/FRD -> ENU/FLU: (roll, -pitch, wrap(pi/2 - yaw))."""
    return _flip_euler(euler)


def euler_rates_enu_to_ned(rates: ArrayLike) -> FloatArray:
    """Euler angle rates or accelerations ENU/FLU -> NED/FRD: (a, -b, -c); the yaw offset pi/2 drops out."""
    return _neg_yz(rates)


def euler_rates_ned_to_enu(rates: ArrayLike) -> FloatArray:
    """Euler angle rates or accelerations NED/FRD -> ENU/FLU: (a, -b, -c)."""
    return _neg_yz(rates)


def body_rates_flu_to_frd(pqr: ArrayLike) -> FloatArray:
    """Body angular rates (p, q, r) FLU -> FRD: (p, -q, -r)."""
    return _neg_yz(pqr)


def body_rates_frd_to_flu(pqr: ArrayLike) -> FloatArray:
    """Body angular rates (p, q, r) FRD -> FLU: (p, -q, -r)."""
    return _neg_yz(pqr)


def rotation_body_to_world(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> FloatArray:
    """ZYX rotation R = Rz(yaw) Ry(pitch) Rx(roll), mapping body coordinates to world coordinates.

    Scalars give a 3x3 matrix; arrays of angles (broadcast together) give shape (..., 3, 3).
    Valid for either convention pair (ENU/FLU or NED/FRD) as long as the angles belong to it.
    """
    sf, cf = np.sin(roll), np.cos(roll)
    st, ct = np.sin(pitch), np.cos(pitch)
    sp, cp = np.sin(yaw), np.cos(yaw)
    sf, cf, st, ct, sp, cp = np.broadcast_arrays(sf, cf, st, ct, sp, cp)
    rows = [
        [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
        [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
        [-st, ct * sf, ct * cf],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2).astype(np.float64)


def quaternion_to_euler(q: list[float]) -> tuple[float, float, float]:
    """ZYX Euler angles of the body-to-world quaternion (w, x, y, z), same frames in and out."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


@kernel
def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """The body-to-world quaternion (w, x, y, z) of ZYX Euler angles, same frames in and out: the
    inverse of `quaternion_to_euler` (for |pitch| < pi/2). Compiled: kernels call it too."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


# --- normalised thrust (SET_ATTITUDE_TARGET.thrust) -------------------------------------------------
# PX4 and ArduPilot read an offboard thrust as a fraction of full thrust, with MPC_THR_HOVER of it
# hovering: the vehicle scales by its own hover thrust. The two functions are each other's inverse.


def normalised_to_thrust(norm: float, hover_norm: float, hover_thrust_n: float, thrust_max_n: float) -> float:
    """Collective thrust (N) of a normalised thrust, as the vehicle reads it (capped at full thrust);
    a negative or non-finite value comes back as it is, for the caller to refuse."""
    if not (math.isfinite(norm) and norm >= 0):
        return float(norm)
    return min(float(norm) / hover_norm * hover_thrust_n, thrust_max_n)


@kernel
def thrust_to_normalised(thrust_n: float, hover_norm: float, hover_thrust_n: float) -> float:
    """The normalised thrust (0..1) that asks for thrust_n from a vehicle hovering at hover_norm with
    hover_thrust_n (what the sender believes it weighs, times g). Compiled: kernels call it too."""
    return min(max(thrust_n / hover_thrust_n * hover_norm, 0.0), 1.0)


@kernel
def rotation_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """`rotation_body_to_world` of one attitude, compiled, for the kernels (Eq. 1)."""
    cf, sf = math.cos(roll), math.sin(roll)
    ct, st = math.cos(pitch), math.sin(pitch)
    cp, sp = math.cos(yaw), math.sin(yaw)
    # Element by element: numba builds np.array of nested lists through lists (about 210 ns a call
    # against 50 ns, trigonometry included: benchmarks/bench_small_arrays.py), and the formation law
    # calls this once per run and update.
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf
    R[1, 0], R[1, 1], R[1, 2] = sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf
    R[2, 0], R[2, 1], R[2, 2] = -st, ct * sf, ct * cf
    return R


# --- geodetic <-> local ---------------------------------------------------------------------------

EARTH_RADIUS_M = 6371000.0
"""The sphere of PX4's local projection (`map_projection`, azimuthal equidistant)."""


class GeoOrigin(NamedTuple):
    """The geodetic point of the local frame's origin: WGS84 latitude and longitude (deg) and the
    altitude above mean sea level (m) of local height 0."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


def ned_to_geodetic(pos_ned_m: ArrayLike, origin: GeoOrigin) -> tuple[float, float, float]:
    """A local NED position -> (latitude deg, longitude deg, altitude AMSL m), by PX4's azimuthal
    equidistant projection about the origin (the inverse of `geodetic_to_ned`)."""
    n, e, d = (float(v) for v in _vec3(pos_ned_m))
    lat0, lon0 = np.radians(origin.lat_deg), np.radians(origin.lon_deg)
    x, y = n / EARTH_RADIUS_M, e / EARTH_RADIUS_M
    c = float(np.hypot(x, y))
    if c == 0.0:
        return origin.lat_deg, origin.lon_deg, origin.alt_amsl_m - d
    sin_c, cos_c = np.sin(c), np.cos(c)
    lat = np.arcsin(cos_c * np.sin(lat0) + x * sin_c * np.cos(lat0) / c)
    lon = lon0 + np.arctan2(y * sin_c, c * np.cos(lat0) * cos_c - x * np.sin(lat0) * sin_c)
    return float(np.degrees(lat)), float(np.degrees(lon)), origin.alt_amsl_m - d


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_amsl_m: float, origin: GeoOrigin) -> FloatArray:
    """(latitude deg, longitude deg, altitude AMSL m) -> local NED position (m) about the origin."""
    lat0, lon0 = np.radians(origin.lat_deg), np.radians(origin.lon_deg)
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    cos_dlon = np.cos(lon - lon0)
    arg = np.clip(np.sin(lat0) * np.sin(lat) + np.cos(lat0) * np.cos(lat) * cos_dlon, -1.0, 1.0)
    c = np.arccos(arg)
    k = c / np.sin(c) if abs(c) > 0.0 else 1.0
    n = k * (np.cos(lat0) * np.sin(lat) - np.sin(lat0) * np.cos(lat) * cos_dlon) * EARTH_RADIUS_M
    e = k * np.cos(lat) * np.sin(lon - lon0) * EARTH_RADIUS_M
    return np.array([n, e, origin.alt_amsl_m - alt_amsl_m])
