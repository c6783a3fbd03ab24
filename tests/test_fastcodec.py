"""The batch codec against pymavlink: byte-identical packing, identical decoding, identical judgement of
corrupt input (a reference walk that asks pymavlink's own decoder about every frame start), and a fuzz.

Values are random with the edge cases mixed in: zeros (and zero tails, cut at every byte, so MAVLink 2
truncation is exercised), all-zero payloads, quiet NaNs of both signs, infinities, float32 extremes and
denormals, -0.0, the extremes of every integer type, char arrays with embedded NULs. (A signalling
NaN cannot go through pymavlink unchanged: Python floats quiet it; the codec itself copies bits.)
"""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavlink_dialect import fastcodec as fc
from mavlink_dialect import mavlink
from mavlink_dialect.kernels import FrameStatus as S

ROOT = Path(__file__).resolve().parents[1]
HOT = [mavlink.MAVLink_attitude_message, mavlink.MAVLink_local_position_ned_message,
       mavlink.MAVLink_skein_ground_truth_message, mavlink.MAVLink_thrust_torque_target_message,
       mavlink.MAVLink_heartbeat_message, mavlink.MAVLink_set_attitude_target_message]
ALL = sorted(mavlink.mavlink_map.values(), key=lambda c: c.id)
KNOWN = fc.KnownMessages.of()

_F32 = np.finfo(np.float32)
_FLOATS = np.array([0.0, -0.0, np.inf, -np.inf, _F32.max, -_F32.max, _F32.tiny, _F32.smallest_subnormal,
                    -_F32.smallest_subnormal, 1.0, -1.0], np.float32)
_QNANS = np.frombuffer(bytes.fromhex("0000c07f" "0000c0ff" "4523c17f" "ffffffff"), np.float32)


def _values(rng: np.random.Generator, dt: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    if dt.kind == "S":
        raw = rng.integers(0, 256, (*shape, dt.itemsize), dtype=np.uint8)
        raw[rng.random(raw.shape) < 0.3] = 0  # embedded and trailing NULs
        return raw.view(dt).reshape(shape)
    if dt.kind == "f":
        v = (rng.standard_normal(shape) * 10.0 ** rng.integers(-6, 8, shape)).astype(dt)
        pick = rng.random(shape)
        v[pick < 0.3] = rng.choice(_FLOATS, (pick < 0.3).sum()).astype(dt)
        v[(pick >= 0.3) & (pick < 0.4)] = rng.choice(_QNANS, ((pick >= 0.3) & (pick < 0.4)).sum()).astype(dt)
        return v
    info = np.iinfo(dt)
    v = rng.integers(info.min, info.max, shape, dtype=dt.newbyteorder("="), endpoint=True)
    pick = rng.random(shape)
    v[pick < 0.3] = rng.choice(np.array([0, 1, info.min, info.max, info.max - 1], dt), (pick < 0.3).sum())
    return v.astype(dt)


def random_records(layout: fc.MessageLayout, n: int, rng: np.random.Generator) -> np.ndarray:
    rec = layout.records(n)
    for name in layout.dtype.names:
        sub = layout.dtype[name]
        rec[name] = _values(rng, sub.base, (n, *sub.shape))
    raw = rec.view(np.uint8).reshape(n, layout.dtype.itemsize)
    for i in range(n):
        u = rng.random()
        if u < 0.15:
            raw[i] = 0  # all-zero payload: one byte kept
        elif u < 0.5:
            raw[i, rng.integers(0, layout.dtype.itemsize + 1):] = 0  # a zero tail cut at any byte
    return rec


def to_pymavlink(cls: type, rec: np.void) -> mavlink.MAVLink_message:
    args = []
    for name in cls.fieldnames:
        v = rec[name]
        args.append(bytes(v) if isinstance(v, bytes) else v.tolist())
    return cls(*args)


def pymavlink_pack(msg: mavlink.MAVLink_message, seq: int, sysid: int, compid: int, **kw) -> bytes:
    mav = mavlink.MAVLink(None, sysid, compid)
    mav.seq = seq
    return msg.pack(mav, **kw)


def assert_same_value(got, want, what: str) -> None:
    """Exact, NaN-aware (NaN equals NaN), and -0.0 is not 0.0."""
    g = np.asarray(got)
    w = np.asarray(want, dtype=g.dtype) if g.dtype.kind != "S" else np.asarray(want)
    if g.dtype.kind == "f":
        assert g.shape == w.shape and np.array_equal(g, w, equal_nan=True), what
        assert np.array_equal(np.signbit(g), np.signbit(w)), what
    else:
        assert np.array_equal(g, w), what


def assert_message_equals_record(msg: mavlink.MAVLink_message, rec: np.void, cls: type) -> None:
    assert msg.get_type() == cls.msgname
    for name in cls.fieldnames:
        want = getattr(msg, f"_{name}_raw", getattr(msg, name))  # char arrays: the bytes, NULs stripped
        assert_same_value(rec[name], want, f"{cls.msgname}.{name}")


def _tuples(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    seq = rng.integers(0, 256, n).astype(np.uint8)
    seq[: min(n, 3)] = [255, 254, 0][: min(n, 3)]  # wrap-around
    return seq, rng.integers(0, 256, n).astype(np.uint8), rng.integers(0, 256, n).astype(np.uint8)


# --- layouts -------------------------------------------------------------------------------------


def test_layouts_are_the_xml_wire_layouts() -> None:
    """Derived from the generated classes, checked against the XML as mavparse reads it."""
    from pymavlink.generator import mavparse

    xml = {}
    with contextlib.redirect_stdout(io.StringIO()):  # mavparse's warnings about the standard enums
        for name in ("skein", "common", "standard", "minimal"):
            xml.update({m.id: m for m in mavparse.MAVXML(str(ROOT / "mavlink_dialect" / f"{name}.xml"), "2.0").message})
    assert set(xml) == {c.id for c in ALL}
    np_of = {"float": "f4", "double": "f8", "char": "S", "int8_t": "i1", "uint8_t": "u1", "int16_t": "i2",
             "uint16_t": "u2", "int32_t": "i4", "uint32_t": "u4", "int64_t": "i8", "uint64_t": "u8"}
    for cls in ALL:
        lay = fc.MessageLayout.of(cls)
        m = xml[cls.id]
        assert (lay.name, lay.msgid, lay.crc_extra) == (m.name, m.id, m.crc_extra)
        assert lay.dtype.itemsize == m.wire_length
        assert list(lay.dtype.names) == [f.name for f in m.ordered_fields]
        for f in m.ordered_fields:
            sub = lay.dtype.fields[f.name][0]
            assert lay.dtype.fields[f.name][1] == f.wire_offset
            if f.type == "char":
                assert sub == np.dtype(f"S{max(f.array_length, 1)}")
            else:
                assert sub.base.str.lstrip("<|") == np_of[f.type]
                assert sub.shape == ((f.array_length,) if f.array_length else ())
        assert fc.MessageLayout.of(cls) is lay
    i = np.searchsorted(KNOWN.ids, 53001)
    assert KNOWN.ids[i] == 53001 and KNOWN.crc_extra[i] == 42 and KNOWN.length[i] == 102


# --- packing -------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", HOT, ids=lambda c: c.msgname)
def test_pack_is_pymavlink_pack_and_pymavlink_parses_it(cls: type) -> None:
    rng = np.random.default_rng(cls.id)
    lay = fc.MessageLayout.of(cls)
    n = 300
    rec = random_records(lay, n, rng)
    seq, sysid, compid = _tuples(rng, n)
    seq0 = seq.copy()
    buf, off = fc.pack_frames([(lay, rec)], seq, sysid, compid)
    assert off[0] == 0 and off[-1] == len(buf) and isinstance(buf, bytes)
    assert np.array_equal(seq, (seq0.astype(int) + 1) % 256)
    lengths = set()
    for i in range(n):
        frame = buf[off[i]:off[i + 1]]
        msg = to_pymavlink(cls, rec[i])
        assert frame == pymavlink_pack(msg, int(seq0[i]), int(sysid[i]), int(compid[i])), (i, rec[i])
        got = mavlink.MAVLink(None).parse_buffer(frame)
        assert got is not None and len(got) == 1
        m = got[0]
        assert (m.get_seq(), m.get_srcSystem(), m.get_srcComponent()) == (seq0[i], sysid[i], compid[i])
        assert_message_equals_record(m, rec[i], cls)
        lengths.add(frame[1])
    assert 1 in lengths and lay.dtype.itemsize in lengths and len(lengths) > 3  # truncation was exercised


def test_pack_every_message_of_the_dialect() -> None:
    rng = np.random.default_rng(7)
    for cls in ALL:
        lay = fc.MessageLayout.of(cls)
        rec = random_records(lay, 6, rng)
        seq, sysid, compid = _tuples(rng, 6)
        seq0 = seq.copy()
        buf, off = fc.pack_frames([(lay, rec)], seq, sysid, compid)
        for i in range(6):
            want = pymavlink_pack(to_pymavlink(cls, rec[i]), int(seq0[i]), int(sysid[i]), int(compid[i]))
            assert buf[off[i]:off[i + 1]] == want, cls.msgname


def test_multi_message_datagrams() -> None:
    """Each datagram: one frame per part, seq counting up across them (and wrapping)."""
    rng = np.random.default_rng(1)
    n = 40
    layouts = [fc.MessageLayout.of(c) for c in [*HOT, mavlink.MAVLink_attitude_message]]
    recs = [random_records(lay, n, rng) for lay in layouts]
    seq, sysid, _ = _tuples(rng, n)
    seq0 = seq.copy()
    buf, off = fc.pack_frames(list(zip(layouts, recs, strict=True)), seq, sysid, 1)  # one compid for all
    assert np.array_equal(seq, (seq0.astype(int) + len(layouts)) % 256)
    for i in range(n):
        want = b"".join(pymavlink_pack(to_pymavlink(c, r[i]), (int(seq0[i]) + j) % 256, int(sysid[i]), 1)
                        for j, (c, r) in enumerate(zip([*HOT, mavlink.MAVLink_attitude_message], recs, strict=True)))
        assert buf[off[i]:off[i + 1]] == want
        msgs = mavlink.MAVLink(None).parse_buffer(want)
        assert [m.get_type() for m in msgs] == [lay.name for lay in layouts]
    empty, off0 = fc.pack_frames([], np.zeros(3, np.uint8), 1, 1)
    assert empty == b"" and list(off0) == [0, 0, 0, 0]


def test_pack_refuses_bad_arguments() -> None:
    lay = fc.MessageLayout.of(mavlink.MAVLink_attitude_message)
    other = fc.MessageLayout.of(mavlink.MAVLink_local_position_ned_message)
    with pytest.raises(TypeError):
        fc.pack_frames([(lay, lay.records(2))], np.zeros(2, np.int64), 1, 1)
    with pytest.raises(TypeError):
        fc.pack_frames([(lay, lay.records(3))], np.zeros(2, np.uint8), 1, 1)
    with pytest.raises(TypeError):
        fc.pack_frames([(lay, np.zeros(2, np.dtype([("x", "<f8")])))], np.zeros(2, np.uint8), 1, 1)
    with pytest.raises(ValueError):
        fc.pack_frames([(lay, lay.records(2))], np.zeros(2, np.uint8), [1, 256], 1)
    # Same itemsize and field count, other names: not the same layout (ATTITUDE and LPN both are <Iffffff).
    assert lay.dtype.itemsize == other.dtype.itemsize and lay.dtype != other.dtype
    with pytest.raises(TypeError):
        fc.pack_frames([(lay, other.records(2))], np.zeros(2, np.uint8), 1, 1)


# --- parsing -------------------------------------------------------------------------------------


def _pymavlink_datagrams(rng: np.random.Generator, n: int, classes: list[type]) -> tuple[list[bytes], list[list]]:
    """n datagrams of 1-4 pymavlink-packed frames of random classes; and the records they came from."""
    grams, recs = [], []
    for _ in range(n):
        frames, rs = [], []
        for cls in rng.choice(np.array(classes, dtype=object), rng.integers(1, 5)):
            lay = fc.MessageLayout.of(cls)
            r = random_records(lay, 1, rng)[0]
            frames.append(pymavlink_pack(to_pymavlink(cls, r), *(int(x) for x in rng.integers(0, 256, 3))))
            rs.append((cls, r))
        grams.append(b"".join(frames))
        recs.append(rs)
    return grams, recs


@pytest.mark.slow
@pytest.mark.parametrize("classes", [HOT, ALL], ids=["hot", "all"])
def test_scan_and_extract_give_pymavlink_values(classes: list[type]) -> None:
    rng = np.random.default_rng(len(classes))
    grams, _ = _pymavlink_datagrams(rng, 400, classes)
    buf, offsets = fc.join_datagrams(grams)
    assert buf == b"".join(grams) and list(offsets) == list(np.cumsum([0, *map(len, grams)]))
    for data in (buf, bytearray(buf), memoryview(buf), np.frombuffer(buf, np.uint8)):
        index = fc.scan(data, KNOWN, offsets)
        assert index.ok.all() and (index.status == S.OK).all() and not index.signed.any()
    mav = mavlink.MAVLink(None)
    want = [(d, m) for d, g in enumerate(grams) for m in mav.parse_buffer(g)]
    assert len(index) == len(want)
    assert list(index.start[1:]) == list(index.start[:-1] + index.length[:-1])  # contiguous, nothing missed
    for k, (d, m) in enumerate(want):
        assert index.datagram[k] == d and index.msgid[k] == m.get_msgId()
        assert (index.seq[k], index.sysid[k], index.compid[k]) == (m.get_seq(), m.get_srcSystem(), m.get_srcComponent())
        assert index.length[k] == len(m.get_msgbuf())
    for cls in {type(m) for _, m in want}:
        lay = fc.MessageLayout.of(cls)
        rows = index.rows(lay.msgid)
        got = fc.extract(buf, index, rows, lay)
        assert got.dtype == lay.dtype and len(got) == len(rows)
        for r, row in zip(got, rows, strict=True):
            assert_message_equals_record(want[row][1], r, cls)


def _frame(msgid: int, payload: bytes, crc_extra: int, flags: int = 0, seq: int = 0, sysid: int = 1,
           compid: int = 1) -> bytes:
    """A hand-made MAVLink 2 frame (CRC by pymavlink's x25crc), for what pymavlink will not pack."""
    head = bytes([0xFD, len(payload), flags, 0, seq, sysid, compid, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16])
    crc = mavlink.x25crc(head[1:] + payload + bytes([crc_extra])).crc
    return head + payload + crc.to_bytes(2, "little")


def judge(data: bytes, max_failures: int = fc.MAX_FAILURES) -> list[tuple[int, int, int]]:
    """The reference: (start, length, status) rows as `sitl_plant.wire.link.Link.decode` walks a datagram,
    every frame start judged by pymavlink's own decoder."""
    mav = mavlink.MAVLink(None)
    rows, i, n, failures = [], 0, len(data), 0
    while i < n:
        b = data[i]
        if b not in (0xFD, 0xFE):
            j = min([k for k in (data.find(b"\xfd", i), data.find(b"\xfe", i)) if k >= 0] or [n])
            rows.append((i, j - i, S.GARBAGE))
            i = j
            continue
        if b == 0xFD:
            total = 12 + data[i + 1] + 13 * (data[i + 2] & 1) if n - i >= 3 else None
            flags_ok = n - i < 3 or not data[i + 2] & ~1
        else:
            total, flags_ok = (8 + data[i + 1] if n - i >= 2 else None), True
        if not flags_ok:
            status = S.BAD_FLAGS
        elif total is None or i + total > n:
            status = S.TRUNCATED
        else:
            try:
                m = mav.decode(bytearray(data[i:i + total]))
            except mavlink.MAVError:
                status = S.BAD_CRC
            else:
                status = S.MAVLINK1 if b == 0xFE else S.UNKNOWN_ID if isinstance(m, mavlink.MAVLink_unknown) else S.OK
        rows.append((i, min(total or n, n - i), status))
        if status in (S.OK, S.MAVLINK1, S.UNKNOWN_ID):
            i += total
            continue
        failures += 1
        i += 1
        if failures > max_failures:
            if i < n:
                rows.append((i, n - i, S.SKIPPED))
            break
    return rows


def _rows(index: fc.FrameIndex, base: int = 0) -> list[tuple[int, int, int]]:
    return [(int(s) - base, int(n), int(t)) for s, n, t in zip(index.start, index.length, index.status, strict=True)]


def test_corrupt_input_is_judged_as_pymavlink_judges_it() -> None:
    rng = np.random.default_rng(3)
    att = fc.MessageLayout.of(mavlink.MAVLink_attitude_message)
    good = [pymavlink_pack(to_pymavlink(mavlink.MAVLink_attitude_message, r), 9, 2, 3)
            for r in random_records(att, 4, rng)]
    hb = pymavlink_pack(mavlink.MAVLink_heartbeat_message(2, 3, 4, 5, 6, 3), 1, 1, 1)
    signer = mavlink.MAVLink(None, 5, 6)
    signer.signing.secret_key, signer.signing.sign_outgoing, signer.signing.link_id = bytes(range(32)), True, 4
    signed = mavlink.MAVLink_heartbeat_message(2, 3, 4, 5, 6, 3).pack(signer)
    v1 = pymavlink_pack(mavlink.MAVLink_heartbeat_message(2, 3, 4, 5, 6, 3), 1, 1, 1, force_mavlink1=True)
    v1_unknown = bytes([0xFE, 2, 0, 1, 1, 201, 7, 7, 0, 0])  # id 201 is not in the dialect
    flip = bytearray(good[0])
    flip[15] ^= 0x10
    bad_crc = bytearray(good[1])
    bad_crc[-1] ^= 0xFF
    bad_v1 = bytearray(v1)
    bad_v1[7] ^= 1
    bad_flags = bytearray(hb)
    bad_flags[2] = 0x02
    unknown = _frame(0x123456, b"\x01\x02\x03", 0)
    long_payload = _frame(att.msgid, bytes(range(1, 35)), att.crc_extra)  # 34 > 28 bytes: accepted, cut
    empty = _frame(att.msgid, b"", att.crc_extra)
    sig_forged = bytearray(signed)
    sig_forged[-1] ^= 1  # CRC still good: pymavlink without the key decodes it, signing must refuse it
    cases = {
        "good": good[0] + hb + signed,
        "bit flip then good": bytes(flip) + good[2],
        "bad crc": bytes(bad_crc) + hb,
        "garbage prefix": b"\x00\x13garbage\xfd" + good[3],
        "truncated": good[0] + hb[:-3],
        "cut header": good[0] + b"\xfd\x05",
        "lone magic": b"\xfe",
        "unknown id": unknown + hb,
        "mavlink 1": v1 + v1_unknown + bytes(bad_v1) + hb,
        "bad flags": bytes(bad_flags) + signed,
        "long and empty payloads": long_payload + empty,
        "forged signature": bytes(sig_forged),
    }
    for what, data in cases.items():
        index = fc.scan(data, KNOWN)
        assert _rows(index) == judge(data), what
        assert list(index.ok) == [s == S.OK for s in index.status], what
    index = fc.scan(cases["good"], KNOWN)
    assert list(index.signed) == [False, False, True] and index.length[2] == len(signed)
    assert (index.sysid[2], index.compid[2], index.msgid[2]) == (5, 6, 0)
    hb_lay = fc.MessageLayout.of(mavlink.MAVLink_heartbeat_message)
    assert fc.extract(cases["good"], index, [1, 2], hb_lay)[["type", "custom_mode"]].tolist() == [(2, 5), (2, 5)]
    index = fc.scan(cases["long and empty payloads"], KNOWN)
    got = fc.extract(cases["long and empty payloads"], index, index.rows(att.msgid), att)
    assert got.tobytes() == bytes(range(1, 29)) + bytes(28)
    with pytest.raises(ValueError):  # rows must be good frames of the layout's message
        fc.extract(cases["bit flip then good"], fc.scan(cases["bit flip then good"]), [0], att)
    with pytest.raises(ValueError):
        fc.extract(cases["good"], fc.scan(cases["good"]), [1], att)
    # A subset of known messages: the others are UNKNOWN_ID (for pymavlink), not failures.
    only_att = fc.KnownMessages.of([mavlink.MAVLink_attitude_message])
    assert list(fc.scan(cases["good"], only_att).status) == [S.OK, S.UNKNOWN_ID, S.UNKNOWN_ID]


def test_hostile_datagram_costs_bounded_work() -> None:
    data = b"\xfd\xff\x00" * 20000  # every byte could start a frame; none is one
    index = fc.scan(data, KNOWN)
    assert _rows(index) == judge(data)
    assert (index.status == S.BAD_CRC).sum() + (index.status == S.TRUNCATED).sum() <= fc.MAX_FAILURES + 1
    assert index.status[-1] == S.SKIPPED and index.start[-1] + index.length[-1] == len(data)
    assert _rows(fc.scan(data, KNOWN, max_failures=0)) == judge(data, 0)


def test_datagrams_are_scanned_apart() -> None:
    """A frame cut at a datagram's end is truncated there, not completed by the next datagram."""
    hb = pymavlink_pack(mavlink.MAVLink_heartbeat_message(2, 3, 4, 5, 6, 3), 1, 1, 1)
    grams = [hb[:7], hb[7:], b"", hb, b"\xfd" * 40, hb]
    buf = b"".join(grams)
    offsets = np.cumsum([0, *map(len, grams)])
    index = fc.scan(buf, KNOWN, offsets, max_failures=3)
    want = [(d, s + offsets[d], n, t) for d, g in enumerate(grams) for s, n, t in judge(g, 3)]
    assert [(int(d), *r) for d, r in zip(index.datagram, _rows(index), strict=True)] == want
    assert [r[3] for r in want if r[0] in (3, 5)] == [S.OK, S.OK]
    with pytest.raises(ValueError):
        fc.scan(buf, KNOWN, [0, 5, 3, len(buf)])
    with pytest.raises(ValueError):
        fc.scan(buf, KNOWN, [0, len(buf) + 1])


@pytest.mark.slow
def test_fuzz_never_raises_and_never_passes_a_bad_frame() -> None:
    rng = np.random.default_rng(2024)
    grams, _ = _pymavlink_datagrams(rng, 60, HOT)
    signer = mavlink.MAVLink(None, 5, 6)
    signer.signing.secret_key, signer.signing.sign_outgoing = bytes(32), True
    grams += [mavlink.MAVLink_attitude_message(1, 2, 3, 4, 5, 6, 7).pack(signer) + grams[0],
              pymavlink_pack(mavlink.MAVLink_heartbeat_message(1, 2, 3, 4, 5, 6), 1, 1, 1, force_mavlink1=True)
              + grams[1]]
    mav = mavlink.MAVLink(None)
    fuzzed: list[bytes] = []
    for k in range(20000):
        data = bytearray(grams[rng.integers(len(grams))])
        for _ in range(rng.integers(1, 4)):
            op = rng.integers(7)
            p = int(rng.integers(len(data) + 1))
            if op == 0 and data:  # bit flip
                data[min(p, len(data) - 1)] ^= 1 << int(rng.integers(8))
            elif op == 1 and data:  # a magic byte where there was none
                data[min(p, len(data) - 1)] = 0xFD if rng.random() < 0.7 else 0xFE
            elif op == 2:  # cut
                data = data[:p] if rng.random() < 0.5 else data[p:]
            elif op == 3:  # insert garbage
                data[p:p] = rng.integers(0, 256, rng.integers(1, 12), dtype=np.uint8).tobytes()
            elif op == 4:  # splice in another datagram
                data[p:p] = grams[rng.integers(len(grams))]
            elif op == 5 and len(data) > 2:  # a length byte changed
                data[min(p, len(data) - 2) + 1] = int(rng.integers(256))
            elif op == 6 and len(data) > 3:  # incompat flags
                data[min(p, len(data) - 3) + 2] = int(rng.integers(256))
        data = bytes(data)
        fuzzed.append(data)
        holder = (data, bytearray(data), memoryview(data), np.frombuffer(data, np.uint8))[k % 4]
        index = fc.scan(holder, KNOWN)
        ends = index.start + index.length
        assert np.all(np.diff(index.start) > 0) and np.all(ends <= len(data)) and np.all(index.length >= 1)
        if k % 8 == 0:  # the full reference walk: pymavlink judges every frame start
            assert _rows(index) == judge(data), data.hex()
            continue
        for row in np.flatnonzero(index.ok):  # otherwise: whatever passes, pymavlink decodes as that message
            m = mav.decode(bytearray(data[index.start[row]:ends[row]]))
            assert m.get_msgId() == index.msgid[row] and not isinstance(m, mavlink.MAVLink_unknown)
        for row in np.flatnonzero(index.status == S.BAD_CRC)[:3]:
            with pytest.raises(mavlink.MAVError):
                mav.decode(bytearray(data[index.start[row]:ends[row]]))
    # All of them at once, as datagrams of one buffer: the same rows.
    offsets = np.cumsum([0, *map(len, fuzzed)])
    index = fc.scan(b"".join(fuzzed), KNOWN, offsets)
    for d in rng.choice(len(fuzzed), 200, replace=False):
        sel = index.datagram == d
        part = fc.FrameIndex(index.table[sel])
        assert _rows(part, int(offsets[d])) == _rows(fc.scan(fuzzed[d], KNOWN))
    for lay in map(fc.MessageLayout.of, HOT):  # extract never trips on what scan passed
        fc.extract(b"".join(fuzzed), index, index.rows(lay.msgid), lay)


@pytest.mark.slow
def test_import_compiles_nothing_and_warm_up_loads_everything() -> None:
    """After warm_up, no call of any ordinary kind compiles again (a real-time loop never waits on numba).
    A fresh interpreter (nothing compiled yet in it) reports each kernel's signatures, as JSON, after the
    import, after warm_up and after the calls; the test judges them here."""
    code = """
import json
import numpy as np
import mavlink_dialect.fastcodec as f
import mavlink_dialect.kernels as kernels
from mavlink_dialect import mavlink
ks = {k.__name__: k for k in (kernels.pack_kernel, kernels.scan_table, kernels.rows_kernel, kernels.extract_kernel)}
def signatures():
    return {name: [str(s) for s in k.signatures] for name, k in ks.items()}
report = {"imported": signatures()}
f.warm_up()
report["warm"] = signatures()
att = f.MessageLayout.of(mavlink.MAVLink_attitude_message)
rec = att.records(4)
ro = rec.copy()
ro.flags.writeable = False
seq = np.zeros(8, np.uint8)[::2]
for sysid in (1, np.arange(4), np.arange(4, dtype=np.uint8), [1, 2, 3, 4]):
    buf, off = f.pack_frames([(att, rec), (att, ro[::-1])], seq, sysid, np.uint8(1))
writable = np.frombuffer(bytearray(buf), np.uint8)
calls = 0
for data in (buf, bytearray(buf), memoryview(buf), np.frombuffer(buf, np.uint8), writable, writable[::-1][::-1]):
    for offsets in (None, off, list(off), off.astype(np.int32)):
        index = f.scan(data, None, offsets)
        f.extract(data, index, list(index.rows(att.msgid)), att)
        f.extract(data, index, index.rows(att.msgid).astype(np.int32), att)
        calls += 1
report["after_calls"] = signatures()
report["calls"] = calls
print(json.dumps(report))
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    names = {"pack_kernel", "scan_table", "rows_kernel", "extract_kernel"}
    assert set(report["imported"]) == names and report["calls"] == 24
    assert report["imported"] == {name: [] for name in names}  # the import compiles nothing
    assert all(len(sigs) == 1 for sigs in report["warm"].values()), report["warm"]  # warm_up: one each
    assert report["after_calls"] == report["warm"]  # every call after warm_up found its compiled kernel
