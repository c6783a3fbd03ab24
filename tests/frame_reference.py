"""The plant's telemetry frame packed value by value (struct, `mavlink_dialect.frames` functions):
the independent reference the compiled `sitl_plant.wire.telemetry.fleet_frames` is tested against, bit for bit."""

from __future__ import annotations

import numpy as np

from mavlink_dialect import mavlink
from mavlink_dialect.frames import (
    body_rates_flu_to_frd,
    enu_to_ned,
    euler_enu_to_ned,
    euler_rates_enu_to_ned,
    flu_to_frd,
)
from sitl_plant.physics.dynamics import EUL, OMG, POS, ROT, VEL
from sitl_plant.physics.plant import T_ACCEL, T_EULER_ACCEL, T_FORCE_AERO, T_TORQUE_AERO, Plant

Payload = tuple[int, int, bytes]
_ATT = mavlink.MAVLink_attitude_message
_LPN = mavlink.MAVLink_local_position_ned_message
_GT = mavlink.MAVLink_skein_ground_truth_message
_U32 = 0xFFFFFFFF
_FLT_MAX = float(np.finfo(np.float32).max)


def frame_payloads(plant: Plant) -> tuple[int, list[list[Payload]]]:
    """Frame time (us) and, per vehicle, the frame: ATTITUDE, LOCAL_POSITION_NED, SKEIN_GROUND_TRUTH
    (the last marks the frame's end), stamped with the current simulated time, packed value by value
    with struct from the `mavlink_dialect.frames` functions: the reference `fleet_frames` is tested
    against."""
    n = plant.n
    S = plant.state
    truth, applied, saturated, resting = plant.frame_outputs()
    world = enu_to_ned(np.concatenate([S[:, POS:POS + 3], S[:, VEL:VEL + 3], plant.wind_now,
                                       truth[:, T_FORCE_AERO:T_FORCE_AERO + 3],
                                       truth[:, T_ACCEL:T_ACCEL + 3]])).reshape(5, n * 3).tolist()
    body = flu_to_frd(np.concatenate([truth[:, T_TORQUE_AERO:T_TORQUE_AERO + 3],
                                      applied[:, 1:4]])).reshape(2, n * 3).tolist()
    eul = euler_enu_to_ned(S[:, EUL:EUL + 3]).ravel().tolist()
    rates = body_rates_flu_to_frd(S[:, OMG:OMG + 3]).ravel().tolist()
    eacc = euler_rates_enu_to_ned(truth[:, T_EULER_ACCEL:T_EULER_ACCEL + 3]).ravel().tolist()
    rotors = S[:, ROT:ROT + 4].ravel().tolist()
    t_us = round(plant.steps * plant.physics_dt_s * 1e6)
    cols = (*world, *body, eul, rates, eacc, rotors, applied[:, 0].tolist())
    flags = list(zip(saturated.tolist(), resting.tolist(), strict=True))
    try:
        return t_us, _pack_frames(n, t_us, cols, flags)
    except OverflowError:
        # Past float32's range the plant sends the largest float32 (the whole fleet's values clamped).
        clamped = tuple([min(max(v, -_FLT_MAX), _FLT_MAX) for v in col] for col in cols)
        return t_us, _pack_frames(n, t_us, clamped, flags)


def _pack_frames(n: int, t_us: int, cols: tuple[list[float], ...], flags: list[tuple[int, bool]]
                 ) -> list[list[Payload]]:
    pos, vel, wind, force, acc, tau_aero, tau_app, eul, rates, eacc, rotors, thrust = cols
    t_ms = (t_us // 1000) & _U32
    att, lpn, gt = _ATT.unpacker.pack, _LPN.unpacker.pack, _GT.unpacker.pack
    out = []
    for i in range(n):
        a, b = 3 * i, 3 * i + 3
        out.append([
            (_ATT.id, _ATT.crc_extra, att(t_ms, *eul[a:b], *rates[a:b])),
            (_LPN.id, _LPN.crc_extra, lpn(t_ms, *pos[a:b], *vel[a:b])),
            (_GT.id, _GT.crc_extra, gt(t_us, *wind[a:b], *force[a:b], *tau_aero[a:b], *rotors[4 * i:4 * i + 4],
                                       *acc[a:b], *eacc[a:b], thrust[i], *tau_app[a:b], *flags[i])),
        ])
    return out
