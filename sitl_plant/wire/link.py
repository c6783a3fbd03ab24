"""One vehicle's MAVLink 2 transport: its UDP socket, robust parsing, signing, loss injection.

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

import itertools
import socket
import struct
import sys
import time
from collections.abc import Iterator

from mavlink_dialect import mavlink
from mavlink_dialect.signing import IFLAG_SIGNED, LinkSigning, Verdict
from sitl_plant.wire.reports import REFUSAL_COUNTER, LinkStats, LossInjector
from sitl_plant.wire.values import Address, Message, Payload

_MAX_DATAGRAM = 65535

_MAX_RESYNC = 32
"""Failed frame starts tried per datagram before the rest of it is dropped."""

_RECEIVE_BUDGET_S = 0.002
"""Wall time one receive call may spend before it yields to the loop (floods)."""


V2_HEADER = struct.Struct("<BBBBBBBHB")

MAX_DATAGRAM_BYTES = 60000
"""A batched telemetry datagram stays below this (UDP's limit is 65507): past ~300 vehicles sharing
one destination, their frames are split over several datagrams."""
CRC_FORMAT = struct.Struct("<H")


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
        self._unpackable: set[str] = set()
        """Message types a field of which did not fit its wire type (shown once each)."""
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
                    counter = REFUSAL_COUNTER[verdict]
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
        head = V2_HEADER.pack(0xFD, len(body), 0 if signing is None else IFLAG_SIGNED, 0, tx.seq, tx.srcSystem,
                            tx.srcComponent, msgid & 0xFFFF, msgid >> 16)
        tx.seq = (tx.seq + 1) & 0xFF
        frame = head + body
        frame += CRC_FORMAT.pack(mavlink.x25crc(frame[1:] + bytes((crc_extra,))).crc)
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
            try:
                parts.append(m.pack(tx))
            except (struct.error, ValueError, OverflowError) as exc:
                # A field beyond its wire type (a diverged state, absurd parameters): that message is
                # dropped, counted and shown once; the vehicle's loop goes on.
                self.stats.internal_errors += 1
                if m.get_type() not in self._unpackable:
                    self._unpackable.add(m.get_type())
                    print(f"sitl-plant: {m.get_type()} not sent: {exc}", file=sys.stderr)
                continue
            tx.seq = (tx.seq + 1) & 0xFF
        if parts:
            self._sendto(b"".join(parts), dest)


def answerable(msgs: list[Message]) -> bool:
    """Messages whose sender is one to answer: any of a checkable type. Unknown ids carry no
    checkable CRC, so garbage could look like one."""
    return any(not isinstance(m, mavlink.MAVLink_unknown) for m in msgs)


def _datagram_starts(bounds: list[int]) -> list[int]:
    """Where each datagram of a run of frames starts (frame i is bounds[i]:bounds[i + 1] of the run):
    a new one whenever the next frame would take it past `MAX_DATAGRAM_BYTES`, never an empty one."""
    if bounds[-1] - bounds[0] <= MAX_DATAGRAM_BYTES:
        return [0]  # the common case: all in one
    starts, size = [0], 0
    for i, (a, b) in enumerate(itertools.pairwise(bounds)):
        if size + b - a > MAX_DATAGRAM_BYTES and size:
            starts.append(i)
            size = 0
        size += b - a
    return starts


def send_batched(groups: dict[tuple[Address, ...], list[tuple[Link, bytes | memoryview]]]) -> None:
    """Per destination set, the frames of its links (in order) as one datagram, from the first link's
    socket (its loss injector: a lost datagram loses the batch), split only where it would pass
    `MAX_DATAGRAM_BYTES`."""
    for dest, members in groups.items():
        starts = _datagram_starts([0, *itertools.accumulate(len(frame) for _, frame in members)])
        for a, b in itertools.pairwise([*starts, len(members)]):
            frames = [frame for _, frame in members[a:b]]
            members[a][0]._sendto(frames[0] if len(frames) == 1 else b"".join(frames), list(dest))


def send_run(links: list[Link], buf: bytes, bounds: list[int], dest: list[Address]) -> None:
    """`send_batched` of one group holding every link's frame in order (links[i]'s frame is
    buf[bounds[i]:bounds[i + 1]]): the same datagrams, from the same links' sockets, without the slices."""
    view = memoryview(buf)
    for a, b in itertools.pairwise([*_datagram_starts(bounds), len(links)]):
        links[a]._sendto(view[bounds[a]:bounds[b]], dest)
