"""The fast path for the hot commands (THRUST_TORQUE_TARGET, SET_ATTITUDE_TARGET): scanned, checked,
planned and converted to FLU for a whole batch of datagrams in one compiled call."""

from __future__ import annotations

import numpy as np
from numba import njit

from mavlink_dialect import fastcodec as fc
from mavlink_dialect import kernels, mavlink
from mavlink_dialect.frames import (
    BODY_FLU_FRD,
    column_map,
    convert_component,
)

_TTT = mavlink.MAVLink_thrust_torque_target_message

_SAT = mavlink.MAVLink_set_attitude_target_message

TTT_ID, SAT_ID = _TTT.id, _SAT.id

_TTT_LAYOUT = fc.MessageLayout.of(_TTT)

_SAT_LAYOUT = fc.MessageLayout.of(_SAT)

_COMMANDS = fc.KnownMessages.of([_TTT, _SAT])

_COMMAND_NAMES = {TTT_ID: _TTT.msgname, SAT_ID: _SAT.msgname}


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


class CommandBatch:
    """What `decode_commands` made of a batch of datagrams: its wrenches as arrays (row j: the j-th
    THRUST_TORQUE_TARGET in buffer order), and its commands per datagram as `FastCommand`s, made
    only when asked for (`per_datagram`, `wrenches`): the plant's array path needs only the arrays."""

    def __init__(self, buf: bytes, table: np.ndarray, slow: np.ndarray, rows_w: np.ndarray, rows_s: np.ndarray,
                 rows: np.ndarray, time_usec: np.ndarray, target: np.ndarray, thrust: np.ndarray,
                 torque_flu: np.ndarray, datagram: np.ndarray, vehicle: np.ndarray, only_wrenches: bool) -> None:
        self._buf, self._table, self._slow = buf, table, slow
        self._rows_w, self._rows_s, self._rows = rows_w, rows_s, rows
        self.time_usec = time_usec
        """Per wrench, its time_usec (the lockstep stamp)."""
        self.target = target
        """Per wrench, its target system (0: any)."""
        self.thrust = thrust
        self.torque_flu = torque_flu
        self.datagram = datagram
        """Per wrench, the index of its datagram."""
        self.vehicle = vehicle
        """Per wrench, the index of the vehicle it is for (`decode_commands`' owner and index_of)."""
        self.only_wrenches = only_wrenches
        """Every datagram holds nothing but good THRUST_TORQUE_TARGETs."""
        self._per_datagram: list[list[FastCommand] | None] | None = None
        self._wrenches: list[FastCommand] = []

    @property
    def per_datagram(self) -> list[list[FastCommand] | None]:
        """Per datagram: its commands, in order, or None when it is not only good commands (`Link.decode`)."""
        if self._per_datagram is None:
            self._build()
        return self._per_datagram  # type: ignore[return-value]

    @property
    def wrenches(self) -> list[FastCommand]:
        """The THRUST_TORQUE_TARGETs of those datagrams, in buffer order; row j of the arrays."""
        if self._per_datagram is None:
            self._build()
        return self._wrenches

    def _build(self) -> None:
        buf, t, torque = self._buf, self._table, self.torque_flu
        rows_s, rows = self._rows_s, self._rows
        out: list[list[FastCommand] | None] = [None if x else [] for x in self._slow.tolist()]
        by_row: dict[int, FastCommand] = {}
        wrenches: list[FastCommand] = []
        for k, (r, ts, tgt, thrust) in enumerate(zip(self._rows_w.tolist(), self.time_usec.tolist(),
                                                     self.target.tolist(), self.thrust.tolist(), strict=True)):
            c = FastCommand()
            c.msgid, c.target_system, c.time_usec, c.thrust, c.torque_flu = TTT_ID, tgt, ts, thrust, torque[k]
            by_row[r] = c
            wrenches.append(c)
        if rows_s.size:
            rec = fc.extract(buf, fc.FrameIndex(t), rows_s, _SAT_LAYOUT)
            for r, tb, tgt, mask, q, rr, pr, yr, thrust in zip(
                    rows_s.tolist(), rec["time_boot_ms"].tolist(), rec["target_system"].tolist(),
                    rec["type_mask"].tolist(), rec["q"].tolist(), rec["body_roll_rate"].tolist(),
                    rec["body_pitch_rate"].tolist(), rec["body_yaw_rate"].tolist(), rec["thrust"].tolist(),
                    strict=True):
                c = FastCommand()
                c.msgid, c.target_system, c.time_boot_ms, c.type_mask, c.q = SAT_ID, tgt, tb, mask, q
                c.body_roll_rate, c.body_pitch_rate, c.body_yaw_rate, c.thrust = rr, pr, yr, thrust
                by_row[r] = c
        if len(out) == 1:
            if out[0] is not None:
                out[0] += [by_row[r] for r in rows.tolist()]
        else:
            for r, d in zip(rows.tolist(), t["datagram"][rows].tolist(), strict=True):
                out[d].append(by_row[r])  # type: ignore[union-attr]
        self._per_datagram, self._wrenches = out, wrenches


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
    index_of has one, else its datagram's owner); the scan's table; and whether every datagram holds
    nothing but good THRUST_TORQUE_TARGETs (`CommandBatch.only_wrenches`)."""
    t = kernels.scan_table(buf, bounds, ids, crc_extra, max_failures)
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
        time_usec[j] = kernels.payload_uint(buf, s, off[0], 8)
        thrust[j] = kernels.payload_f32(buf, s, off[1])
        for q in range(3):
            frd[q] = kernels.payload_f32(buf, s, off[2] + 4 * q)
        for q in range(3):
            torque[j, q] = convert_component(frd[int(flu[q, 0])], flu[q, 1], flu[q, 2] != 0.0)
        target[j] = kernels.payload_uint(buf, s, off[3], 1)
        datagram[j] = t[r].datagram
        routed = index_of[target[j]]
        vehicle[j] = routed if routed >= 0 else owner[datagram[j]]
    only = ns == 0
    for d in range(nd):
        only &= not slow[d]
    return slow, rows_w[:nw], rows_s[:ns], rows[:k], time_usec, target, thrust, torque, datagram, vehicle, t, only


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
    slow, rows_w, rows_s, rows, time_usec, target, thrust_w, torque, datagram_w, vehicle, t, only = _command_kernel(
        a, offsets, _COMMANDS.ids, _COMMANDS.crc_extra, kernels.MAX_FAILURES, TTT_ID, SAT_ID, _TTT_OFF, _FLU, own,
        index_of if index_of is not None else _NO_ROUTES)
    return CommandBatch(buf, t, slow, rows_w, rows_s, rows, time_usec, target, thrust_w, torque, datagram_w, vehicle,
                        only)
