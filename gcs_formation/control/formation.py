"""Formation geometry (SPEC 4, Eq. 5-8) and the follower's exact desired-velocity law (Eq. 24-26).

Follower i's distance to the leader in the leader's frame is L = R_L^T (P_L - P_F); positive L_d
puts the follower behind, to the right of and below the leader. The frame is the leader's full
attitude (the paper) or its yaw alone (`yaw_only`), whose angular velocity is (0, 0, psi_dot_L).
"""

from __future__ import annotations

import math

import numpy as np

from gcs_formation.control.kernels import cross, mat_t_vec, mat_t_vec_row, mat_vec, mat_vec_row
from mavlink_dialect.compiled import kernel
from mavlink_dialect.frames import rotation_zyx


@kernel
def euler_rates_into(eta: np.ndarray, omega_flu: np.ndarray, out: np.ndarray) -> None:
    """W(eta) omega (Eq. 2): Euler-angle rates from body rates, into out (3)."""
    sf, cf = math.sin(eta[0]), math.cos(eta[0])
    tt = math.tan(eta[1])
    ct = math.cos(eta[1])
    p, q, r = omega_flu[0], omega_flu[1], omega_flu[2]
    out[0] = p + sf * tt * q + cf * tt * r
    out[1] = cf * q - sf * r
    out[2] = (sf * q + cf * r) / ct


@kernel
def euler_rates(eta: np.ndarray, omega_flu: np.ndarray) -> np.ndarray:
    """`euler_rates_into` as a new array."""
    out = np.empty(3)
    euler_rates_into(eta, omega_flu, out)
    return out


@kernel
def leader_frame(eta_L: np.ndarray, omega_L_flu: np.ndarray, yaw_only: bool) -> tuple[np.ndarray, np.ndarray]:
    """Rotation of the formation frame and its angular velocity expressed in that frame."""
    if yaw_only:
        return rotation_zyx(0.0, 0.0, eta_L[2]), np.array([0.0, 0.0, euler_rates(eta_L, omega_L_flu)[2]])
    return rotation_zyx(eta_L[0], eta_L[1], eta_L[2]), omega_L_flu.copy()


@kernel
def formation_distance_into(pos_L: np.ndarray, R_L: np.ndarray, pos_F: np.ndarray, out: np.ndarray) -> None:
    """L = R_L^T (P_L - P_F), into out (3)."""
    d0, d1, d2 = pos_L[0] - pos_F[0], pos_L[1] - pos_F[1], pos_L[2] - pos_F[2]
    for i in range(3):
        out[i] = mat_t_vec_row(R_L, i, d0, d1, d2)  # without the difference's array


@kernel
def formation_distance(pos_L: np.ndarray, R_L: np.ndarray, pos_F: np.ndarray) -> np.ndarray:
    """`formation_distance_into` as a new array."""
    out = np.empty(3)
    formation_distance_into(pos_L, R_L, pos_F, out)
    return out


@kernel
def lift_above_ground(pos_L: np.ndarray, vel_L: np.ndarray, R_L: np.ndarray, w_L: np.ndarray,
                      L_d: np.ndarray, dL_d: np.ndarray, floor_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, bool]:
    """Replace a desired point below floor_m (the ground, z = 0, by default) by its projection on
    z = floor_m, with the L_d and dL_d/dt that describe the lifted point, so that the V_F,d law keeps
    its exact form (SPEC 5a)."""
    # The height first, as mat_vec's row 2 rounds it: a point above the floor (every period but near
    # the ground) costs no array.
    if pos_L[2] - mat_vec_row(R_L, 2, L_d[0], L_d[1], L_d[2]) >= floor_m:
        return L_d, dL_d, False
    pos_d = pos_L - mat_vec(R_L, L_d)
    vel_d = vel_L - mat_vec(R_L, cross(w_L, L_d) + dL_d)
    pos_d[2] = floor_m
    vel_d[2] = 0.0
    L_new = mat_t_vec(R_L, pos_L - pos_d)
    dL_new = -cross(w_L, L_new) + mat_t_vec(R_L, vel_L - vel_d)
    return L_new, dL_new, True


@kernel
def follower_desired_velocity_into(vel_L: np.ndarray, R_L: np.ndarray, w_L: np.ndarray, L: np.ndarray,
                                   correction: np.ndarray, dL_d: np.ndarray, out: np.ndarray) -> None:
    """V_F,d = V_L + R_L (K e + K0 I_e - dL_d/dt - w_L x L), with correction = K e + K0 I_e
    (already limited) in the leader frame: then de/dt = -K e - K0 I_e exactly. Into out (3)."""
    # mat_vec(R_L, correction - dL_d - cross(w_L, L)) added to vel_L, with the same roundings, in place.
    c0 = correction[0] - dL_d[0] - (w_L[1] * L[2] - w_L[2] * L[1])
    c1 = correction[1] - dL_d[1] - (w_L[2] * L[0] - w_L[0] * L[2])
    c2 = correction[2] - dL_d[2] - (w_L[0] * L[1] - w_L[1] * L[0])
    for i in range(3):
        out[i] = vel_L[i] + mat_vec_row(R_L, i, c0, c1, c2)


@kernel
def follower_desired_velocity(vel_L: np.ndarray, R_L: np.ndarray, w_L: np.ndarray, L: np.ndarray,
                              correction: np.ndarray, dL_d: np.ndarray) -> np.ndarray:
    """`follower_desired_velocity_into` as a new array."""
    out = np.empty(3)
    follower_desired_velocity_into(vel_L, R_L, w_L, L, correction, dL_d, out)
    return out


def desired_follower_position(pos_L: np.ndarray, eta_L: np.ndarray, L_d: np.ndarray,
                              yaw_only: bool = False) -> np.ndarray:
    """Where the formation puts a follower: P_L - R_L L_d (before any ground lift)."""
    R, _ = leader_frame(np.asarray(eta_L, float), np.zeros(3), yaw_only)
    return np.asarray(pos_L, float) - R @ np.asarray(L_d, float)
