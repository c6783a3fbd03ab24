"""One MAVLink 2 endpoint per vehicle: UDP socket, robust parsing, dispatch, telemetry, parameters.

The wire is NED/FRD (MAVLink); the vehicle is ENU/FLU; every conversion goes through
`mavlink_dialect.frames`. Addressing works like MAVLink's udpin: the vehicle answers whoever sent the
last valid frame to its port, and can also push everything to a fixed `out` address.

Parsing is per datagram (a MAVLink frame never spans UDP datagrams): frames are cut out by their
magic byte and length and decoded by the generated `mavlink.MAVLink`; garbage, bad CRCs, truncated
frames and unknown incompatibility flags count as bad frames (a contiguous bad stretch once) and
never raise. Only datagrams with at least one valid frame change the reply address, and a datagram's
messages are handled before the next datagram is read, so answers go to whoever asked.

Signing (a key configured): every frame sent is signed, and every valid frame received must pass
`mavlink_dialect.signing.LinkSigning.verify`; unsigned, wrongly signed and replayed frames are
refused, counted and reported (rate-limited STATUSTEXT), and never change the reply address.

Loss injection (`loss_rate` > 0, for fault tests): each datagram received or sent is dropped with
that probability, from seeded generators per vehicle and direction.
"""

from __future__ import annotations

import math
import random
import socket
import struct
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from mavlink_dialect import fastcodec as fc
from mavlink_dialect import mavlink
from mavlink_dialect.frames import (
    BODY_FLU_FRD,
    EULER_ENU_NED,
    WORLD_ENU_NED,
    SignedAxes,
    body_rates_frd_to_flu,
    column_map,
    convert_component,
    euler_enu_to_ned,
    euler_ned_to_enu,
    frd_to_flu,
)
from mavlink_dialect.signing import IFLAG_SIGNED, LinkSigning, Verdict
from sitl_plant.autopilot import (
    PARAM_INDEX,
    PARAMS,
    SEV_CRITICAL,
    SEV_NOTICE,
    SEV_WARNING,
    AttitudeSetpoint,
    Autopilot,
    CommandResult,
    VehicleStatus,
)
from sitl_plant.config import VehicleConfig
from sitl_plant.dynamics import EUL, OMG, POS, ROT, VEL, frame_outputs
from sitl_plant.plant import T_ACCEL, T_EULER_ACCEL, T_FORCE_AERO, T_TORQUE_AERO, Plant

Address = tuple[str, int]
Message = Any  # a pymavlink MAVLink_message; the generated module is not typed usefully

_MAX_DATAGRAM = 65535
_MAX_RESYNC = 32
"""Failed frame starts tried per datagram before the rest of it is dropped."""
_RECEIVE_BUDGET_S = 0.002
"""Wall time one receive call may spend before it yields to the loop (floods)."""
_STATUS_OF = {VehicleStatus.STANDBY: mavlink.MAV_STATE_STANDBY, VehicleStatus.ACTIVE: mavlink.MAV_STATE_ACTIVE,
              VehicleStatus.CRITICAL: mavlink.MAV_STATE_CRITICAL,
              VehicleStatus.EMERGENCY: mavlink.MAV_STATE_EMERGENCY}
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
_U16, _U32 = 0xFFFF, 0xFFFFFFFF
_FLT_MAX = float(np.finfo(np.float32).max)


def _f32(v: float) -> float:
    """A finite value as the wire's float32 can carry it (beyond its range: the largest float32)."""
    return min(max(float(v), -_FLT_MAX), _FLT_MAX)


@dataclass
class LinkStats:
    """Receiver counters, cumulative since start. The SKEIN_LINK_STATS fields have its field names;
    stale lockstep commands (also counted as refused), datagrams read and internal errors are local."""

    rx_frames: int = 0
    bad_frames: int = 0
    wrong_target: int = 0
    bad_values: int = 0
    saturated_commands: int = 0
    refused_commands: int = 0
    unknown_messages: int = 0
    unsigned_frames: int = 0
    bad_signatures: int = 0
    replayed_frames: int = 0
    injected_losses: int = 0
    stale_commands: int = 0
    rx_datagrams: int = 0
    """Datagrams read from the socket, before loss injection."""
    internal_errors: int = 0
    """Messages whose handler raised (a bug: reported, with its traceback on stderr once per type)."""


_STATS_FIELDS = mavlink.MAVLink_skein_link_stats_message.fieldnames[1:]
_REFUSAL_COUNTER = {Verdict.UNSIGNED: "unsigned_frames", Verdict.BAD_SIGNATURE: "bad_signatures",
                    Verdict.REPLAYED: "replayed_frames"}


class LossInjector:
    """Drops datagrams with probability `rate`, reproducibly per (seed, system id, direction)."""

    def __init__(self, rate: float, seed: int, sysid: int) -> None:
        self.rate = rate
        self._rx = random.Random(f"skein-loss:{seed}:{sysid}:rx")
        self._tx = random.Random(f"skein-loss:{seed}:{sysid}:tx")

    def drop_rx(self) -> bool:
        return self._rx.random() < self.rate

    def drop_tx(self) -> bool:
        return self._tx.random() < self.rate


class ReportLimiter:
    """STATUSTEXT for recurring problems: the first of a kind at once, then at most one summary per
    `interval_s` per kind, with the count of what it stands for."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._pending: dict[str, tuple[int, str, int]] = {}

    def report(self, kind: str, severity: int, text: str, now: float) -> tuple[int, str] | None:
        if now - self._last.get(kind, -math.inf) >= self.interval_s and kind not in self._pending:
            self._last[kind] = now
            return severity, text
        _, _, n = self._pending.get(kind, (severity, text, 0))
        self._pending[kind] = (severity, text, n + 1)
        return None

    def flush(self, now: float) -> list[tuple[int, str]]:
        out = []
        for kind, (sev, text, n) in list(self._pending.items()):
            if now - self._last.get(kind, -math.inf) >= self.interval_s:
                del self._pending[kind]
                self._last[kind] = now
                out.append((sev, f"x{n} {text}"))
        return out


_REFUSAL_LABEL = {Verdict.UNSIGNED: "unsigned", Verdict.BAD_SIGNATURE: "bad sig", Verdict.REPLAYED: "replayed"}


class RefusalReport:
    """STATUSTEXT for frames refused by signing: at most one per `interval_s`. A lone refusal names
    the message and its sender; more are summed up by reason."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self.interval_s = interval_s
        self.pending: dict[Verdict, int] = {}
        self._first: tuple[Verdict, str] | None = None
        self._last = -math.inf

    def add(self, verdict: Verdict, msg: Message) -> None:
        if not self.pending:
            self._first = verdict, f"{msg.get_type()} from {msg.get_srcSystem()}"
        self.pending[verdict] = self.pending.get(verdict, 0) + 1

    def text(self, now: float) -> str | None:
        """The report due now, if any (then pending is cleared)."""
        if not self.pending or now - self._last < self.interval_s:
            return None
        self._last = now
        if sum(self.pending.values()) == 1 and self._first is not None:
            verdict, what = self._first
            text = f"refused {_REFUSAL_LABEL[verdict]} {what}"
        else:
            text = "refused " + ", ".join(f"{n} {_REFUSAL_LABEL[v]}" for v, n in self.pending.items())
        self.pending.clear()
        return text


def quaternion_to_euler(q: list[float]) -> tuple[float, float, float]:
    """ZYX Euler angles of the body-to-world quaternion (w, x, y, z), same frames in and out."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


Payload = tuple[int, int, bytes]
"""A message ready for the header: (msgid, crc_extra, payload in wire order)."""

_ATT = mavlink.MAVLink_attitude_message
_LPN = mavlink.MAVLink_local_position_ned_message
_GT = mavlink.MAVLink_skein_ground_truth_message
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


_ATT_LAYOUT = fc.MessageLayout.of(_ATT)
_LPN_LAYOUT = fc.MessageLayout.of(_LPN)
_GT_LAYOUT = fc.MessageLayout.of(_GT)
_N_FLOATS = 35
"""Float fields of one frame, in wire order: ATTITUDE 6, LOCAL_POSITION_NED 6, SKEIN_GROUND_TRUTH 23."""


def _check_layouts() -> None:
    """`fleet_frames` writes the float fields as one block per message: the wire order it assumes."""
    att = ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
    lpn = ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz")
    gt = ("time_usec", "wind_ned", "force_aero_ned", "torque_aero_frd", "rotor_speed", "accel_ned", "euler_accel",
          "thrust_applied", "torque_applied_frd", "saturated_rotors", "on_ground")
    for layout, names, size in ((_ATT_LAYOUT, att, 28), (_LPN_LAYOUT, lpn, 28), (_GT_LAYOUT, gt, 102)):
        if layout.dtype.names != names or layout.dtype.itemsize != size:
            raise ImportError(f"{layout.name}: wire layout changed, update sitl_plant.link.fleet_frames")


_check_layouts()


class FleetFrames:
    """The telemetry frame of every vehicle at one sim time, as MAVLink payload records (row = vehicle)
    over one block (`fastcodec.pack_payloads`' layout: all ATTITUDEs, then all LOCAL_POSITION_NEDs,
    then all SKEIN_GROUND_TRUTHs): packed for all unsigned links at once (`pack`), or as payloads for
    one (`payloads`: signed links, re-sends)."""

    def __init__(self, t_us: int, block: np.ndarray, n: int) -> None:
        self.t_us, self.block = t_us, block
        a, b = n * _ATT_SIZE, n * (_ATT_SIZE + _LPN_SIZE)
        self.att = block[:a].view(_ATT_LAYOUT.dtype)
        self.lpn = block[a:b].view(_LPN_LAYOUT.dtype)
        self.gt = block[b:].view(_GT_LAYOUT.dtype)

    def payloads(self, i: int) -> list[Payload]:
        return [(_ATT.id, _ATT.crc_extra, self.att[i].tobytes()), (_LPN.id, _LPN.crc_extra, self.lpn[i].tobytes()),
                (_GT.id, _GT.crc_extra, self.gt[i].tobytes())]

    def pack(self, seq: np.ndarray, sysid: np.ndarray, compid: np.ndarray) -> tuple[bytes, np.ndarray]:
        """Every vehicle's frame as one datagram (buffer, offsets), from seq (uint8, advanced in place),
        sysid and compid (uint8, one per vehicle)."""
        out, offsets = fc.pack_payloads(self.block, _FRAME_META, seq, sysid, compid)
        return out.tobytes(), offsets


_ATT_SIZE, _LPN_SIZE, _GT_SIZE = (lay.dtype.itemsize for lay in (_ATT_LAYOUT, _LPN_LAYOUT, _GT_LAYOUT))
_FRAME_META = np.array([(lay.dtype.itemsize, lay.msgid, lay.crc_extra) for lay in (_ATT_LAYOUT, _LPN_LAYOUT,
                                                                                   _GT_LAYOUT)], np.int64)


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
_ATT_F0 = _ATT_LAYOUT.dtype.fields["roll"][1]
_LPN_F0 = _LPN_LAYOUT.dtype.fields["x"][1]
_GT_F0 = _GT_LAYOUT.dtype.fields["wind_ned"][1]
_GT_SAT = _GT_LAYOUT.dtype.fields["saturated_rotors"][1]
_GT_GROUND = _GT_LAYOUT.dtype.fields["on_ground"][1]


@njit(cache=True)
def _frames_kernel(S, rotor_cmd, wind, P, t_us, columns):  # type: ignore[no-untyped-def]
    """The payload block of every vehicle's three messages (`FleetFrames`)."""
    truth, applied, saturated, resting = frame_outputs(S, rotor_cmd, wind, P)
    n = S.shape[0]
    block = np.empty(n * (_ATT_SIZE + _LPN_SIZE + _GT_SIZE), np.uint8)
    att = block[:n * _ATT_SIZE].reshape(n, _ATT_SIZE)
    lpn = block[n * _ATT_SIZE:n * (_ATT_SIZE + _LPN_SIZE)].reshape(n, _LPN_SIZE)
    gt = block[n * (_ATT_SIZE + _LPN_SIZE):].reshape(n, _GT_SIZE)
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
            f32[k] = np.float32(min(max(F.flat[k], -_FLT_MAX), _FLT_MAX))
    b = f32.view(np.uint8)
    t_ms = (t_us // 1000) & _U32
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
    block = _frames_kernel(plant.state, plant.rotor_cmd, plant._wind_c(), plant.packed_params, t_us, _COLUMNS)
    return FleetFrames(t_us, block, plant.n)


_TTT = mavlink.MAVLink_thrust_torque_target_message
_SAT = mavlink.MAVLink_set_attitude_target_message
_TTT_ID, _SAT_ID = _TTT.id, _SAT.id
_TTT_LAYOUT = fc.MessageLayout.of(_TTT)
_SAT_LAYOUT = fc.MessageLayout.of(_SAT)
_COMMANDS = fc.KnownMessages.of([_TTT, _SAT])
_COMMAND_NAMES = {_TTT_ID: _TTT.msgname, _SAT_ID: _SAT.msgname}


class FastCommand:
    """A THRUST_TORQUE_TARGET or SET_ATTITUDE_TARGET decoded by `decode_commands`: the fields the
    handlers read, with pymavlink's values (float32 -> float, arrays as lists); the wrench torque is
    already in FLU (`torque_flu`, as `_on_wrench` converts it)."""

    __slots__ = ("body_pitch_rate", "body_roll_rate", "body_yaw_rate", "msgid", "premixed", "q", "target_system",
                 "thrust", "time_boot_ms", "time_usec", "torque_flu", "type_mask")

    def __init__(self) -> None:
        self.premixed: tuple[bool, np.ndarray, int] | None = None
        """A wrench's `Autopilot.command_wrench` premixed argument, when the batch's owner computed it."""

    def get_type(self) -> str:
        return _COMMAND_NAMES[self.msgid]


@dataclass
class CommandBatch:
    """What `decode_commands` made of a batch of datagrams."""

    per_datagram: list[list[FastCommand] | None]
    """Per datagram: its commands, in order, or None when it is not only good commands (`Link.decode`)."""
    wrenches: list[FastCommand]
    """The THRUST_TORQUE_TARGETs of those datagrams, in buffer order; row j of the arrays below."""
    datagram: np.ndarray
    thrust: np.ndarray
    torque_flu: np.ndarray
    vehicle: np.ndarray
    """Per wrench, the index of the vehicle it is for (`decode_commands`' owner and index_of)."""


_TTT_OFF = np.array([_TTT_LAYOUT.dtype.fields[f][1] for f in ("time_usec", "thrust", "torque", "target_system")],
                    np.int64)
_FLU = np.array(column_map(BODY_FLU_FRD, 0), np.float64)
"""THRUST_TORQUE_TARGET's torque (FRD) -> FLU."""


@njit(cache=True)
def _command_kernel(buf, bounds, ids, crc_extra, max_failures, ttt_id, sat_id, off, flu, owner, index_of):  # type: ignore[no-untyped-def]
    """The scan of the datagrams buf[bounds[d]:bounds[d + 1]], and of it: per datagram, whether it goes
    to `Link.decode` (anything but good unsigned commands, or nothing at all); the rows of the others'
    attitude targets and of all their commands in order; their wrenches (row, time_usec, target
    system, thrust N, torque FLU, datagram, and the vehicle each is for: its target's index when
    index_of has one, else its datagram's owner); and the scan's table."""
    t = fc.scan_table(buf, bounds, ids, crc_extra, max_failures)
    n, nd = t.size, bounds.size - 1
    slow = np.zeros(nd, np.bool_)
    seen = np.zeros(nd, np.bool_)
    for r in range(n):
        d = t[r].datagram
        seen[d] = True
        if not (t[r].ok and not t[r].signed and (t[r].msgid == ttt_id or t[r].msgid == sat_id)):
            slow[d] = True
    for d in range(nd):
        slow[d] |= not seen[d]
    rows_w = np.empty(n, np.int64)
    rows_s = np.empty(n, np.int64)
    rows = np.empty(n, np.int64)
    nw = ns = k = 0
    for r in range(n):
        if not slow[t[r].datagram]:
            rows[k] = r
            k += 1
            if t[r].msgid == ttt_id:
                rows_w[nw] = r
                nw += 1
            else:
                rows_s[ns] = r
                ns += 1
    time_usec = np.empty(nw, np.int64)
    target = np.empty(nw, np.int64)
    thrust = np.empty(nw)
    torque = np.empty((nw, 3))
    datagram = np.empty(nw, np.int64)
    vehicle = np.empty(nw, np.int64)
    frd = np.empty(3)
    for j in range(nw):
        r = rows_w[j]
        s = t[r].start
        time_usec[j] = fc.payload_uint(buf, s, off[0], 8)
        thrust[j] = fc.payload_f32(buf, s, off[1])
        for q in range(3):
            frd[q] = fc.payload_f32(buf, s, off[2] + 4 * q)
        for q in range(3):
            torque[j, q] = convert_component(frd[int(flu[q, 0])], flu[q, 1], flu[q, 2] != 0.0)
        target[j] = fc.payload_uint(buf, s, off[3], 1)
        datagram[j] = t[r].datagram
        routed = index_of[target[j]]
        vehicle[j] = routed if routed >= 0 else owner[datagram[j]]
    return slow, rows_w[:nw], rows_s[:ns], rows[:k], time_usec, target, thrust, torque, datagram, vehicle, t


_NO_ROUTES = np.full(256, -1, np.int64)


def decode_commands(datagrams: list[bytes], owner: np.ndarray | None = None,
                    index_of: np.ndarray | None = None) -> CommandBatch:
    """Per datagram (received on unsigned links), its commands when it holds nothing but good unsigned
    MAVLink 2 THRUST_TORQUE_TARGET / SET_ATTITUDE_TARGET frames, else None (for `Link.decode`, which
    counts what is wrong with it). One compiled call (scan, plan, wrenches) for the whole batch.
    `owner`: per datagram, the index of the vehicle that received it; `index_of`: system id -> index
    of the vehicle it routes to (-1: none); they give each wrench's `CommandBatch.vehicle`."""
    buf, offsets = fc.join_datagrams(datagrams)
    a = np.frombuffer(buf, np.uint8)
    own = owner if owner is not None else np.zeros(len(datagrams), np.int64)
    slow, rows_w, rows_s, rows, time_usec, target, thrust_w, torque, datagram_w, vehicle, t = _command_kernel(
        a, offsets, _COMMANDS.ids, _COMMANDS.crc_extra, fc.MAX_FAILURES, _TTT_ID, _SAT_ID, _TTT_OFF, _FLU, own,
        index_of if index_of is not None else _NO_ROUTES)
    out: list[list[FastCommand] | None] = [None if x else [] for x in slow.tolist()]
    by_row: dict[int, FastCommand] = {}
    wrenches: list[FastCommand] = []
    for k, (r, ts, tgt, thrust) in enumerate(zip(rows_w.tolist(), time_usec.tolist(), target.tolist(),
                                                 thrust_w.tolist(), strict=True)):
        c = FastCommand()
        c.msgid, c.target_system, c.time_usec, c.thrust, c.torque_flu = _TTT_ID, tgt, ts, thrust, torque[k]
        by_row[r] = c
        wrenches.append(c)
    if rows_s.size:
        rec = fc.extract(buf, fc.FrameIndex(t), rows_s, _SAT_LAYOUT)
        for r, tb, tgt, mask, q, rr, pr, yr, thrust in zip(
                rows_s.tolist(), rec["time_boot_ms"].tolist(), rec["target_system"].tolist(), rec["type_mask"].tolist(),
                rec["q"].tolist(), rec["body_roll_rate"].tolist(), rec["body_pitch_rate"].tolist(),
                rec["body_yaw_rate"].tolist(), rec["thrust"].tolist(), strict=True):
            c = FastCommand()
            c.msgid, c.target_system, c.time_boot_ms, c.type_mask, c.q = _SAT_ID, tgt, tb, mask, q
            c.body_roll_rate, c.body_pitch_rate, c.body_yaw_rate, c.thrust = rr, pr, yr, thrust
            by_row[r] = c
    if len(out) == 1:
        if out[0] is not None:
            out[0] += [by_row[r] for r in rows.tolist()]
    else:
        for r, d in zip(rows.tolist(), t["datagram"][rows].tolist(), strict=True):
            out[d].append(by_row[r])  # type: ignore[union-attr]
    return CommandBatch(out, wrenches, datagram_w, thrust_w, torque, vehicle)


class Link:
    """A UDP socket speaking MAVLink 2 for one system id: parse datagrams, pack and send; signed
    when `signing` is given, lossy when `loss` is."""

    def __init__(self, host: str, port: int, out: Address | None, sysid: int, compid: int,
                 stats: LinkStats, signing: LinkSigning | None = None, loss: LossInjector | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.sock.bind((host, port))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self.address: Address = self.sock.getsockname()
        self.out = out
        self.peer: Address | None = None
        self.stats = stats
        self.signing = signing
        self.loss = loss
        # The decoder never holds the key: signatures are judged by `signing.verify` (its order of
        # checks and its counters), not by pymavlink's check_signature.
        self.mav = mavlink.MAVLink(None, sysid, compid)
        self.mav.robust_parsing = True
        self.tx = self.mav
        """Packs what is sent (sequence numbers, system id; signs when signing is on)."""
        if signing is not None:
            self.tx = mavlink.MAVLink(None, sysid, compid)
            signing.attach(self.tx)

    def close(self) -> None:
        self.sock.close()

    def receive(self, max_datagrams: int) -> Iterator[tuple[Address, bytes]]:
        """Up to max_datagrams waiting datagrams (source, bytes). Bounded in count and in wall time,
        the caller's handling included, so a flood cannot stall the loop."""
        deadline = time.monotonic() + _RECEIVE_BUDGET_S
        stats, loss = self.stats, self.loss
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable reported on a later recv: not ours to fix
                continue
            stats.rx_datagrams += 1
            if loss is not None and loss.drop_rx():
                stats.injected_losses += 1
                continue
            yield addr, data
            if time.monotonic() > deadline:
                return

    def read(self, max_datagrams: int) -> list[tuple[Address, bytes]]:
        """Up to max_datagrams waiting datagrams (source, bytes), read now and handled by the caller
        (a batch of many links: `Server`). Counted and loss-injected as `receive`."""
        out = []
        stats, loss, sock = self.stats, self.loss, self.sock
        for _ in range(max_datagrams):
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # as in `receive`
                continue
            stats.rx_datagrams += 1
            if loss is not None and loss.drop_rx():
                stats.injected_losses += 1
                continue
            out.append((addr, data))
        return out

    def send_packed(self, frame: bytes | memoryview) -> None:
        """Send bytes already packed for this link (unsigned; sequence numbers accounted by the caller)."""
        dest = self.destinations()
        if dest:
            self._sendto(frame, dest)

    def decode(self, data: bytes) -> tuple[list[Message], list[tuple[Verdict, Message]]]:
        """The accepted messages of one datagram, and (signing on) the refused ones with why."""
        out: list[Message] = []
        refused: list[tuple[Verdict, Message]] = []
        signing = self.signing
        i, n = 0, len(data)
        bad = False
        failures = 0
        while i < n:
            b = data[i]
            if b == 0xFD:
                total = 12 + data[i + 1] + 13 * (data[i + 2] & 1) if n - i >= 3 else n + 1
                ok_flags = n - i < 3 or not data[i + 2] & ~1
            elif b == 0xFE:
                total, ok_flags = (8 + data[i + 1] if n - i >= 2 else n + 1), True
            else:  # garbage: skip to the next possible start of a frame
                nxt = [k for k in (data.find(b"\xfd", i), data.find(b"\xfe", i)) if k >= 0]
                i = min(nxt) if nxt else n
                bad = True
                continue
            msg = None
            if ok_flags and i + total <= n:
                frame = bytearray(data[i:i + total])
                try:
                    msg = self.mav.decode(frame)
                except Exception:  # MAVError, or anything odd the generated decoder trips on
                    msg = None
            if msg is None:
                bad = True
                failures += 1
                if failures > _MAX_RESYNC:  # a datagram built to be expensive: drop the rest
                    break
                i += 1  # resync one byte on: the length byte itself may be what is corrupt
                continue
            if bad:
                self.stats.bad_frames += 1
                bad = False
            i += total
            if signing is not None:
                verdict = signing.verify(frame)
                if verdict is not Verdict.ACCEPTED:
                    counter = _REFUSAL_COUNTER[verdict]
                    setattr(self.stats, counter, getattr(self.stats, counter) + 1)
                    refused.append((verdict, msg))
                    continue
            out.append(msg)
        if bad:
            self.stats.bad_frames += 1
        return out, refused

    def destinations(self) -> list[Address]:
        dest = [self.peer] if self.peer is not None else []
        if self.out is not None and self.out != self.peer:
            dest.append(self.out)
        return dest

    def pack(self, msgid: int, crc_extra: int, payload: bytes) -> bytes:
        """MAVLink 2 frame, byte for byte what pymavlink's pack makes (signed too); next sequence number."""
        body = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 drops trailing zeros, keeps one byte
        tx, signing = self.tx, self.signing
        head = _HEADER.pack(0xFD, len(body), 0 if signing is None else IFLAG_SIGNED, 0, tx.seq, tx.srcSystem,
                            tx.srcComponent, msgid & 0xFFFF, msgid >> 16)
        tx.seq = (tx.seq + 1) & 0xFF
        frame = head + body
        frame += _CRC.pack(mavlink.x25crc(frame[1:] + bytes((crc_extra,))).crc)
        return frame if signing is None else frame + signing.signature(frame)

    def _sendto(self, buf: bytes | memoryview, dest: list[Address]) -> None:
        loss = self.loss
        for a in dest:
            if loss is not None and loss.drop_tx():
                self.stats.injected_losses += 1
                continue
            try:  # noqa: SIM105 (hot path: a bare try is cheaper than contextlib.suppress)
                self.sock.sendto(buf, a)
            except OSError:  # full buffer or unreachable peer: telemetry is best effort
                pass

    def send_payloads(self, payloads: list[Payload]) -> None:
        """Like `send`, from packed payloads (the telemetry frame)."""
        dest = self.destinations()
        if dest:
            self._sendto(b"".join([self.pack(*p) for p in payloads]), dest)

    def send(self, msgs: list[Message]) -> None:
        """Pack messages (consecutive sequence numbers) into one datagram per destination."""
        dest = self.destinations()
        if not dest:
            return
        parts = []
        tx = self.tx
        for m in msgs:
            parts.append(m.pack(tx))
            tx.seq = (tx.seq + 1) & 0xFF
        self._sendto(b"".join(parts), dest)


RESET_DUPLICATE_S = 5.0
"""A retransmitted SIM_RESET this soon after one was executed is acknowledged, not executed again."""


class VehicleEndpoint:
    """The MAVLink face of one vehicle: dispatches what arrives, sends telemetry and status.

    Lockstep state (set by the server): `frame_us` is the time of the frame awaiting this vehicle's
    command, `prev_frame_us` the one before, `has_command` whether the command has arrived."""

    def __init__(self, cfg: VehicleConfig, autopilot: Autopilot, lockstep: bool,
                 on_reset: Callable[[int | None], None], loss_rate: float = 0.0, loss_seed: int = 0) -> None:
        self.cfg = cfg
        self.ap = autopilot
        self.sysid, self.compid = cfg.sysid, cfg.compid
        self.stats = LinkStats()
        self.signing = LinkSigning(cfg.signing_key) if cfg.signing_key is not None else None
        loss = LossInjector(loss_rate, loss_seed, cfg.sysid) if loss_rate > 0 else None
        self.link = Link(cfg.host, cfg.port, cfg.out, cfg.sysid, cfg.compid, self.stats, self.signing, loss)
        self.lockstep = lockstep
        self.on_reset = on_reset
        self.limiter = ReportLimiter()
        self.refusals = RefusalReport()
        self._traced: set[str] = set()
        self._frames: FleetFrames | None = None
        self._row = 0
        self._last_reset_wall = -math.inf
        self.frame_us: int | None = None
        self.prev_frame_us: int | None = None
        self.has_command = False
        self.last_frame_wall = -math.inf
        self._last_dup_resend = -math.inf
        self.router: dict[int, VehicleEndpoint] | None = None
        """Unsigned vehicles of the process by system id (`Server`, when this link is unsigned): a
        message received here and targeted at one of them is handled by it (`routed`)."""
        self._routed: list[VehicleEndpoint] = []
        """Vehicles that handled messages received here since the last `finish_poll`."""
        self._routed_in = False
        self._routed_peer = False
        self._handlers: dict[int, Callable[[Message, float], None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: lambda m, now: None,
            mavlink.MAVLINK_MSG_ID_THRUST_TORQUE_TARGET: self._on_wrench,
            mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_attitude,
            mavlink.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_list,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_read,
            mavlink.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_list,
        }

    @property
    def address(self) -> Address:
        return self.link.address

    @property
    def frame(self) -> list[Payload]:
        """The last telemetry frame sent (what a re-send sends again), empty before the first."""
        return self._frames.payloads(self._row) if self._frames is not None else []

    def fileno(self) -> int:
        return self.link.sock.fileno()

    def close(self) -> None:
        self.link.close()

    # --- receiving -------------------------------------------------------------------------------

    def poll(self, now: float, max_datagrams: int = 64) -> None:
        new_peer = False
        for addr, data in self.link.receive(max_datagrams):
            new_peer |= self.datagram(addr, data, now)
        self.finish_poll(now, new_peer)

    def datagram(self, addr: Address, data: bytes, now: float, fast: list[FastCommand] | None = None) -> bool:
        """Handle one received datagram; True if its sender is the new reply address. `fast`: its
        messages already decoded by `decode_commands` (unsigned link, nothing but good commands)."""
        link = self.link
        if fast is not None:
            new_peer = addr != link.peer
            if new_peer:
                link.peer = addr
            self._deliver(addr, fast, now, VehicleEndpoint.handle_fast)
            return new_peer
        msgs, refused = link.decode(data)
        for verdict, m in refused:
            self.refusals.add(verdict, m)
        if not msgs:
            return False
        # Unknown ids carry no checkable CRC: garbage could look like one. Not a sender to answer.
        new_peer = addr != link.peer and any(not isinstance(m, mavlink.MAVLink_unknown) for m in msgs)
        if new_peer:
            link.peer = addr
        self._deliver(addr, msgs, now, VehicleEndpoint.handle)
        return new_peer

    def _deliver(self, addr: Address, msgs: list[Any], now: float,
                 handle: Callable[[VehicleEndpoint, Any, float], None]) -> None:
        """Each message to the vehicle of the process it targets (routing), else to this one."""
        router = self.router
        for m in msgs:
            target = getattr(m, "target_system", 0)
            ep = self if router is None or target == self.sysid else router.get(target, self).routed(self, addr)
            handle(ep, m, now)

    def routed(self, via: VehicleEndpoint, addr: Address) -> VehicleEndpoint:
        """This vehicle is about to handle a message that arrived on `via`'s port from `addr`: it learns
        `addr` as its reply address, as a datagram on its own port would teach it, and `via`'s
        `finish_poll` finishes this vehicle's too. Returns self."""
        if via is self:
            return self
        if self.link.peer != addr:
            self.link.peer = addr
            self._routed_peer = True
        if not self._routed_in:
            self._routed_in = True
            via._routed.append(self)
        return self

    def finish_poll(self, now: float, new_peer: bool) -> None:
        """After a poll's datagrams: refusal report, a frame for a new ground station, events."""
        if self.refusals.pending:
            text = self.refusals.text(now)
            if text:
                self.statustext(SEV_WARNING, text)
        if new_peer and self.lockstep and self._frames is not None and not self.has_command:
            self.resend_frame(now)  # a new ground station should not wait for the keep-alive
        self.flush_events(now)
        if self._routed:
            routed, self._routed = self._routed, []
            for ep in routed:
                learnt, ep._routed_peer, ep._routed_in = ep._routed_peer, False, False
                ep.finish_poll(now, learnt)

    def handle(self, msg: Message, now: float) -> None:
        if isinstance(msg, mavlink.MAVLink_bad_data):  # not produced by Link, but cheap to be sure
            self.stats.bad_frames += 1
            return
        self.stats.rx_frames += 1
        handler = self._handlers.get(msg.get_msgId())
        if handler is None:
            self.stats.unknown_messages += 1
            return
        self._checked(msg, now, handler)

    def handle_fast(self, c: FastCommand, now: float) -> None:
        """`handle` for a command decoded by `decode_commands`: the same counting, target check, lockstep
        gate and validation, without a pymavlink message."""
        self.stats.rx_frames += 1
        self._checked(c, now, self._on_fast_wrench if c.msgid == _TTT_ID else self._on_attitude)

    def _checked(self, m: Any, now: float, handler: Callable[[Any, float], None]) -> None:
        """`handler(m, now)` for a message targeted at this vehicle (or at all); a message for another
        system is counted and reported, and a handler's exception counted, shown once, survived."""
        target = getattr(m, "target_system", 0)
        if target not in (0, self.sysid):
            self.stats.wrong_target += 1
            self._report("target", SEV_WARNING, f"ignored {m.get_type()} for system {target}", now)
            return
        try:
            handler(m, now)
        except Exception as exc:  # a bug must not let one frame stop the vehicle: counted, shown, survived
            self.stats.internal_errors += 1
            kind = m.get_type()
            if kind not in self._traced:
                self._traced.add(kind)
                traceback.print_exc(file=sys.stderr)
            self._report(f"internal:{kind}", SEV_CRITICAL, f"internal error on {kind}: {type(exc).__name__}", now)

    def _report(self, kind: str, severity: int, text: str, now: float) -> None:
        r = self.limiter.report(kind, severity, text, now)
        if r is not None:
            self.statustext(*r)

    def _count(self, result: CommandResult, why: str, what: str, now: float) -> None:
        if result is CommandResult.BAD_VALUE:
            self.stats.bad_values += 1
            self._report(f"bad_value:{what}", SEV_WARNING, f"{what} rejected: {why}", now)
        elif result is CommandResult.REFUSED:
            self.stats.refused_commands += 1
            self._report(f"refused:{what}", SEV_WARNING, f"{what} refused: {why}", now)
        elif result is CommandResult.SATURATED:
            self.stats.saturated_commands += 1
            self._report(f"saturated:{what}", SEV_NOTICE, f"{what} saturated: {why}", now)

    def _lockstep_gate(self, stamp: int, scale: int, now: float) -> bool:
        """Lockstep: is a command stamped `stamp` (in units of `scale` us) this frame's? A stamp of the
        previous frame means the ground missed the frame: send it again."""
        if self.frame_us is not None and stamp == self.frame_us // scale:
            self.has_command = True
            return True
        if self.prev_frame_us is not None and stamp == self.prev_frame_us // scale:
            if now - self._last_dup_resend >= 0.002:  # a flood of duplicates is not a flood of frames
                self._last_dup_resend = now
                self.resend_frame(now)
            return False
        self.stats.stale_commands += 1
        self.stats.refused_commands += 1
        self._report("stale", SEV_WARNING, f"stale command t={stamp * scale}us, frame {self.frame_us}us", now)
        return False

    def _on_wrench(self, m: Message, now: float) -> None:
        if self.lockstep and not self._lockstep_gate(m.time_usec, 1, now):
            return
        torque = m.torque
        result, why = self.ap.command_wrench(float(m.thrust), frd_to_flu(torque), now)
        self._count(result, why, "wrench", now)

    def _on_fast_wrench(self, c: FastCommand, now: float) -> None:
        """`_on_wrench` with the torque already in FLU (`decode_commands` converts the batch at once)."""
        if self.lockstep and not self._lockstep_gate(c.time_usec, 1, now):
            return
        result, why = self.ap.command_wrench(c.thrust, c.torque_flu, now, c.premixed)
        self._count(result, why, "wrench", now)

    def _on_attitude(self, m: Message, now: float) -> None:
        if self.lockstep and not self._lockstep_gate(m.time_boot_ms, 1000, now):
            return
        mask = m.type_mask
        euler = None
        if not mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            q = [float(v) for v in m.q]
            norm = math.sqrt(sum(v * v for v in q))
            if not math.isfinite(norm) or norm < 0.5:
                self._count(CommandResult.BAD_VALUE, "bad quaternion", "attitude", now)
                return
            e_ned = quaternion_to_euler([v / norm for v in q])
            euler = tuple(float(v) for v in euler_ned_to_enu(e_ned))
        rates = [0.0 if mask & bit else float(v) for bit, v in
                 ((1, m.body_roll_rate), (2, m.body_pitch_rate), (4, m.body_yaw_rate))]
        rates_flu = tuple(float(v) for v in body_rates_frd_to_flu(rates))
        if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            thrust_n = self.ap.setpoint.thrust_n if self.ap.setpoint else 0.0
        else:
            thrust_n = float(m.thrust) * self.ap.params.thrust_max_n
        result, why = self.ap.command_attitude(AttitudeSetpoint(euler, rates_flu, thrust_n), now)
        self._count(result, why, "attitude", now)

    def _ack(self, m: Message, result: int, heartbeat: bool = False) -> None:
        """COMMAND_ACK to the sender; with `heartbeat`, the new state at once in the same datagram (the
        ground need not wait up to a second for the periodic one to learn it is armed and active)."""
        ack = mavlink.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        self.link.send([ack, self._heartbeat()] if heartbeat else [ack])

    def _on_command(self, m: Message, now: float) -> None:
        cmd = m.command
        p1 = float(m.param1)
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 == 1.0:
                why = self.ap.arm(now)
                if why:
                    self.stats.refused_commands += 1
                    self.statustext(SEV_WARNING, f"arming refused: {why}")
                self._ack(m, mavlink.MAV_RESULT_DENIED if why else mavlink.MAV_RESULT_ACCEPTED, heartbeat=not why)
            elif p1 == 0.0:
                airborne = self.ap.armed and not self.ap.on_ground()
                self.ap.disarm("in flight" if airborne else "")
                self._ack(m, mavlink.MAV_RESULT_ACCEPTED, heartbeat=True)
            else:
                self._bad_command(m, now)
        elif cmd == mavlink.MAV_CMD_SKEIN_SIM_RESET:
            if p1 == -1.0 or (math.isfinite(p1) and p1 == int(p1) and 0 <= p1 <= 2**24):
                self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
                # A retransmission (confirmation > 0, MAVLink's command protocol) of a reset done moments
                # ago only lost its ACK: resetting again would undo what the ground did since (arming).
                if not (m.confirmation > 0 and now - self._last_reset_wall < RESET_DUPLICATE_S):
                    self._last_reset_wall = now
                    self.on_reset(None if p1 == -1.0 else int(p1))
            else:
                self._bad_command(m, now)
        elif cmd == mavlink.MAV_CMD_SKEIN_FAILSAFE_CLEAR:
            why = self.ap.clear_failsafe(now)
            if why:
                self.statustext(SEV_WARNING, f"failsafe clear refused: {why}")
            self._ack(m, mavlink.MAV_RESULT_DENIED if why else mavlink.MAV_RESULT_ACCEPTED)
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES or (
                cmd == mavlink.MAV_CMD_REQUEST_MESSAGE and p1 == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION):
            self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
            self.link.send([self._autopilot_version()])
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE and p1 in (mavlink.MAVLINK_MSG_ID_HEARTBEAT,
                                                                mavlink.MAVLINK_MSG_ID_SYS_STATUS,
                                                                mavlink.MAVLINK_MSG_ID_SKEIN_LINK_STATS):
            self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
            self.link.send([self._heartbeat() if p1 == 0 else self._sys_status(0) if p1 == 1
                            else self._link_stats()])
        else:
            self._ack(m, mavlink.MAV_RESULT_UNSUPPORTED)

    def _bad_command(self, m: Message, now: float) -> None:
        self.stats.bad_values += 1
        self._report("bad_value:command", SEV_WARNING, f"command {m.command}: bad param1 {m.param1}", now)
        self._ack(m, mavlink.MAV_RESULT_DENIED)

    def _param_value(self, index: int) -> Message:
        d = PARAMS[index]
        return mavlink.MAVLink_param_value_message(d.name.encode(), self.ap.get_param(d.name),
                                                   mavlink.MAV_PARAM_TYPE_REAL32, len(PARAMS), index)

    def _on_param_list(self, m: Message, now: float) -> None:
        # One datagram per few params keeps each well under any MTU; a burst is what GCSs expect.
        for k in range(0, len(PARAMS), 8):
            self.link.send([self._param_value(i) for i in range(k, min(k + 8, len(PARAMS)))])

    def _param_name(self, raw: Any) -> str:
        return (raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)).rstrip("\x00")

    def _on_param_read(self, m: Message, now: float) -> None:
        if m.param_index >= 0:
            if m.param_index < len(PARAMS):
                self.link.send([self._param_value(m.param_index)])
            else:
                self._report("param", SEV_WARNING, f"no parameter #{m.param_index}", now)
            return
        name = self._param_name(m.param_id)
        if name in PARAM_INDEX:
            self.link.send([self._param_value(PARAM_INDEX[name])])
        else:
            self._report("param", SEV_WARNING, f"unknown parameter {name[:16]}", now)

    def _on_param_set(self, m: Message, now: float) -> None:
        name = self._param_name(m.param_id)
        if name not in PARAM_INDEX:
            self._report("param", SEV_WARNING, f"unknown parameter {name[:16]}", now)
            return
        value = float(m.param_value)
        refusal = self.ap.set_param(name, value)
        if refusal:
            if refusal.bad_value:
                self.stats.bad_values += 1
            else:
                self.stats.refused_commands += 1
            self.statustext(SEV_WARNING, refusal.reason)
        self.link.send([self._param_value(PARAM_INDEX[name])])
        self.flush_events(now)

    def _on_mission_list(self, m: Message, now: float) -> None:
        # No missions here; answering keeps GCSs from retrying their mission download.
        self.link.send([mavlink.MAVLink_mission_count_message(m.get_srcSystem(), m.get_srcComponent(), 0,
                                                              getattr(m, "mission_type", 0))])

    # --- sending ---------------------------------------------------------------------------------

    def statustext(self, severity: int, text: str) -> None:
        data = text.encode("ascii", errors="replace")[:50]
        self.link.send([mavlink.MAVLink_statustext_message(severity, data, 0, 0)])

    def flush_events(self, now: float) -> None:
        while self.ap.events:
            self.statustext(*self.ap.events.pop(0))

    def new_frame(self, frames: FleetFrames, row: int, now: float) -> None:
        """A new telemetry frame, row `row` of `frames` (lockstep: the one that now awaits this vehicle's
        command). The caller sends it: `send_frame`, or packed with the fleet's (`Server`)."""
        if self.lockstep:
            self.prev_frame_us = self.frame_us
            self.frame_us = frames.t_us
            self.has_command = False
        self._frames, self._row = frames, row
        self.last_frame_wall = now

    def send_frame(self, frames: FleetFrames, row: int, now: float) -> None:
        """`new_frame`, sent on its own (pymavlink-compatible packing, signed when signing is on)."""
        self.new_frame(frames, row, now)
        self.link.send_payloads(self.frame)

    def resend_frame(self, now: float) -> None:
        self.last_frame_wall = now
        self.link.send_payloads(self.frame)

    def keepalive(self, now: float, period_s: float) -> None:
        if self._frames is not None and not self.has_command and now - self.last_frame_wall >= period_s:
            self.resend_frame(now)

    def _heartbeat(self) -> Message:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.ap.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                                                 base, 0, _STATUS_OF[self.ap.status], 3)

    def _sys_status(self, load_permille: int) -> Message:
        s = self.stats
        total = s.rx_frames + s.bad_frames
        drop = round(10000 * s.bad_frames / total) if total else 0
        return mavlink.MAVLink_sys_status_message(
            _SENSORS, _SENSORS, _SENSORS if self.ap.status is not VehicleStatus.EMERGENCY else 0,
            min(load_permille, 1000), _U16, -1, -1, drop, min(s.bad_frames, _U16), min(s.wrong_target, _U16),
            min(s.bad_values, _U16), min(s.refused_commands, _U16), min(s.saturated_commands, _U16), 0, 0, 0)

    def _link_stats(self) -> Message:
        s = self.stats
        t_us = round(self.ap.plant.steps * self.ap.plant.physics_dt_s * 1e6)
        return mavlink.MAVLink_skein_link_stats_message(t_us, *(getattr(s, name) & _U32 for name in _STATS_FIELDS))

    def _autopilot_version(self) -> Message:
        caps = mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        return mavlink.MAVLink_autopilot_version_message(caps, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                         self.sysid, [0] * 18)

    def send_heartbeat(self) -> None:
        self.link.send([self._heartbeat()])

    def send_status(self, now: float, load_permille: int) -> None:
        for r in self.limiter.flush(now):
            self.statustext(*r)
        text = self.refusals.text(now)
        if text:
            self.statustext(SEV_WARNING, text)
        self.link.send([self._sys_status(load_permille), self._link_stats()])

    def send_hud(self) -> None:
        x = self.ap.plant.state[self.ap.i]
        heading = round(math.degrees(float(euler_enu_to_ned(x[EUL:EUL + 3])[2]))) % 360
        thrust, _ = self.ap.plant.applied(self.ap.i)
        throttle = min(max(round(100.0 * thrust / self.ap.params.thrust_max_n), 0), 100)
        self.link.send([mavlink.MAVLink_vfr_hud_message(0.0, _f32(math.hypot(x[VEL], x[VEL + 1])), heading,
                                                        throttle, _f32(x[POS + 2]), _f32(x[VEL + 2]))])

    def notify(self, severity: int, text: str) -> None:
        """A process-level event (reset, overload) for this vehicle's ground station."""
        self.statustext(severity, text)

