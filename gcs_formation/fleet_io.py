"""The ground station's hot path for a whole fleet: every vehicle's telemetry frames read and decoded,
and every wrench command packed, in one batch per control period (`mavlink_dialect.fastcodec`).

At a hundred vehicles and 100 Hz the station receives 30,000 messages a second; decoding them one
by one with pymavlink, and converting each frame with numpy calls, takes more than the period
(profiled: pymavlink decode and per-frame conversion were 90 % of the station's time). Here:

- one `epoll` call finds the links with data; each datagram is read once;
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

from mavlink_dialect import fastcodec as fc
from mavlink_dialect import frames, mavlink

if TYPE_CHECKING:
    from gcs_formation.station import VehicleLink

ATT = fc.MessageLayout.of(mavlink.MAVLink_attitude_message)
LPN = fc.MessageLayout.of(mavlink.MAVLink_local_position_ned_message)
GT = fc.MessageLayout.of(mavlink.MAVLink_skein_ground_truth_message)
TT = fc.MessageLayout.of(mavlink.MAVLink_thrust_torque_target_message)

MAX_DATAGRAMS_PER_LINK = 16
"""Per poll: a link flooding the station cannot starve the others or the control loop."""
KEEP_FRAMES = 32
"""Frames kept per link for the lockstep handshake (only the newest periods matter)."""
_SO_TIMESTAMPNS = 35 if sys.platform == "linux" else None
"""Linux: the kernel stamps each datagram's arrival (CLOCK_REALTIME, ns); Python has no name for it."""
_TIMESPEC = struct.Struct("qq")


class FleetIO:
    """Batch receive and send for the unsigned links of a station (see the module docstring)."""

    def __init__(self, links: list[VehicleLink], src_sysid: int, src_compid: int) -> None:
        from gcs_formation.station import Frame

        self._frame_cls = Frame
        self._src = (src_sysid, src_compid)
        self.links = links
        self.fast = [lk for lk in links if lk.signing is None and lk.sock is not None]
        self._sel = selectors.DefaultSelector()
        for i, lk in enumerate(links):
            # A link without a socket (shard.RemoteLeaderLink) wakes the selector through its feed.
            self._sel.register(lk.sock if lk.sock is not None else lk.feed.wake, selectors.EVENT_READ, i)
        self.stamped = False
        """Receive times are the kernel's (SO_TIMESTAMPNS), not the time of our read."""
        if _SO_TIMESTAMPNS is not None:
            try:
                for lk in self.fast:
                    lk.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.stamped = True
            except OSError:
                pass
        self.frame_rx = np.zeros(len(links))
        """Per link: when the datagram of its newest fast-path frame arrived (time.time() clock)."""
        self.sent_at = 0.0
        """When the last `send_wrenches` batch was out (time.time() clock)."""
        self._sysid = np.array([lk.sysid for lk in links], dtype=np.int64)
        self._fast_mask = np.array([lk.signing is None for lk in links])
        self.keep_frames = True
        """Keep each link's frames by time (`VehicleLink.frames`: the lockstep handshake and the
        first frames after a reset); a real-time flight needs only the newest (`frame`)."""
        self.frames_decoded = 0
        """Telemetry frames taken by the fast path (for benchmarks and tests)."""

    def close(self) -> None:
        self._sel.close()

    # --- receive ----------------------------------------------------------------------------------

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
        stamped = self.stamped
        links = self.links
        # One datagram per ready socket and round, then ask epoll again: one syscall instead of a
        # failing recv (and its exception) per link; a flooding link gets at most its share.
        for _ in range(MAX_DATAGRAMS_PER_LINK):
            for key, _ in ready:
                i = key.data
                lk = links[i]
                if lk.signing is not None or lk.sock is None:
                    lk.poll()
                    continue
                try:
                    if stamped:
                        data, anc, _, _ = lk.sock.recvmsg(65536, 64)
                        t = wall
                        for _level, _kind, stamp in anc:
                            sec, ns = _TIMESPEC.unpack_from(stamp)
                            t = sec + ns * 1e-9
                    else:
                        data, t = lk.sock.recv(65536), wall
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:  # ICMP port unreachable from an earlier send: UDP semantics
                    continue
                chunks.append(data)
                owner.append(i)
                rx.append(t)
            ready = self._sel.select(0)
            if not ready:
                break
        if chunks:
            self._decode(chunks, np.array(owner, dtype=np.int64), now, np.array(rx))
        return len(chunks)

    def _decode(self, chunks: list[bytes], owner: np.ndarray, now: float, rx: np.ndarray) -> None:
        buf = b"".join(chunks)
        offsets = np.zeros(len(chunks) + 1, dtype=np.int64)
        np.cumsum([len(c) for c in chunks], out=offsets[1:])
        index = fc.scan(buf, None, offsets)
        if len(index) == 0:
            return
        link_of_row = owner[index.datagram]
        mine = index.sysid == self._sysid[link_of_row]
        hot = np.zeros(len(index), dtype=bool)
        # A complete frame: GT preceded by LPN and ATT in the same datagram, all from the link's system.
        g = np.flatnonzero(index.ok & mine & (index.msgid == GT.msgid) & ~index.signed)
        g = g[g >= 2]
        if g.size:
            same = (index.datagram[g - 1] == index.datagram[g]) & (index.datagram[g - 2] == index.datagram[g])
            good = (same & index.ok[g - 1] & index.ok[g - 2] & mine[g - 1] & mine[g - 2]
                    & (index.msgid[g - 1] == LPN.msgid) & (index.msgid[g - 2] == ATT.msgid))
            g = g[good]
        if g.size:
            hot[g] = hot[g - 1] = hot[g - 2] = True
            self._frames(buf, index, g, link_of_row[g], now)
            self.frame_rx[link_of_row[g]] = rx[index.datagram[g]]
        # The rest, one frame at a time, through pymavlink (rare: heartbeats, parameters, acks, text).
        rest = np.flatnonzero(~hot & mine & (index.status <= int(fc.FrameStatus.UNKNOWN_ID)))
        links = self.links
        for r in rest.tolist():
            lk = links[link_of_row[r]]
            a = int(index.start[r])
            try:
                msg = lk.mav.decode(bytearray(buf[a:a + int(index.length[r])]))
            except Exception:  # pymavlink's verdict on a frame the scan let through: dropped, as before
                continue
            lk._handle(msg)

    def _frames(self, buf: bytes, index: fc.FrameIndex, g: np.ndarray, link_idx: np.ndarray, now: float) -> None:
        att = fc.extract(buf, index, g - 2, ATT)
        lpn = fc.extract(buf, index, g - 1, LPN)
        gt = fc.extract(buf, index, g, GT)
        n = g.size
        meas = np.empty((n, 12))
        meas[:, 0:3] = frames.ned_to_enu(np.stack([lpn["x"], lpn["y"], lpn["z"]], axis=1))
        meas[:, 3:6] = frames.ned_to_enu(np.stack([lpn["vx"], lpn["vy"], lpn["vz"]], axis=1))
        meas[:, 6:9] = frames.euler_ned_to_enu(np.stack([att["roll"], att["pitch"], att["yaw"]], axis=1))
        meas[:, 9:12] = frames.body_rates_frd_to_flu(
            np.stack([att["rollspeed"], att["pitchspeed"], att["yawspeed"]], axis=1))
        acc = np.empty((n, 6))
        acc[:, 0:3] = frames.ned_to_enu(gt["accel_ned"].astype(np.float64))
        acc[:, 3:6] = frames.euler_rates_ned_to_enu(gt["euler_accel"].astype(np.float64))
        wind = frames.ned_to_enu(gt["wind_ned"].astype(np.float64))
        t_us = gt["time_usec"].tolist()
        on_ground = (gt["on_ground"] != 0).tolist()
        links = self.links
        frame_cls = self._frame_cls
        keep = self.keep_frames
        for j, li in enumerate(link_idx.tolist()):
            lk = links[li]
            f = frame_cls(t_us[j], meas[j], acc[j], wind[j], on_ground[j])
            lk.frame = f
            lk.frame_wall = now
            if keep:
                lk.frames[f.time_usec] = f
                if len(lk.frames) > 2 * KEEP_FRAMES:
                    for key in sorted(lk.frames)[:-KEEP_FRAMES]:
                        del lk.frames[key]
        self.frames_decoded += n

    # --- send -------------------------------------------------------------------------------------

    def send_wrenches(self, idx: list[int], time_usec: list[int], wrench: np.ndarray) -> None:
        """THRUST_TORQUE_TARGET to links[idx[j]]: time_usec[j], wrench[j] = (thrust N, torque FLU N.m).
        Each link keeps its packed command for `VehicleLink.resend_last` (the lockstep duplicate)."""
        links = self.links
        fast = [j for j, i in enumerate(idx) if links[i].signing is None and links[i].sock is not None]
        for j, i in enumerate(idx):
            if links[i].signing is not None or links[i].sock is None:
                links[i].wrench(time_usec[j], float(wrench[j, 0]), wrench[j, 1:4])
        if not fast:
            return
        sel = [idx[j] for j in fast]
        n = len(sel)
        rec = TT.records(n)
        rec["time_usec"] = [time_usec[j] for j in fast]
        w = wrench[fast]
        rec["thrust"] = w[:, 0]
        rec["torque"] = frames.flu_to_frd(w[:, 1:4])
        rec["target_system"] = self._sysid[sel]
        rec["target_component"] = 1
        seq = np.array([links[i].mav.seq for i in sel], dtype=np.uint8)
        buf, off = fc.pack_frames([(TT, rec)], seq, *self._src)
        off_l = off.tolist()
        seq_l = seq.tolist()
        for j, i in enumerate(sel):
            lk = links[i]
            lk.mav.seq = seq_l[j]
            data = buf[off_l[j]:off_l[j + 1]]
            lk._last_cmd = data
            lk._send_bytes(data)
        self.sent_at = time.time()
