"""The compiled kernels of `fastcodec`: CRC, packing, scanning and extraction over byte buffers, and
the helpers compiled callers (the plant's and the station's kernels) read payload fields with."""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from mavlink_dialect.compiled import kernel

MAGIC_V2 = 0xFD

MAGIC_V1 = 0xFE

HEADER_V2 = 10

HEADER_V1 = 6

SIGNATURE_LEN = 13

MAX_FAILURES = 32
"""Failed frame starts tried per datagram before the rest of it is skipped (as `sitl_plant.wire.link`)."""


class FrameStatus(IntEnum):
    """What `scan` made of a stretch of bytes. pymavlink decodes OK, MAVLINK1 and UNKNOWN_ID rows (the
    last as ``MAVLink_unknown``) and refuses the others."""

    OK = 0
    """A complete MAVLink 2 frame of a known id, CRC (with crc_extra) good; maybe signed (not verified)."""
    MAVLINK1 = 1
    """A complete MAVLink 1 frame pymavlink would decode (known id and good CRC, or an unknown id)."""
    UNKNOWN_ID = 2
    """A complete MAVLink 2 frame whose id is not in the `KnownMessages` (CRC not checkable)."""
    BAD_CRC = 3
    BAD_FLAGS = 4
    """MAVLink 2 incompatibility flags other than signing: pymavlink refuses them."""
    TRUNCATED = 5
    """The frame runs past its datagram (``length`` is what is there)."""
    GARBAGE = 6
    """Bytes up to the next 0xFD/0xFE."""
    SKIPPED = 7
    """The rest of a datagram after MAX_FAILURES failed frame starts (hostile input): not scanned."""


# Plain ints for the kernels (numba freezes globals at compile time).
_OK, _V1, _UNKNOWN, _BAD_CRC, _BAD_FLAGS, _TRUNCATED, _GARBAGE, _SKIPPED = (int(s) for s in FrameStatus)

INDEX_DTYPE = np.dtype([("start", "<i8"), ("length", "<i4"), ("msgid", "<i4"), ("datagram", "<i4"),
                        ("sysid", "u1"), ("compid", "u1"), ("seq", "u1"), ("signed", "?"), ("ok", "?"),
                        ("status", "i1")])
"""One row of a `FrameIndex` (one structured array: the kernel returns one object, not ten)."""


def _crc_tables() -> np.ndarray:
    """T[k][x]: CRC-16/MCRF4XX register (from 0) after byte x then k zero bytes; slice-by-8 tables."""
    t = np.zeros((8, 256), np.int64)
    for x in range(256):
        tmp = (x ^ (x << 4)) & 0xFF
        t[0, x] = ((tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    for k in range(1, 8):
        t[k] = (t[k - 1] >> 8) ^ t[0, t[k - 1] & 0xFF]
    return t


_T = _crc_tables()


@kernel
def _crc(buf: np.ndarray, lo: int, hi: int, crc: int) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25) of buf[lo:hi], continuing from crc (0xFFFF to start). Eight bytes
    per step (slice-by-8: the CRC is linear, so 8 table look-ups run in parallel): 3x the bytewise loop."""
    T = _T
    k = lo
    while k + 8 <= hi:
        x = crc ^ (np.int64(buf[k]) | (np.int64(buf[k + 1]) << 8))
        crc = (T[7, x & 0xFF] ^ T[6, x >> 8] ^ T[5, buf[k + 2]] ^ T[4, buf[k + 3]] ^ T[3, buf[k + 4]]
               ^ T[2, buf[k + 5]] ^ T[1, buf[k + 6]] ^ T[0, buf[k + 7]])
        k += 8
    while k < hi:
        crc = (crc >> 8) ^ T[0, (crc ^ buf[k]) & 0xFF]
        k += 1
    return crc


@kernel
def _crc_byte(b: int, crc: int) -> int:
    return (crc >> 8) ^ _T[0, (crc ^ b) & 0xFF]


@kernel
def pack_kernel(payloads: np.ndarray, meta: np.ndarray, seq: np.ndarray, sysid: np.ndarray,
                 compid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frames of n vehicles; payloads holds the parts one after the other (part j: n records of meta[j, 0]
    bytes), meta[j] = (length, msgid, crc_extra). Mirrors pymavlink's MAVLink_message._pack, unsigned
    MAVLink 2."""
    n = seq.size
    parts = meta.shape[0]
    width = 0
    for j in range(parts):
        width += meta[j, 0]
    if payloads.size != n * width:
        raise ValueError("payloads do not match the parts")
    out = np.empty(n * (width + 12 * parts), np.uint8)
    offsets = np.empty(n + 1, np.int64)
    pos = 0
    for i in range(n):
        offsets[i] = pos
        s = np.int64(seq[i])
        base = 0
        for j in range(parts):
            size, msgid, crc_extra = meta[j, 0], meta[j, 1], meta[j, 2]
            src = base + i * size
            base += n * size
            length = size
            while length > 1 and payloads[src + length - 1] == 0:  # MAVLink 2 truncation, >= 1 byte kept
                length -= 1
            out[pos] = MAGIC_V2
            out[pos + 1] = length
            out[pos + 2] = 0  # incompat flags: unsigned
            out[pos + 3] = 0
            out[pos + 4] = (s + j) & 0xFF
            out[pos + 5] = sysid[i]
            out[pos + 6] = compid[i]
            out[pos + 7] = msgid & 0xFF
            out[pos + 8] = (msgid >> 8) & 0xFF
            out[pos + 9] = (msgid >> 16) & 0xFF
            out[pos + HEADER_V2:pos + HEADER_V2 + length] = payloads[src:src + length]
            end = pos + HEADER_V2 + length
            crc = _crc_byte(crc_extra, _crc(out, pos + 1, end, 0xFFFF))
            out[end] = crc & 0xFF
            out[end + 1] = crc >> 8
            pos = end + 2
        seq[i] = (s + parts) & 0xFF
    offsets[n] = pos
    return out[:pos], offsets


@kernel
def scan_table(buf: np.ndarray, bounds: np.ndarray, ids: np.ndarray, crc_extra: np.ndarray,
               max_failures: int) -> np.ndarray:
    """`scan` for compiled callers (a read-only uint8 buffer, int64 bounds, `KnownMessages` arrays):
    the `FrameIndex` table."""
    nd = bounds.size - 1
    # Rows: accepted frames are >= 8 bytes, at most max_failures + 1 failures and one SKIPPED per
    # datagram, and garbage rows only between the others; and never more rows than bytes.
    capacity = min(buf.size, buf.size // 4 + nd * (2 * max_failures + 4))
    return _scan_kernel(buf, bounds, ids, crc_extra, max_failures, capacity)


@kernel
def payload_f32(buf: np.ndarray, start: int, off: int) -> float:
    """For compiled readers of `scan`ned frames: the little-endian float32 at payload offset `off` of
    the MAVLink 2 frame starting at `start`, zero where its truncation cut it (pymavlink's padding)."""
    plen = np.int64(buf[start + 1])
    b = np.zeros(4, np.uint8)
    for j in range(4):
        if off + j < plen:
            b[j] = buf[start + HEADER_V2 + off + j]
    return float(b.view(np.float32)[0])


@kernel
def payload_uint(buf: np.ndarray, start: int, off: int, size: int) -> int:
    """`payload_f32` for a little-endian unsigned integer of `size` bytes (1 to 8; 8 read as int64)."""
    plen = np.int64(buf[start + 1])
    t = np.uint64(0)
    for b in range(size):
        if off + b < plen:
            t |= np.uint64(buf[start + HEADER_V2 + off + b]) << np.uint64(8 * b)
    return np.int64(t)


@kernel
def put_uint(buf: np.ndarray, at: int, value: np.uint64, size: int) -> None:
    """For compiled writers of payloads: `value` as a little-endian unsigned integer of `size` bytes."""
    for b in range(size):
        buf[at + b] = (value >> np.uint64(8 * b)) & np.uint64(0xFF)


@kernel
def put_bytes(buf: np.ndarray, at: int, src: np.ndarray, start: int, count: int) -> None:
    """For compiled writers of payloads: src[start:start + count] (bytes, e.g. a float32 array's view)."""
    for b in range(count):
        buf[at + b] = src[start + b]


pack_payloads = pack_kernel
"""The packing kernel itself, for compiled callers that write their payloads in their own kernel
(`pack_frames` checks and lays out records for it): same arguments, same bytes."""


@kernel
def _lookup(ids: np.ndarray, msgid: int) -> int:
    """Index of msgid in the sorted ids, or -1."""
    lo, hi = 0, ids.size
    while lo < hi:
        mid = (lo + hi) >> 1
        if ids[mid] < msgid:
            lo = mid + 1
        else:
            hi = mid
    return lo if lo < ids.size and ids[lo] == msgid else -1


@kernel
def _put(t: np.ndarray, r: int, start: int, length: int, msgid: int, datagram: int, sysid: int, compid: int,
         seq: int, signed: bool, status: int) -> None:
    row = t[r]
    row.start = start
    row.length = length
    row.msgid = msgid
    row.datagram = datagram
    row.sysid = sysid
    row.compid = compid
    row.seq = seq
    row.signed = signed
    row.ok = status == _OK
    row.status = status


@kernel
def _scan_kernel(buf: np.ndarray, bounds: np.ndarray, ids: np.ndarray, crc_extra: np.ndarray,
                 max_failures: int, capacity: int) -> np.ndarray:
    """`scan`'s loop, per datagram buf[bounds[d]:bounds[d + 1]], as `sitl_plant.wire.link.Link.decode` walks one:
    garbage is skipped to the next magic byte; a frame pymavlink would decode is stepped over; any other
    frame start is a failure, and the search goes on one byte later, up to max_failures + 1 of them."""
    for d in range(bounds.size - 1):
        if bounds[d] > bounds[d + 1] or bounds[d] < 0 or bounds[d + 1] > buf.size:
            raise ValueError("datagram offsets must be non-decreasing and within the buffer")
    t = np.empty(capacity, INDEX_DTYPE)
    r = 0
    for d in range(bounds.size - 1):
        i, end = bounds[d], bounds[d + 1]
        failures = 0
        while i < end:
            b = buf[i]
            if b != MAGIC_V2 and b != MAGIC_V1:
                j = i + 1
                while j < end and buf[j] != MAGIC_V2 and buf[j] != MAGIC_V1:
                    j += 1
                _put(t, r, i, j - i, -1, d, 0, 0, 0, False, _GARBAGE)
                r += 1
                i = j
                continue
            avail = end - i
            total = avail + 1  # unknown length: truncated
            mid, sy, co, sq, sig = -1, 0, 0, 0, False
            st = _TRUNCATED
            if b == MAGIC_V2:
                if avail >= 3:
                    flags = buf[i + 2]
                    sig = (flags & 1) != 0
                    total = HEADER_V2 + 2 + buf[i + 1] + (SIGNATURE_LEN if sig else 0)
                    if avail >= HEADER_V2:
                        sq, sy, co = buf[i + 4], buf[i + 5], buf[i + 6]
                        mid = np.int64(buf[i + 7]) | (np.int64(buf[i + 8]) << 8) | (np.int64(buf[i + 9]) << 16)
                    if flags & 0xFE:
                        st = _BAD_FLAGS
                    elif total <= avail:
                        k = _lookup(ids, mid)
                        if k < 0:
                            st = _UNKNOWN
                        else:
                            e = i + HEADER_V2 + buf[i + 1]
                            crc = _crc_byte(crc_extra[k], _crc(buf, i + 1, e, 0xFFFF))
                            st = _OK if crc == (np.int64(buf[e]) | (np.int64(buf[e + 1]) << 8)) else _BAD_CRC
            elif avail >= 2:
                total = HEADER_V1 + 2 + buf[i + 1]
                if avail >= HEADER_V1:
                    sq, sy, co, mid = buf[i + 2], buf[i + 3], buf[i + 4], buf[i + 5]
                if total <= avail:
                    k = _lookup(ids, mid)
                    if k < 0:
                        st = _V1  # pymavlink returns MAVLink_unknown without a CRC check
                    else:
                        e = i + HEADER_V1 + buf[i + 1]
                        crc = _crc_byte(crc_extra[k], _crc(buf, i + 1, e, 0xFFFF))
                        st = _V1 if crc == (np.int64(buf[e]) | (np.int64(buf[e + 1]) << 8)) else _BAD_CRC
            _put(t, r, i, min(total, avail), mid, d, sy, co, sq, sig, st)
            r += 1
            if st == _OK or st == _V1 or st == _UNKNOWN:  # noqa: SIM109 (numba: no tuple `in`)
                i += total
                continue
            failures += 1
            i += 1  # resync one byte on: the length byte itself may be what is corrupt
            if failures > max_failures:
                if i < end:
                    _put(t, r, i, end - i, -1, d, 0, 0, 0, False, _SKIPPED)
                    r += 1
                break
    return t[:r]


@kernel
def rows_kernel(t: np.ndarray, msgid: int) -> np.ndarray:
    out = np.empty(t.size, np.int64)
    k = 0
    for r in range(t.size):
        if t[r].ok and t[r].msgid == msgid:
            out[k] = r
            k += 1
    return out[:k]


@kernel
def extract_kernel(buf: np.ndarray, t: np.ndarray, rows: np.ndarray, want: int, itemsize: int) -> np.ndarray:
    out = np.zeros(rows.size * itemsize, np.uint8)  # zeros: what MAVLink 2 truncation dropped
    for r in range(rows.size):
        row = rows[r]
        if row < 0 or row >= t.size:
            raise IndexError("row out of range of the index")
        if not t[row].ok or t[row].msgid != want:
            raise ValueError("row is not a good frame of this message (ok, and the layout's msgid)")
        s = t[row].start
        if s + HEADER_V2 + 2 > buf.size or buf[s] != MAGIC_V2 or s + HEADER_V2 + 2 + buf[s + 1] > buf.size:
            raise ValueError("the buffer is not the one that was scanned")
        n = min(np.int64(buf[s + 1]), itemsize)  # longer (newer extensions): cut, as pymavlink does
        out[r * itemsize:r * itemsize + n] = buf[s + HEADER_V2:s + HEADER_V2 + n]
    return out
