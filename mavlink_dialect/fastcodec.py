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

import numpy as np
from numpy.typing import ArrayLike

from mavlink_dialect.kernels import (
    INDEX_DTYPE,
    MAX_FAILURES,
    FrameStatus,
    extract_kernel,
    pack_kernel,
    rows_kernel,
    scan_table,
)

__all__ = ["INDEX_DTYPE", "FrameIndex", "FrameStatus", "KnownMessages", "MessageLayout", "extract",
           "join_datagrams", "pack_frames", "scan", "warm_up"]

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
        return rows_kernel(self.table, msgid)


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
    out, offsets = pack_kernel(payloads, _meta(tuple(lay for lay, _ in parts)), seq_c,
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
    `sitl_plant.wire.link.Link.decode`'s: garbage skipped to the next 0xFD/0xFE, after a failed frame start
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
    return extract_kernel(_as_bytes_array(buf), index.table, r, layout.msgid,
                           layout.dtype.itemsize).view(layout.dtype)


def warm_up() -> None:
    """Load (or, the first time, compile: seconds) every kernel, so no real-time loop pays for it."""
    from mavlink_dialect import mavlink

    layout = MessageLayout.of(mavlink.MAVLink_heartbeat_message)
    rec = layout.records(2)
    buf, offsets = pack_frames([(layout, rec), (layout, rec)], np.zeros(2, np.uint8), 1, 1)
    index = scan(buf, None, offsets)
    extract(buf, index, index.rows(layout.msgid), layout)
