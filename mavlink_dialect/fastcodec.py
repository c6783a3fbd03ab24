"""A batch MAVLink 2 codec for the few hot messages: byte-identical to pymavlink, much faster on batches.

pymavlink packs a message in a few microseconds and parses one in about eight: at a hundred vehicles
and 100 Hz that is most of a core. Here whole fleets are packed and parsed per call (a few us per call,
a fraction of a us per frame; `benchmarks/bench_codec.py` has the figures): payloads are
numpy structured arrays in wire order (one record per vehicle), and the byte loops (CRC-16/MCRF4XX
with crc_extra, headers, MAVLink 2 trailing-zero truncation, frame scanning) are numba kernels.

Single source of truth: every layout (msg id, crc_extra, wire-order fields and types, array lengths,
payload length with extensions) is read at run time from the mavgen-generated pymavlink classes
(``mavlink_dialect.generated.skein``), so a change to ``skein.xml`` plus regeneration is all a message
needs; nothing is written per message here.

    from mavlink_dialect import fastcodec as fc, mavlink
    ATT = fc.MessageLayout.of(mavlink.MAVLink_attitude_message)
    att = ATT.records(n); att["roll"] = ...                       # fill, one row per vehicle
    buf, off = fc.pack_frames([(ATT, att), (LPN, lpn)], seq, sysid, compid)
    for i in range(n): sock.sendto(memoryview(buf)[off[i]:off[i + 1]], addr[i])

    buf, offsets = fc.join_datagrams(received)                   # or one datagram, offsets None
    index = fc.scan(buf, known, offsets)
    att = fc.extract(buf, index, index.rows(ATT.msgid), ATT)      # att["roll"][k]: row k's roll
    rest = ~index.ok                                              # route to pymavlink / count

Limits: only unsigned MAVLink 2 frames are packed (signed links keep packing with pymavlink and
`mavlink_dialect.signing`); `scan` reports signed frames (``signed``, signature included in
``length``) but never verifies signatures, so a caller on a signed link must verify each frame.
MAVLink 1 frames are recognised and stepped over, but left to pymavlink.

Numba compiles each kernel on its first call (seconds) and caches it on disk (``cache=True``);
importing this module compiles nothing. Call `warm_up` before a real-time loop.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numba import njit
from numpy.typing import ArrayLike

__all__ = ["INDEX_DTYPE", "FrameIndex", "FrameStatus", "KnownMessages", "MessageLayout", "extract",
           "join_datagrams", "pack_frames", "scan", "warm_up"]

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
HEADER_V2 = 10
HEADER_V1 = 6
SIGNATURE_LEN = 13
MAX_FAILURES = 32
"""Failed frame starts tried per datagram before the rest of it is skipped (as `sitl_plant.link`)."""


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

# --- layouts, from the generated module ----------------------------------------------------------

_NUMPY_OF_CODE = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "Q": "<u8", "q": "<i8",
                  "f": "<f4", "d": "<f8"}
_CODE_OF_TYPE = {"uint8_t": "B", "int8_t": "b", "uint16_t": "H", "int16_t": "h", "uint32_t": "I", "int32_t": "i",
                 "uint64_t": "Q", "int64_t": "q", "float": "f", "double": "d"}
_TOKEN = re.compile(r"(\d*)([a-zA-Z])")


def _wire_dtype(msg_class: type) -> np.dtype:
    """The payload's structured dtype, from the class's struct format (the wire layout pymavlink packs),
    checked field by field against its names, C types and array lengths."""
    fmt: str = msg_class.unpacker.format
    names: list[str] = msg_class.ordered_fieldnames
    ctype = dict(zip(msg_class.fieldnames, msg_class.fieldtypes, strict=True))
    tokens = _TOKEN.findall(fmt[1:])
    if fmt[0] != "<" or "".join(c + k for c, k in tokens) != fmt[1:] or len(tokens) != len(names):
        raise ValueError(f"{msg_class.msgname}: unexpected struct format {fmt!r}")
    fields: list[tuple] = []
    for name, (count, code), alen in zip(names, tokens, msg_class.array_lengths, strict=True):
        n = int(count) if count else 0
        t = ctype[name]
        if code in "sc":  # char[n] packs as one 'ns' bytes field, a lone char as 'c'
            ok = t == "char" and n == alen
            fields.append((name, f"S{max(n, 1)}"))
        else:
            ok = _CODE_OF_TYPE.get(t) == code and n == alen
            fields.append((name, _NUMPY_OF_CODE[code], (n,)) if n else (name, _NUMPY_OF_CODE[code]))
        if not ok:
            raise ValueError(f"{msg_class.msgname}.{name}: format {count}{code} disagrees with {t}[{alen}]")
    dtype = np.dtype(fields)  # packed: no alignment padding, as on the wire
    if dtype.itemsize != msg_class.unpacker.size or dtype.itemsize > 255:
        raise ValueError(f"{msg_class.msgname}: payload of {dtype.itemsize} bytes, struct says "
                         f"{msg_class.unpacker.size}")
    return dtype


@dataclass(frozen=True)
class MessageLayout:
    """One message type as the codec sees it. ``dtype`` is the payload in wire order, little endian;
    ``dtype.itemsize`` is the full payload length (extensions included). Char arrays are ``S<n>``
    fields (bytes, trailing NULs dropped on read, as pymavlink does); arrays are subarray fields."""

    name: str
    msgid: int
    crc_extra: int
    dtype: np.dtype

    @classmethod
    def of(cls, msg_class: type) -> MessageLayout:
        """The layout of a generated ``MAVLink_<name>_message`` class (cached: one object per class)."""
        return _layout_of(msg_class)

    def records(self, n: int) -> np.ndarray:
        """A zeroed structured array of n payloads to fill (one per vehicle)."""
        return np.zeros(n, self.dtype)


@functools.cache
def _layout_of(msg_class: type) -> MessageLayout:
    return MessageLayout(msg_class.msgname, int(msg_class.id), int(msg_class.crc_extra), _wire_dtype(msg_class))


@dataclass(frozen=True, eq=False)
class KnownMessages:
    """Per known msgid (sorted ``ids``), its ``crc_extra`` and full payload ``length``: what `scan` needs
    to check a CRC, in arrays numba can search.

    There is no minimum length: MAVLink 2 truncation makes any length from 0 up valid, pymavlink pads
    whatever it gets (MAVLink 1 too), and mavgen's Python output does not say where extensions begin
    (the only hint, crc_extra over a prefix of the fields, is ambiguous for some messages). Longer
    payloads than ``length`` are accepted, as pymavlink does (a newer dialect's extensions)."""

    ids: np.ndarray
    crc_extra: np.ndarray
    length: np.ndarray

    @classmethod
    def of(cls, msg_classes: Iterable[type] | None = None) -> KnownMessages:
        """The table for these generated message classes; None: every message of the Skein dialect."""
        if msg_classes is None:
            return _dialect_known()
        table = sorted({int(c.id): (int(c.crc_extra), int(c.unpacker.size)) for c in msg_classes}.items())
        ids = np.array([k for k, _ in table], np.int64)
        crc = np.array([v[0] for _, v in table], np.int64)
        length = np.array([v[1] for _, v in table], np.int64)
        for a in (ids, crc, length):
            a.flags.writeable = False
        return cls(ids, crc, length)


@functools.cache
def _dialect_known() -> KnownMessages:
    from mavlink_dialect import mavlink

    return KnownMessages.of(mavlink.mavlink_map.values())


INDEX_DTYPE = np.dtype([("start", "<i8"), ("length", "<i4"), ("msgid", "<i4"), ("datagram", "<i4"),
                        ("sysid", "u1"), ("compid", "u1"), ("seq", "u1"), ("signed", "?"), ("ok", "?"),
                        ("status", "i1")])
"""One row of a `FrameIndex` (one structured array: the kernel returns one object, not ten)."""


def _column(name: str) -> property:
    def get(self: FrameIndex) -> np.ndarray:
        return self.table[name]  # a view: no copy

    return property(get, doc=f"The {name} of every row (a view of ``table``).")


@dataclass(frozen=True, eq=False)
class FrameIndex:
    """What `scan` found, one row per frame or rejected stretch, in buffer order. ``table`` holds the rows
    (`INDEX_DTYPE`); each column is also an attribute, one entry per row:

    - ``start``, ``length``: the bytes (signature included); ``datagram``: which datagram they are in;
    - ``msgid`` (-1 when the header is cut), ``sysid``, ``compid``, ``seq`` (0 when cut): from the header,
      also for rejected frames (diagnostics);
    - ``signed``: incompatibility flag 1; ``status``: a `FrameStatus`; ``ok``: status is OK.
    """

    table: np.ndarray

    start = _column("start")
    length = _column("length")
    msgid = _column("msgid")
    datagram = _column("datagram")
    sysid = _column("sysid")
    compid = _column("compid")
    seq = _column("seq")
    signed = _column("signed")
    ok = _column("ok")
    status = _column("status")

    def __len__(self) -> int:
        return int(self.table.size)

    def rows(self, msgid: int) -> np.ndarray:
        """The rows of the good frames of one message id, in buffer order (for `extract`)."""
        return _rows_kernel(self.table, msgid)


# --- kernels -------------------------------------------------------------------------------------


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


@njit(cache=True)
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


@njit(cache=True)
def _crc_byte(b: int, crc: int) -> int:
    return (crc >> 8) ^ _T[0, (crc ^ b) & 0xFF]


@njit(cache=True)
def _pack_kernel(payloads: np.ndarray, meta: np.ndarray, seq: np.ndarray, sysid: np.ndarray,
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


@njit(cache=True)
def scan_table(buf: np.ndarray, bounds: np.ndarray, ids: np.ndarray, crc_extra: np.ndarray,
               max_failures: int) -> np.ndarray:
    """`scan` for compiled callers (a read-only uint8 buffer, int64 bounds, `KnownMessages` arrays):
    the `FrameIndex` table."""
    nd = bounds.size - 1
    # Rows: accepted frames are >= 8 bytes, at most max_failures + 1 failures and one SKIPPED per
    # datagram, and garbage rows only between the others; and never more rows than bytes.
    capacity = min(buf.size, buf.size // 4 + nd * (2 * max_failures + 4))
    return _scan_kernel(buf, bounds, ids, crc_extra, max_failures, capacity)


@njit(cache=True)
def payload_f32(buf: np.ndarray, start: int, off: int) -> float:
    """For compiled readers of `scan`ned frames: the little-endian float32 at payload offset `off` of
    the MAVLink 2 frame starting at `start`, zero where its truncation cut it (pymavlink's padding)."""
    plen = np.int64(buf[start + 1])
    b = np.zeros(4, np.uint8)
    for j in range(4):
        if off + j < plen:
            b[j] = buf[start + HEADER_V2 + off + j]
    return float(b.view(np.float32)[0])


@njit(cache=True)
def payload_uint(buf: np.ndarray, start: int, off: int, size: int) -> int:
    """`payload_f32` for a little-endian unsigned integer of `size` bytes (1 to 8; 8 read as int64)."""
    plen = np.int64(buf[start + 1])
    t = np.uint64(0)
    for b in range(size):
        if off + b < plen:
            t |= np.uint64(buf[start + HEADER_V2 + off + b]) << np.uint64(8 * b)
    return np.int64(t)


pack_payloads = _pack_kernel
"""The packing kernel itself, for compiled callers that write their payloads in their own kernel
(`pack_frames` checks and lays out records for it): same arguments, same bytes."""


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def _scan_kernel(buf: np.ndarray, bounds: np.ndarray, ids: np.ndarray, crc_extra: np.ndarray,
                 max_failures: int, capacity: int) -> np.ndarray:
    """`scan`'s loop, per datagram buf[bounds[d]:bounds[d + 1]], as `sitl_plant.link.Link.decode` walks one:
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


@njit(cache=True)
def _rows_kernel(t: np.ndarray, msgid: int) -> np.ndarray:
    out = np.empty(t.size, np.int64)
    k = 0
    for r in range(t.size):
        if t[r].ok and t[r].msgid == msgid:
            out[k] = r
            k += 1
    return out[:k]


@njit(cache=True)
def _extract_kernel(buf: np.ndarray, t: np.ndarray, rows: np.ndarray, want: int, itemsize: int) -> np.ndarray:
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


# --- API -----------------------------------------------------------------------------------------


def _u8_vector(x: ArrayLike, n: int, what: str) -> np.ndarray:
    """A writable contiguous uint8 vector of n (one kernel signature whatever the caller passes)."""
    if isinstance(x, np.ndarray) and x.dtype == np.uint8 and x.shape == (n,) and x.flags.c_contiguous \
            and x.flags.writeable:
        return x
    if isinstance(x, int | np.integer) and 0 <= x <= 255:
        a = np.empty(n, np.uint8)
        a.fill(x)  # faster than np.full for small n
        return a
    a = np.asarray(x)
    if a.dtype.kind not in "iu" or (a.size and (a.min() < 0 or a.max() > 255)):
        raise ValueError(f"{what} must be integers in 0..255")
    return np.array(np.broadcast_to(a, (n,)), np.uint8)


_META: dict[tuple[int, ...], tuple[tuple[MessageLayout, ...], np.ndarray]] = {}


def _meta(layouts: tuple[MessageLayout, ...]) -> np.ndarray:
    """(length, msgid, crc_extra) per part, cached per sequence of layouts."""
    key = tuple(map(id, layouts))
    hit = _META.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], layouts, strict=True)):
        return hit[1]
    meta = np.array([(lay.dtype.itemsize, lay.msgid, lay.crc_extra) for lay in layouts], np.int64).reshape(-1, 3)
    if len(_META) > 256:
        _META.clear()
    _META[key] = layouts, meta
    return meta


def pack_frames(parts: Sequence[tuple[MessageLayout, np.ndarray]], seq: np.ndarray, sysid: ArrayLike,
                compid: ArrayLike) -> tuple[bytes, np.ndarray]:
    """One datagram per vehicle i: a MAVLink 2 frame per part (``parts[j][1][i]`` is vehicle i's record of
    message j, in that order) with sequence numbers seq[i], seq[i] + 1, ... (mod 256).

    Returns (buffer, offsets): datagram i is ``buffer[offsets[i]:offsets[i + 1]]``. ``seq`` (uint8, one
    per vehicle) is advanced in place by ``len(parts)``; ``sysid`` and ``compid`` are per vehicle or one
    value for all. Byte-identical to pymavlink's ``msg.pack(mav)`` for each frame with that seq, sysid and
    compid. Unsigned frames only: a signed link packs with pymavlink (`mavlink_dialect.signing`)."""
    if not isinstance(seq, np.ndarray) or seq.dtype != np.uint8 or seq.ndim != 1 or not seq.flags.writeable:
        raise TypeError("seq must be a writable 1-D uint8 array (advanced in place)")
    n = seq.shape[0]
    blocks = []
    for j, (layout, rec) in enumerate(parts):
        if not isinstance(rec, np.ndarray) or rec.dtype != layout.dtype or rec.shape != (n,):
            raise TypeError(f"part {j}: expected {n} records of {layout.name}'s dtype")
        blocks.append(rec.view(np.uint8) if rec.flags.c_contiguous else np.ascontiguousarray(rec).view(np.uint8))
    if not blocks:
        return b"", np.zeros(n + 1, np.int64)
    payloads = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
    if not payloads.flags.writeable:
        payloads = payloads.copy()
    seq_c = seq if seq.flags.c_contiguous else seq.copy()
    out, offsets = _pack_kernel(payloads, _meta(tuple(lay for lay, _ in parts)), seq_c,
                                _u8_vector(sysid, n, "sysid"), _u8_vector(compid, n, "compid"))
    if seq_c is not seq:
        seq[:] = seq_c
    return out.tobytes(), offsets


def _as_bytes_array(buf: bytes | bytearray | memoryview | np.ndarray) -> np.ndarray:
    """A read-only uint8 array over buf, no copy (read-only always: one kernel signature)."""
    if isinstance(buf, np.ndarray):
        if buf.dtype != np.uint8 or buf.ndim != 1:
            raise TypeError("a buffer array must be 1-D uint8")
        a = np.ascontiguousarray(buf)
        if not a.flags.writeable:
            return a
        a = a.view()
    else:
        a = np.frombuffer(buf, np.uint8)  # a new array object: its flag is ours to clear
    a.flags.writeable = False
    return a


def join_datagrams(datagrams: Sequence[bytes | bytearray | memoryview]) -> tuple[bytes, np.ndarray]:
    """Datagrams received one by one as one buffer and its bounds, for one `scan` of them all."""
    if len(datagrams) == 1:  # the lockstep case: one datagram a period
        return bytes(datagrams[0]), np.array([0, len(datagrams[0])], np.int64)
    offsets = np.zeros(len(datagrams) + 1, np.int64)
    np.cumsum([len(d) for d in datagrams], out=offsets[1:])
    return b"".join(datagrams), offsets


def scan(buf: bytes | bytearray | memoryview | np.ndarray, known: KnownMessages | None = None,
         offsets: ArrayLike | None = None, max_failures: int = MAX_FAILURES) -> FrameIndex:
    """Every MAVLink frame and rejected stretch in a buffer of one or many concatenated datagrams.

    ``offsets`` (N + 1, as `pack_frames` returns) bounds the datagrams: frames never span them and each
    gets its own failure budget; None: the buffer is one datagram. ``known``: ids whose CRC is checked
    (None: the whole Skein dialect); other ids come out UNKNOWN_ID. A frame is OK when pymavlink would
    decode it as that known MAVLink 2 message (signatures are flagged, not verified). The walk is
    `sitl_plant.link.Link.decode`'s: garbage skipped to the next 0xFD/0xFE, after a failed frame start
    one byte on, and after ``max_failures`` of them the rest of the datagram is SKIPPED, so work and
    rows stay linear in the input, whatever it is."""
    a = _as_bytes_array(buf)
    k = known if known is not None else _dialect_known()
    if offsets is None:
        bounds = np.array([0, a.size], np.int64)
    else:
        bounds = offsets if isinstance(offsets, np.ndarray) and offsets.dtype == np.int64 and \
            offsets.flags.c_contiguous else np.ascontiguousarray(offsets, dtype=np.int64)
        if bounds.ndim != 1 or bounds.size < 1:
            raise ValueError("offsets must be 1-D with at least one entry")
        if not bounds.flags.writeable:
            bounds = bounds.copy()
    if max_failures < 0:
        raise ValueError("max_failures must be >= 0")
    return FrameIndex(scan_table(a, bounds, k.ids, k.crc_extra, max_failures))


def extract(buf: bytes | bytearray | memoryview | np.ndarray, index: FrameIndex, rows: ArrayLike,
            layout: MessageLayout) -> np.ndarray:
    """The payloads of the given rows of ``index`` (scanned from this ``buf``; all OK frames of
    ``layout``'s msgid, e.g. ``index.rows(layout.msgid)``), zero-padded back to full length (MAVLink 2
    truncation), as a structured array of ``layout.dtype``. ValueError for any other row."""
    r = rows if isinstance(rows, np.ndarray) and rows.dtype == np.int64 and rows.flags.c_contiguous \
        and rows.flags.writeable else np.array(rows, dtype=np.int64)
    if r.ndim != 1:
        raise ValueError("rows must be 1-D")
    return _extract_kernel(_as_bytes_array(buf), index.table, r, layout.msgid,
                           layout.dtype.itemsize).view(layout.dtype)


def warm_up() -> None:
    """Load (or, the first time, compile: seconds) every kernel, so no real-time loop pays for it."""
    from mavlink_dialect import mavlink

    layout = MessageLayout.of(mavlink.MAVLink_heartbeat_message)
    rec = layout.records(2)
    buf, offsets = pack_frames([(layout, rec), (layout, rec)], np.zeros(2, np.uint8), 1, 1)
    index = scan(buf, None, offsets)
    extract(buf, index, index.rows(layout.msgid), layout)
