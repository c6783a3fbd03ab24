"""The fast path for the hot commands (THRUST_TORQUE_TARGET, SET_ATTITUDE_TARGET): scanned, checked,
planned and converted to FLU for a whole batch of datagrams in one compiled call."""

from __future__ import annotations

import numpy as np

from mavlink_dialect import fastcodec as fc
from mavlink_dialect import kernels, mavlink
from mavlink_dialect.compiled import kernel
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

    def __init__(self, buf: bytes, table: np.ndarray, wrench_ints: np.ndarray, thrust: np.ndarray,
                 torque_flu: np.ndarray, rows: np.ndarray, n_datagrams: int, n_sat: int, only_wrenches: bool) -> None:
        """`_command_kernel`'s results. wrench_ints (5, wrenches): each wrench's row, time_usec, target,
        datagram and vehicle. rows: per datagram whether it is slow (1) or not (0), then the attitude
        targets' rows (n_sat of them), then every command's row."""
        self._buf, self._table = buf, table
        self._rows_w, time_usec, target, datagram, vehicle = wrench_ints
        self._rows, self._nd, self._ns = rows, n_datagrams, n_sat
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
        nd, ns = self._nd, self._ns
        slow, rows_s, rows = self._rows[:nd], self._rows[nd:nd + ns], self._rows[nd + ns:]
        out: list[list[FastCommand] | None] = [None if x else [] for x in slow.tolist()]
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


@kernel
def _command_kernel(buf, bounds, ids, crc_extra, max_failures, ttt_id, sat_id, off, flu, owner, index_of):  # type: ignore[no-untyped-def]
    """The scan of the datagrams buf[bounds[d]:bounds[d + 1]], and of it: their wrenches, as ints (5,
    wrenches: row, time_usec, target system, datagram, and the vehicle each is for: its target's index
    when index_of has one, else its datagram's owner), thrust N and torque FLU; rows: per datagram
    whether it goes to `Link.decode` (1: anything but good unsigned commands, or nothing at all), then
    the rows of the others' attitude targets (how many: the next value), then of all their commands,
    in order; the scan's table; and whether every datagram holds nothing but good
    THRUST_TORQUE_TARGETs (`CommandBatch.only_wrenches`)."""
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
    nw = ns = k = 0
    for r in range(n):
        if not slow[t[r].datagram]:
            k += 1
            if t[r].msgid == ttt_id:
                nw += 1
            else:
                ns += 1
    # Few arrays out: each one returned costs about a microsecond (benchmarks/bench_kernel_calls.py).
    ints = np.empty((5, nw), np.int64)  # per wrench: row, time_usec, target, datagram, vehicle
    rows = np.empty(nd + ns + k, np.int64)  # per datagram slow (0/1), then the attitude targets' rows, then all
    for d in range(nd):
        rows[d] = 1 if slow[d] else 0
    jw, js, jk = 0, nd, nd + ns
    for r in range(n):
        if not slow[t[r].datagram]:
            rows[jk] = r
            jk += 1
            if t[r].msgid == ttt_id:
                ints[0, jw] = r
                jw += 1
            else:
                rows[js] = r
                js += 1
    thrust = np.empty(nw)
    torque = np.empty((nw, 3))
    frd = np.empty(3)
    for j in range(nw):
        r = ints[0, j]
        s = t[r].start
        ints[1, j] = kernels.payload_uint(buf, s, off[0], 8)
        thrust[j] = kernels.payload_f32(buf, s, off[1])
        for q in range(3):
            frd[q] = kernels.payload_f32(buf, s, off[2] + 4 * q)
        for q in range(3):
            torque[j, q] = convert_component(frd[int(flu[q, 0])], flu[q, 1], flu[q, 2] != 0.0)
        target = kernels.payload_uint(buf, s, off[3], 1)
        ints[2, j] = target
        ints[3, j] = t[r].datagram
        routed = index_of[target]
        ints[4, j] = routed if routed >= 0 else owner[t[r].datagram]
    only = ns == 0
    for d in range(nd):
        only &= not slow[d]
    return ints, thrust, torque, rows, ns, t, only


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
    ints, thrust, torque, rows, ns, t, only = _command_kernel(
        a, offsets, _COMMANDS.ids, _COMMANDS.crc_extra, kernels.MAX_FAILURES, TTT_ID, SAT_ID, _TTT_OFF, _FLU, own,
        index_of if index_of is not None else _NO_ROUTES)
    return CommandBatch(buf, t, ints, thrust, torque, rows, len(datagrams), ns, only)
