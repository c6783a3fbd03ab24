"""The ground station's hot path for a whole fleet: every vehicle's telemetry frames read and decoded,
and every wrench command packed, in one batch per control period (`mavlink_dialect.fastcodec`).

At a hundred vehicles and 100 Hz the station receives 30,000 messages a second; decoding them one
by one with pymavlink, and converting each frame with numpy calls, takes more than the period
(profiled: pymavlink decode and per-frame conversion were 90 % of the station's time). Here:

- one UDP socket serves every unsigned link (each vehicle keeps its own port and system id on the
  plant), so a plant process can batch its vehicles' frames into one datagram and take their
  commands in one; one `epoll` call finds what has data; each datagram is read once;
- all of a poll's datagrams are scanned together (numba); ATTITUDE, LOCAL_POSITION_NED and
  SKEIN_GROUND_TRUTH, sent in one datagram per frame by the plant (the lockstep handshake), are
  decoded as fleet arrays and converted to ENU/FLU in one numpy call per quantity;
- everything else (HEARTBEAT, PARAM_VALUE, COMMAND_ACK, STATUSTEXT, ...; MAVLink 1; unknown ids)
  goes, frame by frame, to the link's pymavlink decoder and `VehicleLink._handle`, as before;
- THRUST_TORQUE_TARGET for every vehicle is packed in one call.

Signed links keep the per-link pymavlink path (`VehicleLink.poll`, `VehicleLink.wrench`): every
frame's signature must be verified anyway. Frames whose system id is not the link's are dropped,
as on the slow path.
"""

from __future__ import annotations

import selectors
import socket
import struct
import sys
import time
from typing import TYPE_CHECKING

import numpy as np

from gcs_formation.interrupts import whole
from gcs_formation.station.telemetry import ATT, GT, LPN, match_frames, split_enu
from mavlink_dialect import fastcodec as fc
from mavlink_dialect import frames, kernels, mavlink
from mavlink_dialect.compiled import kernel

if TYPE_CHECKING:
    from gcs_formation.station.links import VehicleLink


TT = fc.MessageLayout.of(mavlink.MAVLink_thrust_torque_target_message)


_TT_OFF = np.array([TT.dtype.fields[f][1] for f in ("time_usec", "thrust", "torque", "target_system",
                                                     "target_component")], np.int64)


_TT_META = np.array([[TT.dtype.itemsize, TT.msgid, TT.crc_extra]], np.int64)


_FRD = np.array(frames.column_map(frames.BODY_FLU_FRD, 1), np.float64)
"""Wrench columns 1..3 (torque FLU) -> THRUST_TORQUE_TARGET's torque (FRD)."""


if (TT.dtype.fields["time_usec"][0] != np.dtype("<u8") or TT.dtype.fields["thrust"][0] != np.dtype("<f4")
        or TT.dtype.fields["torque"][0] != np.dtype(("<f4", (3,)))):
    raise TypeError("THRUST_TORQUE_TARGET: expected uint64 time_usec, float thrust, float[3] torque")


@kernel
def _wrench_kernel(time_usec, wrench, target, seq, src_sys, src_comp, meta, off, frd):  # type: ignore[no-untyped-def]
    """THRUST_TORQUE_TARGET frames (one per row: time_usec, thrust N, torque FLU -> FRD, target system,
    component 1), packed by `kernels.pack_payloads`; seq advanced in place."""
    n = seq.size
    size = meta[0, 0]
    payloads = np.zeros(n * size, np.uint8)
    f = np.empty(4, np.float32)
    fb = f.view(np.uint8)
    for i in range(n):
        base = i * size
        kernels.put_uint(payloads, base + off[0], np.uint64(time_usec[i]), 8)
        f[0] = wrench[i, 0]
        for k in range(3):
            f[1 + k] = frames.convert_component(wrench[i, int(frd[k, 0])], frd[k, 1], frd[k, 2] != 0.0)
        kernels.put_bytes(payloads, base + off[1], fb, 0, 4)
        kernels.put_bytes(payloads, base + off[2], fb, 4, 12)
        payloads[base + off[3]] = target[i]
        payloads[base + off[4]] = 1
    sysid = np.empty(n, np.uint8)
    sysid.fill(src_sys)
    compid = np.empty(n, np.uint8)
    compid.fill(src_comp)
    return kernels.pack_payloads(payloads, meta, seq, sysid, compid)


@kernel
def _put_rows(link_idx, t_us, enu, newest_us, newest_enu):  # type: ignore[no-untyped-def]
    """Each decoded frame j, in order, as its link's newest row: time and converted values."""
    for j in range(link_idx.shape[0]):
        li = link_idx[j]
        newest_us[li] = t_us[j]
        for q in range(enu.shape[1]):
            newest_enu[li, q] = enu[j, q]


_INVALIDATES = frozenset({"ATTITUDE", "LOCAL_POSITION_NED", "SKEIN_GROUND_TRUTH", "COMMAND_ACK"})
"""Messages the slow path may turn into a link's frame (or whose reset ack drops its frames): after
one, the link's row no longer tells its newest frame."""


def warm_up() -> None:
    """Load (the first time: compile) every kernel of the batch path, so no flight pays for it."""
    fc.warm_up()
    parts = [(ATT, ATT.records(1)), (LPN, LPN.records(1)), (GT, GT.records(1))]
    buf, off = fc.pack_frames(parts, np.zeros(1, np.uint8), 1, 1)
    match_frames(buf, off, np.zeros(1, np.int64), np.ones(1, np.bool_), np.full(256, -1, np.int64),
                  np.ones(1, np.int64))
    _wrench_kernel(np.zeros(1, np.int64), np.zeros((1, 4)), np.ones(1, np.uint8), np.zeros(1, np.uint8), 255, 190,
                   _TT_META, _TT_OFF, _FRD)
    _put_rows(np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros((1, 21)), np.zeros(1, np.int64), np.zeros((1, 21)))


MAX_DATAGRAMS_PER_LINK = 16
"""Per poll: a link flooding the station cannot starve the others or the control loop."""


_SO_TIMESTAMPNS = 35 if sys.platform == "linux" else None
"""Linux: the kernel stamps each datagram's arrival (CLOCK_REALTIME, ns); Python has no name for it."""


_TIMESPEC = struct.Struct("qq")


class FleetIO:
    """Batch receive and send for the unsigned links of a station (see the module docstring)."""

    def __init__(self, links: list[VehicleLink], src_sysid: int, src_compid: int, share: bool = True) -> None:
        from gcs_formation.station.links import Frame

        warm_up()
        self._frame_cls = Frame
        self._src = (src_sysid, src_compid)
        self.links = links
        self.fast = [lk for lk in links if lk.signing is None and lk.sock is not None]
        self.shared: socket.socket | None = None
        """One UDP socket for every unsigned IPv4 link (`share`): a plant process may then put the
        frames of all its vehicles in one datagram, and takes their commands in one."""
        self._known: set[tuple[str, int]] = set()
        if share and len(self.fast) > 1 and all(":" not in lk.address[0] for lk in self.fast):
            addrs = [(socket.gethostbyname(lk.address[0]), lk.address[1]) for lk in self.fast]
            loopback = all(a.startswith("127.") for a, _ in addrs)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 23)
            # Loopback unless the user named vehicles elsewhere (then the kernel's route decides).
            sock.bind(("127.0.0.1" if loopback else "", 0))
            sock.setblocking(False)
            for lk in self.fast:
                lk.share(sock)
            self.shared, self._known = sock, set(addrs)
        self.route: dict[int, tuple[str, int]] = {}
        """Shared socket: per link, the address its frames came from (its plant process's batching
        port); its commands go there, batched with the other vehicles that use it."""
        self._sel = selectors.DefaultSelector()
        if self.shared is not None:
            self._sel.register(self.shared, selectors.EVENT_READ, -1)
        for i, lk in enumerate(links):
            if lk.sock is None:  # shard.RemoteLeaderLink: its feed wakes the selector
                self._sel.register(lk.feed.wake, selectors.EVENT_READ, i)
            elif not (self.shared is not None and lk.sock is self.shared):
                self._sel.register(lk.sock, selectors.EVENT_READ, i)
        self._link_of_sysid = np.full(256, -1, dtype=np.int64)
        for i, lk in enumerate(links):
            if self.shared is not None and lk.sock is self.shared:
                self._link_of_sysid[lk.sysid] = i
        self.stamped = False
        """Receive times are the kernel's (SO_TIMESTAMPNS), not the time of our read."""
        if _SO_TIMESTAMPNS is not None:
            try:
                for sk in {id(lk.sock): lk.sock for lk in self.fast}.values():
                    sk.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.stamped = True
            except OSError:
                pass
        self.frame_rx = np.zeros(len(links))
        """Per link: when the datagram of its newest fast-path frame arrived (time.time() clock)."""
        self.sent_at = 0.0
        """When the last `send_wrenches` batch was out (time.time() clock)."""
        self._sysid = np.array([lk.sysid for lk in links], dtype=np.int64)
        self._sysid_u8 = self._sysid.astype(np.uint8)
        self._is_fast = [lk.signing is None and lk.sock is not None for lk in links]
        """Per link: its commands are packed here (unsigned MAVLink link), else by the link itself."""
        self.keep_frames = True
        """Keep each link's frames by time (`VehicleLink.frames`: the lockstep handshake and the
        first frames after a reset); a real-time flight needs only the newest (`frame`)."""
        self.frames_decoded = 0
        """Telemetry frames taken by the fast path (for benchmarks and tests)."""
        self.newest_us = np.full(len(links), -1, np.int64)
        """Per link, the time of the newest frame taken here (-1: none yet, taken off its `frames` since
        (`consumed`), or something came the slow way that may have changed its frames): with
        `newest_enu`, the fleet's frames as rows."""
        self.newest_enu = np.zeros((len(links), 21))
        """Per link, that frame's converted values (`telemetry.split_enu`'s columns)."""
        self.rows_served = 0
        """Periods whose frames `rows` gave as rows (for benchmarks and tests)."""

    def close(self) -> None:
        self._sel.close()
        if self.shared is not None:
            self.shared.close()

    # --- receive ----------------------------------------------------------------------------------

    @whole  # a KeyboardInterrupt raised inside a compiled call would come out as a SystemError
    def poll(self, timeout_s: float = 0.0) -> int:
        """Wait up to timeout_s for data on any link, then read and handle what has arrived. Returns
        the number of datagrams read."""
        ready = self._sel.select(max(timeout_s, 0.0))
        if not ready:
            return 0
        now = time.monotonic()
        wall = time.time()
        chunks: list[bytes] = []
        owner: list[int] = []
        rx: list[float] = []
        src: list[tuple[str, int] | None] = []
        stamped = self.stamped
        links = self.links
        shared_budget = MAX_DATAGRAMS_PER_LINK * max(len(self.fast), 1)
        # One datagram per ready socket and round (the shared one: as many as it has, within its
        # budget), then ask epoll again: one syscall instead of a failing recv per link, and a
        # flooding link gets at most its share.
        for _ in range(MAX_DATAGRAMS_PER_LINK):
            for key, _ in ready:
                i = key.data
                if i >= 0:
                    lk = links[i]
                    if lk.signing is not None or lk.sock is None:
                        lk.poll()
                        continue
                    sock = lk.sock
                else:
                    sock = self.shared
                for _ in range(shared_budget if i < 0 else 1):
                    try:
                        if stamped:
                            data, anc, _, addr = sock.recvmsg(65536, 64)
                            t = wall
                            for _level, _kind, stamp in anc:
                                sec, ns = _TIMESPEC.unpack_from(stamp)
                                t = sec + ns * 1e-9
                        else:
                            data, addr = sock.recvfrom(65536)
                            t = wall
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:  # ICMP port unreachable from an earlier send: UDP semantics
                        continue
                    chunks.append(data)
                    owner.append(i)
                    rx.append(t)
                    src.append(addr if i < 0 else None)
                    if i < 0:
                        shared_budget -= 1
            ready = self._sel.select(0)
            if not ready:
                break
        if chunks:
            self._decode(chunks, np.array(owner, dtype=np.int64), now, np.array(rx), src)
        return len(chunks)

    def _decode(self, chunks: list[bytes], owner: np.ndarray, now: float, rx: np.ndarray,
                src: list[tuple[str, int] | None]) -> None:
        buf, offsets = fc.join_datagrams(chunks)
        # One compiled pass: the scan, which rows make complete frames, their values, and the rest.
        known = self._known
        src_ok = np.array([a is not None and a in known for a in src], dtype=np.bool_)
        g, link_idx, t_us, enu, ground, rest, rest_link, table = match_frames(
            buf, offsets, owner, src_ok, self._link_of_sysid, self._sysid)
        if g.size:
            self._frames(enu, t_us, ground, link_idx, now)
            dg = table["datagram"][g]
            self.frame_rx[link_idx] = rx[dg]
            if self.shared is not None:
                for li, d in zip(link_idx.tolist(), dg.tolist(), strict=True):
                    if src[d] is not None:
                        self.route[li] = src[d]
        # The rest, one frame at a time, through pymavlink (rare: heartbeats, parameters, acks, text).
        links = self.links
        for r, li in zip(rest.tolist(), rest_link.tolist(), strict=True):
            lk = links[li]
            a = int(table["start"][r])
            try:
                msg = lk.mav.decode(bytearray(buf[a:a + int(table["length"][r])]))
            except Exception:  # pymavlink's verdict on a frame the scan let through: dropped, as before
                continue
            lk._handle(msg)
            if msg.get_type() in _INVALIDATES:
                self.newest_us[li] = -1

    def _frames(self, enu: np.ndarray, t_us_a: np.ndarray, ground: np.ndarray, link_idx: np.ndarray,
                now: float) -> None:
        meas, acc, wind = split_enu(enu)
        t_us = t_us_a.tolist()
        on_ground = ground.tolist()
        links = self.links
        frame_cls = self._frame_cls
        keep = self.keep_frames
        # Iterating the arrays hands out their row views for a third less than indexing them row by row.
        for li, t, m, a, w, g in zip(link_idx.tolist(), t_us, meas, acc, wind, on_ground, strict=True):
            links[li].take(frame_cls(t, m, a, w, g), now, keep)
        _put_rows(link_idx, t_us_a, enu, self.newest_us, self.newest_enu)
        self.frames_decoded += enu.shape[0]

    def behind(self, usec: int) -> list[int]:
        """The links whose newest frame taken here is not stamped `usec` (or unknown: see `newest_us`).
        Every other link has that frame as its newest, kept by time when `keep_frames`."""
        return np.flatnonzero(self.newest_us != usec).tolist()  # type: ignore[no-any-return]

    def consumed(self, usec: int) -> None:
        """The frames stamped `usec` were taken off their links' `frames`: their rows no longer say
        that those links have them (a later frame, or the same one sent again, says it anew)."""
        self.newest_us[self.newest_us == usec] = -1

    def rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every link's newest row: measurements, true accelerations, winds (`split_enu`), each a
        C-contiguous copy (as `np.stack` of the frames makes them: the compiled controller's layout)."""
        self.rows_served += 1
        return tuple(np.ascontiguousarray(a) for a in split_enu(self.newest_enu))  # type: ignore[return-value]

    # --- send -------------------------------------------------------------------------------------

    @whole
    def send_wrenches(self, idx: list[int], time_usec: list[int], wrench: np.ndarray) -> None:
        """THRUST_TORQUE_TARGET to links[idx[j]]: time_usec[j], wrench[j] = (thrust N, torque FLU N.m).
        Each link keeps its packed command for `VehicleLink.resend_last` (the lockstep duplicate)."""
        links = self.links
        is_fast = self._is_fast
        if all(is_fast[i] for i in idx):
            sel, times, w = idx, time_usec, wrench
        else:
            for j, i in enumerate(idx):
                if not is_fast[i]:
                    links[i].wrench(time_usec[j], float(wrench[j, 0]), wrench[j, 1:4])
            fast = [j for j, i in enumerate(idx) if is_fast[i]]
            if not fast:
                return
            sel, times, w = [idx[j] for j in fast], [time_usec[j] for j in fast], wrench[fast]
        seq = np.array([links[i].mav.seq for i in sel], dtype=np.uint8)
        out, off = _wrench_kernel(np.array(times, np.int64), np.ascontiguousarray(w, np.float64), self._sysid_u8[sel],
                                  seq, *self._src, _TT_META, _TT_OFF, _FRD)
        buf = out.tobytes()
        off_l = off.tolist()
        seq_l = seq.tolist()
        for j, i in enumerate(sel):
            links[i].mav.seq = seq_l[j]
        self.send_packed(sel, [buf[off_l[j]:off_l[j + 1]] for j in range(len(sel))])

    def send_packed(self, idx: list[int], datas: list[bytes]) -> None:
        """Packed commands datas[j] to links[idx[j]], kept as each link's last command (the lockstep
        duplicate); the shared socket's go out as one datagram per plant process."""
        links = self.links
        batches: dict[tuple[str, int], list[bytes]] = {}
        route = self.route
        for i, data in zip(idx, datas, strict=True):
            lk = links[i]
            lk._last_cmd = data
            if lk._shared and i in route:
                batches.setdefault(route[i], []).append(data)  # one datagram per plant process
            else:
                lk._send_bytes(data)
        for addr, parts in batches.items():
            try:  # noqa: SIM105 (the hot path)
                self.shared.sendto(b"".join(parts), addr)  # type: ignore[union-attr]
            except (ConnectionRefusedError, BlockingIOError):
                pass
        self.sent_at = time.time()
