"""Telemetry frames for a whole fleet (ATTITUDE, LOCAL_POSITION_NED, SKEIN_GROUND_TRUTH), built in one
compiled call from the plant's state, converted to NED/FRD by `mavlink_dialect.frames`' column maps."""

from __future__ import annotations

import numpy as np

from mavlink_dialect import fastcodec as fc
from mavlink_dialect import kernels, mavlink
from mavlink_dialect.compiled import kernel
from mavlink_dialect.frames import (
    BODY_FLU_FRD,
    EULER_ENU_NED,
    WORLD_ENU_NED,
    SignedAxes,
    column_map,
    convert_component,
)
from sitl_plant.physics.dynamics import EUL, OMG, POS, ROT, VEL, frame_outputs
from sitl_plant.physics.plant import T_ACCEL, T_EULER_ACCEL, T_FORCE_AERO, T_TORQUE_AERO, Plant
from sitl_plant.wire.values import FLT_MAX, U32_MAX, Payload

_ATT = mavlink.MAVLink_attitude_message

_LPN = mavlink.MAVLink_local_position_ned_message

_GT = mavlink.MAVLink_skein_ground_truth_message

ATT_LAYOUT = fc.MessageLayout.of(_ATT)

LPN_LAYOUT = fc.MessageLayout.of(_LPN)

GT_LAYOUT = fc.MessageLayout.of(_GT)

_N_FLOATS = 35
"""Float fields of one frame, in wire order: ATTITUDE 6, LOCAL_POSITION_NED 6, SKEIN_GROUND_TRUTH 23."""


def _check_layouts() -> None:
    """`fleet_frames` writes the float fields as one block per message: the wire order it assumes."""
    att = ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
    lpn = ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz")
    gt = ("time_usec", "wind_ned", "force_aero_ned", "torque_aero_frd", "rotor_speed", "accel_ned", "euler_accel",
          "thrust_applied", "torque_applied_frd", "saturated_rotors", "on_ground")
    for layout, names, size in ((ATT_LAYOUT, att, 28), (LPN_LAYOUT, lpn, 28), (GT_LAYOUT, gt, 102)):
        if layout.dtype.names != names or layout.dtype.itemsize != size:
            raise ImportError(f"{layout.name}: wire layout changed, update sitl_plant.wire.telemetry.fleet_frames")


_check_layouts()


class FleetFrames:
    """The telemetry frame of every vehicle at one sim time, as MAVLink payload records (row = vehicle)
    over one block (`kernels.pack_payloads`' layout: all ATTITUDEs, then all LOCAL_POSITION_NEDs,
    then all SKEIN_GROUND_TRUTHs): packed for all unsigned links at once (`pack`), or as payloads for
    one (`payloads`: signed links, re-sends)."""

    def __init__(self, t_us: int, block: np.ndarray, n: int) -> None:
        self.t_us, self.block, self.n = t_us, block, n

    @property
    def att(self) -> np.ndarray:
        return self.block[:self.n * ATT_SIZE].view(ATT_LAYOUT.dtype)

    @property
    def lpn(self) -> np.ndarray:
        return self.block[self.n * ATT_SIZE:self.n * (ATT_SIZE + LPN_SIZE)].view(LPN_LAYOUT.dtype)

    @property
    def gt(self) -> np.ndarray:
        return self.block[self.n * (ATT_SIZE + LPN_SIZE):].view(GT_LAYOUT.dtype)

    def payloads(self, i: int) -> list[Payload]:
        """Vehicle i's frame as payloads (signed links, re-sends: the records viewed only then)."""
        return [(_ATT.id, _ATT.crc_extra, self.att[i].tobytes()), (_LPN.id, _LPN.crc_extra, self.lpn[i].tobytes()),
                (_GT.id, _GT.crc_extra, self.gt[i].tobytes())]

    def pack(self, seq: np.ndarray, sysid: np.ndarray, compid: np.ndarray) -> tuple[bytes, np.ndarray]:
        """Every vehicle's frame as one datagram (buffer, offsets), from seq (uint8, advanced in place),
        sysid and compid (uint8, one per vehicle)."""
        out, offsets = kernels.pack_payloads(self.block, _FRAME_META, seq, sysid, compid)
        return out.tobytes(), offsets


ATT_SIZE, LPN_SIZE, GT_SIZE = (lay.dtype.itemsize for lay in (ATT_LAYOUT, LPN_LAYOUT, GT_LAYOUT))

_FRAME_META = np.array([(lay.dtype.itemsize, lay.msgid, lay.crc_extra) for lay in (ATT_LAYOUT, LPN_LAYOUT,
                                                                                   GT_LAYOUT)], np.int64)


def _frame_columns() -> np.ndarray:
    """Per float of a frame (`_N_FLOATS`, wire order): (source, column, sign, wrapped) with source
    0 state, 1 truth, 2 applied wrench, 3 wind, and the conversion of `mavlink_dialect.frames`."""
    def of(src: int, first: int, axes: SignedAxes, euler: bool = False) -> list[tuple[int, int, float, bool]]:
        return [(src, *c) for c in column_map(axes, first, euler)]
    cols = [*of(0, EUL, EULER_ENU_NED, euler=True), *of(0, OMG, BODY_FLU_FRD),  # ATTITUDE
            *of(0, POS, WORLD_ENU_NED), *of(0, VEL, WORLD_ENU_NED),  # LOCAL_POSITION_NED
            # SKEIN_GROUND_TRUTH: wind, aero force, aero torque, rotors, accel, Euler accel, thrust, torque
            *of(3, 0, WORLD_ENU_NED), *of(1, T_FORCE_AERO, WORLD_ENU_NED), *of(1, T_TORQUE_AERO, BODY_FLU_FRD),
            *[(0, ROT + i, 1.0, False) for i in range(4)], *of(1, T_ACCEL, WORLD_ENU_NED),
            *of(1, T_EULER_ACCEL, EULER_ENU_NED), (2, 0, 1.0, False), *of(2, 1, BODY_FLU_FRD)]
    if len(cols) != _N_FLOATS:
        raise ImportError("fleet_frames: the frame's float columns disagree with _N_FLOATS")
    return np.array(cols, np.float64)


_COLUMNS = _frame_columns()

_ATT_F0 = ATT_LAYOUT.dtype.fields["roll"][1]

_LPN_F0 = LPN_LAYOUT.dtype.fields["x"][1]

_GT_F0 = GT_LAYOUT.dtype.fields["wind_ned"][1]

_GT_SAT = GT_LAYOUT.dtype.fields["saturated_rotors"][1]

_GT_GROUND = GT_LAYOUT.dtype.fields["on_ground"][1]


@kernel
def _frames_kernel(S, rotor_cmd, wind, P, t_us, columns):  # type: ignore[no-untyped-def]
    """The payload block of every vehicle's three messages (`FleetFrames`)."""
    truth, applied, saturated, resting = frame_outputs(S, rotor_cmd, wind, P)
    n = S.shape[0]
    block = np.empty(n * (ATT_SIZE + LPN_SIZE + GT_SIZE), np.uint8)
    att = block[:n * ATT_SIZE].reshape(n, ATT_SIZE)
    lpn = block[n * ATT_SIZE:n * (ATT_SIZE + LPN_SIZE)].reshape(n, LPN_SIZE)
    gt = block[n * (ATT_SIZE + LPN_SIZE):].reshape(n, GT_SIZE)
    nf = columns.shape[0]
    F = np.empty((n, nf))
    for i in range(n):
        for j in range(nf):
            src, col, sign = int(columns[j, 0]), int(columns[j, 1]), columns[j, 2]
            x = S[i, col] if src == 0 else truth[i, col] if src == 1 else applied[i, col] if src == 2 else wind[i, col]
            F[i, j] = convert_component(x, sign, columns[j, 3] != 0.0)
    f32 = np.empty(n * nf, np.float32)
    clamp = False
    for k in range(n * nf):
        v = F.flat[k]
        f32[k] = np.float32(v)
        if np.isinf(f32[k]) and not np.isinf(v):
            clamp = True  # past float32's range: the whole fleet's values clamped, as struct's fallback
    if clamp:
        for k in range(n * nf):
            f32[k] = np.float32(min(max(F.flat[k], -FLT_MAX), FLT_MAX))
    b = f32.view(np.uint8)
    t_ms = (t_us // 1000) & U32_MAX
    for i in range(n):
        o = 4 * nf * i
        for q in range(4):
            att[i, q] = (t_ms >> (8 * q)) & 0xFF
            lpn[i, q] = (t_ms >> (8 * q)) & 0xFF
        for q in range(8):
            gt[i, q] = (t_us >> (8 * q)) & 0xFF
        for q in range(24):
            att[i, _ATT_F0 + q] = b[o + q]
            lpn[i, _LPN_F0 + q] = b[o + 24 + q]
        for q in range(4 * (nf - 12)):
            gt[i, _GT_F0 + q] = b[o + 48 + q]
        gt[i, _GT_SAT] = saturated[i]
        gt[i, _GT_GROUND] = 1 if resting[i] else 0
    return block


def fleet_frames(plant: Plant) -> FleetFrames:
    """Every vehicle's frame (ATTITUDE, LOCAL_POSITION_NED, SKEIN_GROUND_TRUTH, the last marking the
    frame's end) at the current simulated time, as records, in one compiled call: the conversions of
    `mavlink_dialect.frames`, and the float64 -> float32 cast struct's 'f' makes (past float32's range
    the whole fleet's values are clamped). `tests/frame_reference.py` packs the same bytes value by
    value. This is the lockstep hot path: one call costs what a few numpy calls do."""
    t_us = round(plant.steps * plant.physics_dt_s * 1e6)
    state = plant.state
    if plant.sensors is not None:  # the vehicles report what their sensors measure (`Plant.measured`)
        state = state.copy()
        state[:, :12] = plant.measured()
    block = _frames_kernel(state, plant.rotor_cmd, plant._wind_c(), plant.packed_params, t_us, _COLUMNS)
    return FleetFrames(t_us, block, plant.n)
