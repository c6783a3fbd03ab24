"""The signing clock and the receiver's rules (mavlink_dialect/signing.py), with injected clocks and
frames built by hand (header, payload, CRC bytes, then `LinkSigning.signature`): no sockets."""

from __future__ import annotations

import hashlib

import pytest

from mavlink_dialect.signing import (
    MAVLINK_EPOCH_UNIX_S,
    NEW_STREAM_WINDOW,
    TICKS_PER_S,
    LinkSigning,
    Verdict,
    timestamp_now,
)

KEY = bytes(range(1, 33))
T0 = MAVLINK_EPOCH_UNIX_S + 300_000.0  # 3e10 ticks


def _unsigned(sysid: int = 1, compid: int = 1, payload: bytes = b"\x01\x02\x03", signed_flag: bool = True) -> bytes:
    """A MAVLink 2 frame's bytes before the signature block (the CRC is not checked by verify)."""
    return bytes([0xFD, len(payload), 0x01 if signed_flag else 0x00, 0, 7, sysid, compid, 0x4C, 0, 0]) \
        + payload + b"\xAB\xCD"


def _signed(tx: LinkSigning, **kw) -> bytes:
    body = _unsigned(**kw)
    return body + tx.signature(body)


def _clock(t: list[float]):
    return lambda: t[0]


def _ts(frame: bytes) -> int:
    return int.from_bytes(frame[-12:-6], "little")


def test_signature_block_layout():
    tx = LinkSigning(KEY, link_id=9, clock=lambda: T0)
    body = _unsigned()
    sig = tx.signature(body)
    assert len(sig) == 13 and sig[0] == 9
    assert int.from_bytes(sig[1:7], "little") == tx.timestamp == timestamp_now(T0) + 1  # see next test
    assert sig[7:] == hashlib.sha256(KEY + body + sig[:7]).digest()[:6]


def test_sender_clock_starts_at_the_wall_clock_and_steps_at_least_one_tick():
    t = [T0]
    tx = LinkSigning(KEY, clock=_clock(t))
    assert tx.timestamp == timestamp_now(T0) == 30_000_000_000
    assert tx.now() == tx.timestamp
    a = tx.next_timestamp()
    b = tx.next_timestamp()
    assert (a, b) == (30_000_000_001, 30_000_000_002)  # + 1 per frame within one tick
    t[0] += 1.0
    assert tx.now() == 30_000_100_000  # the wall clock moved past it
    assert tx.next_timestamp() == 30_000_100_000
    t[0] -= 10.0  # the wall clock going back never takes our timestamp back
    assert tx.now() == 30_000_100_000
    assert tx.next_timestamp() == 30_000_100_001
    assert timestamp_now(MAVLINK_EPOCH_UNIX_S - 5.0) == 0
    assert timestamp_now(MAVLINK_EPOCH_UNIX_S + 0.00001) == 1
    assert TICKS_PER_S == 100_000


def test_an_accepted_newer_frame_moves_the_receivers_clock_forward():
    rx = LinkSigning(KEY, clock=lambda: T0)
    tx = LinkSigning(KEY, clock=lambda: T0 + 100.0)
    f = _signed(tx)
    assert rx.verify(f) is Verdict.ACCEPTED
    assert rx.timestamp == _ts(f) == timestamp_now(T0 + 100.0) + 1
    assert rx.now() == _ts(f)  # ahead of its own wall clock now
    assert rx.next_timestamp() == _ts(f) + 1  # and what it sends next is newer than what it accepted


def test_an_accepted_older_frame_leaves_the_receivers_clock():
    rx = LinkSigning(KEY, clock=lambda: T0)
    before = rx.timestamp
    tx = LinkSigning(KEY, clock=lambda: T0 - 30.0)  # a new stream 30 s behind: inside the window
    f = _signed(tx)
    assert rx.verify(f) is Verdict.ACCEPTED
    assert rx.timestamp == before and rx.streams[(0, 1, 1)] == _ts(f)


def test_refused_frames_change_nothing():
    rx = LinkSigning(KEY, clock=lambda: T0)
    before = rx.timestamp
    wrong = LinkSigning(bytes(range(2, 34)), clock=lambda: T0 + 1000.0)
    assert rx.verify(_signed(wrong)) is Verdict.BAD_SIGNATURE
    assert rx.timestamp == before and rx.streams == {}
    c = rx.counters
    assert (c.accepted, c.unsigned, c.bad_signature, c.replayed) == (0, 0, 1, 0)


def test_replay_rules_per_stream():
    rx = LinkSigning(KEY, clock=lambda: T0)
    t = [T0]
    tx = LinkSigning(KEY, clock=_clock(t))
    f1, f2 = _signed(tx), _signed(tx)
    assert _ts(f2) == _ts(f1) + 1
    assert rx.verify(f1) is Verdict.ACCEPTED
    assert rx.verify(f1) is Verdict.REPLAYED  # equal: not newer
    assert rx.verify(f2) is Verdict.ACCEPTED  # newer by one tick
    assert rx.streams == {(0, 1, 1): _ts(f2)}
    # Another system id, component id or link id is its own stream.
    assert rx.verify(_signed(LinkSigning(KEY, clock=lambda: T0 - 1.0), sysid=2)) is Verdict.ACCEPTED
    assert rx.verify(_signed(LinkSigning(KEY, clock=lambda: T0 - 1.0), compid=5)) is Verdict.ACCEPTED
    assert rx.verify(_signed(LinkSigning(KEY, link_id=3, clock=lambda: T0 - 1.0))) is Verdict.ACCEPTED
    assert set(rx.streams) == {(0, 1, 1), (0, 2, 1), (0, 1, 5), (3, 1, 1)}
    c = rx.counters
    assert (c.accepted, c.replayed) == (5, 1)


def test_new_stream_window_boundary():
    rx = LinkSigning(KEY, clock=lambda: T0, window=1000)
    now = rx.now()

    def at(ts: int, sysid: int) -> bytes:
        tx = LinkSigning(KEY, clock=lambda: MAVLINK_EPOCH_UNIX_S)
        tx.timestamp = ts - 1  # next_timestamp gives ts
        return _signed(tx, sysid=sysid)

    assert rx.verify(at(now - 1000, 10)) is Verdict.ACCEPTED  # exactly the window behind: accepted
    assert rx.verify(at(now - 1001, 11)) is Verdict.REPLAYED
    assert NEW_STREAM_WINDOW == 60 * TICKS_PER_S


@pytest.mark.parametrize("frame", [
    b"",
    _unsigned(signed_flag=False) + b"\x00" * 13,  # the signed flag is off
    b"\xFE" + _unsigned()[1:] + b"\x00" * 13,  # MAVLink 1
    _unsigned(payload=b"")[:-1] + b"\x00" * 13,  # one byte short of the smallest signed frame
])
def test_unsigned_frames_are_counted_as_such(frame):
    rx = LinkSigning(KEY, clock=lambda: T0)
    assert rx.verify(frame) is Verdict.UNSIGNED
    assert rx.counters.unsigned == 1 and rx.streams == {}


def test_smallest_signed_frame_is_verified():
    rx = LinkSigning(KEY, clock=lambda: T0)
    f = _signed(LinkSigning(KEY, clock=lambda: T0), payload=b"")
    assert len(f) == 25
    assert rx.verify(f) is Verdict.ACCEPTED


def test_an_older_frame_of_a_known_stream_is_a_replay():
    rx = LinkSigning(KEY, clock=lambda: T0)
    tx = LinkSigning(KEY, clock=lambda: T0)
    f1, f2 = _signed(tx), _signed(tx)
    assert rx.verify(f2) is Verdict.ACCEPTED
    assert rx.verify(f1) is Verdict.REPLAYED  # older than the stream's last, though inside the new-stream window
    assert rx.streams[(0, 1, 1)] == _ts(f2)


def test_the_full_48_bit_timestamp_is_read():
    """Today's timestamps need all six bytes (2^40 ticks is only 127 days after 2015)."""
    t = MAVLINK_EPOCH_UNIX_S + 11 * 365.25 * 86400.0
    rx = LinkSigning(KEY, clock=lambda: t)
    f = _signed(LinkSigning(KEY, clock=lambda: t + 5.0))
    assert _ts(f) >= 2**40
    assert rx.verify(f) is Verdict.ACCEPTED
    assert rx.streams[(0, 1, 1)] == _ts(f) == rx.timestamp


def test_a_frame_that_is_not_mavlink2_is_unsigned_even_when_its_signature_matches():
    tx = LinkSigning(KEY, clock=lambda: T0)
    for magic in (0x00, 0xFC, 0xFE):
        body = bytes([magic]) + _unsigned()[1:]
        frame = body + tx.signature(body)  # a valid signature over these bytes
        rx = LinkSigning(KEY, clock=lambda: T0)
        assert rx.verify(frame) is Verdict.UNSIGNED, hex(magic)
