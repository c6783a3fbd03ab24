"""Telemetry frames as the station reads them: matched out of a batch of datagrams (ATTITUDE,
LOCAL_POSITION_NED, SKEIN_GROUND_TRUTH of one time stamp) and converted to ENU/FLU in one compiled call."""

from __future__ import annotations

import numpy as np

from mavlink_dialect import fastcodec as fc
from mavlink_dialect import frames, kernels, mavlink
from mavlink_dialect.compiled import kernel

ATT = fc.MessageLayout.of(mavlink.MAVLink_attitude_message)

LPN = fc.MessageLayout.of(mavlink.MAVLink_local_position_ned_message)

GT = fc.MessageLayout.of(mavlink.MAVLink_skein_ground_truth_message)


def _float_offsets(layout: fc.MessageLayout, names: tuple[str, ...]) -> np.ndarray:
    """Payload offsets (bytes) of float32 fields (arrays expanded), for the kernel below."""
    out = []
    for name in names:
        dt, off = layout.dtype.fields[name][:2]
        count = int(np.prod(dt.shape)) if dt.shape else 1
        if dt.base != np.dtype("<f4") or off % 4:
            raise TypeError(f"{layout.name}.{name}: expected aligned float32 on the wire")
        out += [off + 4 * j for j in range(count)]
    return np.array(out, dtype=np.int64)


# The raw NED/FRD values of a frame, in this order: LOCAL_POSITION_NED x..vz, ATTITUDE roll..yawspeed,
# SKEIN_GROUND_TRUTH wind_ned, accel_ned, euler_accel (all read from the generated layouts).
_RAW = (_float_offsets(LPN, ("x", "y", "z", "vx", "vy", "vz")),
        _float_offsets(ATT, ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")),
        _float_offsets(GT, ("wind_ned", "accel_ned", "euler_accel")))

_IDS = np.array([ATT.msgid, LPN.msgid, GT.msgid], dtype=np.int64)

_ENU = np.array([*frames.column_map(frames.WORLD_ENU_NED, 0), *frames.column_map(frames.WORLD_ENU_NED, 3),
                 *frames.column_map(frames.EULER_ENU_NED, 6, euler=True), *frames.column_map(frames.BODY_FLU_FRD, 9),
                 *frames.column_map(frames.WORLD_ENU_NED, 12), *frames.column_map(frames.WORLD_ENU_NED, 15),
                 *frames.column_map(frames.EULER_ENU_NED, 18)], np.float64)
"""Raw column j (the `_RAW` order) -> ENU/FLU column j: (source column, sign, wrapped), from
`mavlink_dialect.frames`: pos, vel, Euler, omega, wind, accel, Euler accel."""

_GT_TIME = GT.dtype.fields["time_usec"][1]

_GT_GROUND = GT.dtype.fields["on_ground"][1]


if GT.dtype.fields["time_usec"][0] != np.dtype("<u8") or GT.dtype.fields["on_ground"][0] != np.dtype("u1"):
    raise TypeError("SKEIN_GROUND_TRUTH: time_usec must be uint64 and on_ground uint8")


@kernel
def _telemetry_kernel(buf, bounds, known_ids, known_crc, max_failures, owner, src_ok, link_of_sysid, link_sysid,
                      ids, lpn_off, att_off, gt_off, gt_time, gt_ground, ok_max, enu):
    """The scan (`kernels.scan_table`, whole dialect) of the datagrams buf[bounds[d]:bounds[d + 1]],
    and of its rows: complete frames (SKEIN_GROUND_TRUTH preceded by LOCAL_POSITION_NED and ATTITUDE in the same
    datagram, all good, unsigned and from a system the station flies: the one of the link's own
    socket, or on the shared socket any of them, from a known vehicle address): their link, time,
    values in ENU/FLU (`_convert`) and ground flag; and the other rows of those systems (with their
    links) for pymavlink; and the scan's table."""
    t = kernels.scan_table(buf, bounds, known_ids, known_crc, max_failures)
    n = t.size
    mine = np.zeros(n, np.bool_)
    row_link = np.full(n, -1, np.int64)
    for r in range(n):
        d = t[r].datagram
        li = owner[d]
        sy = np.int64(t[r].sysid)
        if li < 0:
            li = link_of_sysid[sy] if src_ok[d] else -1
        if li >= 0 and sy == link_sysid[li]:
            mine[r] = True
            row_link[r] = li
    hot = np.zeros(n, np.bool_)
    m = 0
    rows = np.empty(n, np.int64)
    for r in range(2, n):
        a, b, c = t[r - 2], t[r - 1], t[r]
        if (c.msgid == ids[2] and c.status == 0 and not c.signed and mine[r]
                and b.msgid == ids[1] and b.status == 0 and mine[r - 1] and b.datagram == c.datagram
                and a.msgid == ids[0] and a.status == 0 and mine[r - 2] and a.datagram == c.datagram):
            rows[m] = r
            m += 1
            hot[r] = hot[r - 1] = hot[r - 2] = True
    nl, na, ng = lpn_off.size, att_off.size, gt_off.size
    raw = np.empty((m, nl + na + ng))
    link = np.empty(m, np.int64)
    t_us = np.empty(m, np.int64)
    ground = np.empty(m, np.bool_)
    for j in range(m):
        r = rows[j]
        link[j] = row_link[r]
        s_att, s_lpn, s_gt = t[r - 2].start, t[r - 1].start, t[r].start
        for c in range(nl):
            raw[j, c] = kernels.payload_f32(buf, s_lpn, lpn_off[c])
        for c in range(na):
            raw[j, nl + c] = kernels.payload_f32(buf, s_att, att_off[c])
        for c in range(ng):
            raw[j, nl + na + c] = kernels.payload_f32(buf, s_gt, gt_off[c])
        t_us[j] = kernels.payload_uint(buf, s_gt, gt_time, 8)
        ground[j] = kernels.payload_uint(buf, s_gt, gt_ground, 1) != 0
    rest = np.empty(n, np.int64)
    k = 0
    for r in range(n):
        if not hot[r] and mine[r] and t[r].status <= ok_max:
            rest[k] = r
            k += 1
    return rows[:m], link, t_us, _convert(raw, enu), ground, rest[:k], row_link[rest[:k]], t


@kernel
def _convert(raw, enu):  # type: ignore[no-untyped-def]
    out = np.empty_like(raw)
    for i in range(raw.shape[0]):
        for j in range(enu.shape[0]):
            out[i, j] = frames.convert_component(raw[i, int(enu[j, 0])], enu[j, 1], enu[j, 2] != 0.0)
    return out


_KNOWN = fc.KnownMessages.of()
"""The whole dialect: telemetry is matched from it, the rest (heartbeats, acks, text) decoded by pymavlink."""


def match_frames(buf: bytes, offsets: np.ndarray, owner: np.ndarray, src_ok: np.ndarray,
                  link_of_sysid: np.ndarray, link_sysid: np.ndarray) -> tuple[np.ndarray, ...]:
    """`_telemetry_kernel` on joined datagrams (the layouts' offsets filled in)."""
    a = np.frombuffer(buf, np.uint8)
    return _telemetry_kernel(a, offsets, _KNOWN.ids, _KNOWN.crc_extra, kernels.MAX_FAILURES, owner, src_ok,
                             link_of_sysid, link_sysid, _IDS, *_RAW, _GT_TIME, _GT_GROUND,
                             int(kernels.FrameStatus.UNKNOWN_ID), _ENU)


def telemetry_enu(raw: np.ndarray) -> np.ndarray:
    """Rows of raw NED/FRD frame values (the `_RAW` order) -> the same rows in ENU/FLU (the kernel's
    conversion, for a frame pymavlink decoded): `split_enu` names the parts."""
    return _convert(np.ascontiguousarray(raw, dtype=np.float64), _ENU)  # type: ignore[no-any-return]


def split_enu(enu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Converted rows -> meas (pos_enu, vel_enu, euler ENU, omega_flu), true accelerations (ENU,
    Euler) and wind ENU: views, each (n, k)."""
    return enu[:, 0:12], enu[:, 15:21], enu[:, 12:15]
