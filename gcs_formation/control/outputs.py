"""The layouts every controller shares: per-vehicle memory (M_*) and output (O_*) rows.

The output row is what the station sends and records (thrust, torque FLU, the estimator states, the
nominal accelerations, the desired velocity, attitude references, saturation and rest flags, the
position loop's error, the yaw and rate references); the memory row holds integrators, filters and estimator states."""

from __future__ import annotations

# Memory layout (per vehicle). Filters take two slots (y, y') per scalar signal.
M_IPOS, M_IVEL, M_IATT, M_IRATE = 0, 3, 6, 9

M_FVD, M_FSIN, M_FRATE = 12, 18, 22

M_XI = 28  # xi1 (6) then xi2 (6); channels x, y, z, roll, pitch, yaw

M_THRUST, M_TAU, M_OMR = 40, 41, 44

M_INIT, M_CUT, M_TILTSAT, M_THRSAT, M_RATESAT, M_VCSAT = 45, 46, 47, 48, 49, 50

N_MEM = 56

# Output layout (per vehicle).
O_THRUST, O_TAU, O_XI1, O_XI2, O_FBAR, O_VD, O_SIN_D, O_SAT, O_REST, O_E = 0, 1, 4, 10, 16, 22, 25, 27, 28, 29

O_PSI_D, O_RATE_D = 32, 33
"""The yaw the attitude loop follows (rad, ENU) and the desired Euler rates (rad/s) it asked the rate
loop for: with sin(phi_d), sin(theta_d) and the thrust, what an attitude or rate command sends to a
vehicle that closes its own inner loop (`control.setpoints`). Backstepping only; zeros for `pid`."""

N_OUT = 36
