"""The station's batch path (`gcs_formation.fleet_io`) against its per-link pymavlink path: the same
telemetry bytes give the same frames, the same events, and the same command bytes."""

from __future__ import annotations

import contextlib
import math
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest

from gcs_formation.station.fleet_io import FleetIO
from gcs_formation.station.links import GCS_COMPID, GCS_SYSID, VehicleLink
from mavlink_dialect import mavlink

rng = np.random.default_rng(7)


@contextlib.contextmanager
def fake_plants(n: int) -> Iterator[list[socket.socket]]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.settimeout(2.0)
            socks.append(s)
        yield socks
    finally:
        for s in socks:
            s.close()


def telemetry(mav: mavlink.MAVLink, t_us: int) -> bytes:
    """A plant's frame: ATTITUDE, LOCAL_POSITION_NED, SKEIN_GROUND_TRUTH in one datagram."""
    f = [float(x) for x in rng.normal(size=40).astype(np.float32)]
    f[0] = 0.0  # zeros exercise MAVLink 2's trailing-zero truncation
    msgs = [
        mavlink.MAVLink_attitude_message(t_us // 1000, *f[0:6]),
        mavlink.MAVLink_local_position_ned_message(t_us // 1000, *f[6:12]),
        mavlink.MAVLink_skein_ground_truth_message(t_us, f[12:15], f[15:18], f[18:21], f[21:25], f[25:28],
                                                   f[28:31], f[31], f[32:35], 5, int(t_us % 2)),
    ]
    return b"".join(m.pack(mav) for m in msgs)


def drain(links: list[VehicleLink], poll) -> None:
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        poll()
        time.sleep(0.01)
        poll()
        if all(lk.frame is not None for lk in links):
            time.sleep(0.05)
            poll()
            return


def test_batch_decoding_equals_the_per_link_path() -> None:
    n = 5
    with fake_plants(n) as plants:
        addrs = {i + 1: plants[i].getsockname() for i in range(n)}
        fast = [VehicleLink(s, a) for s, a in addrs.items()]
        slow = [VehicleLink(s, a) for s, a in addrs.items()]
        io = FleetIO(fast, GCS_SYSID, GCS_COMPID)
        try:
            for i, p in enumerate(plants):
                sysid = i + 1
                mav = mavlink.MAVLink(None, sysid, 1)
                stranger = mavlink.MAVLink(None, 200 + sysid, 1)
                hb = mavlink.MAVLink_heartbeat_message(2, 3, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4, 3)
                text = mavlink.MAVLink_statustext_message(4, f"hello {sysid}".encode())
                for target in (fast[i], slow[i]):
                    dest = target.sock.getsockname()
                    p.sendto(hb.pack(mav) + text.pack(mav), dest)
                    p.sendto(telemetry(stranger, 1000), dest)  # another system on the port: ignored
                    p.sendto(b"\x00garbage\xfd\x09" + telemetry(mav, 2000 + sysid), dest)
                    p.sendto(telemetry(mav, 4000 + sysid), dest)
            drain(fast, lambda: io.poll(0.01))
            drain(slow, lambda: [lk.poll() for lk in slow])
        finally:
            io.close()
            for lk in fast + slow:
                lk.close()
    assert io.frames_decoded >= n
    for a, b in zip(fast, slow, strict=True):
        assert a.armed and b.armed and a.system_status == b.system_status == 4
        assert a.statustext == b.statustext == [(4, f"hello {a.sysid}")]
        assert a.heartbeat_wall > 0
        # The batch scan resyncs one byte after a false start (as the plant does) and keeps the frame
        # behind the fake header; pymavlink's parse_buffer loses it.
        assert sorted(a.frames) == [2000 + a.sysid, 4000 + a.sysid]
        assert set(b.frames) <= set(a.frames) and 4000 + a.sysid in b.frames


def test_batch_frames_convert_exactly_as_the_per_link_path() -> None:
    with fake_plants(3) as plants:
        links = {}
        for kind in ("fast", "slow"):
            links[kind] = [VehicleLink(i + 1, p.getsockname()) for i, p in enumerate(plants)]
        io = FleetIO(links["fast"], GCS_SYSID, GCS_COMPID)
        try:
            for i, p in enumerate(plants):
                data = telemetry(mavlink.MAVLink(None, i + 1, 1), 10_000 * (i + 1))
                for kind in ("fast", "slow"):
                    p.sendto(data, links[kind][i].sock.getsockname())
            drain(links["fast"], lambda: io.poll(0.01))
            drain(links["slow"], lambda: [lk.poll() for lk in links["slow"]])
        finally:
            io.close()
            for lk in links["fast"] + links["slow"]:
                lk.close()
    for a, b in zip(links["fast"], links["slow"], strict=True):
        fa, fb = a.frame, b.frame
        assert fa is not None and fb is not None
        assert fa.time_usec == fb.time_usec and fa.on_ground == fb.on_ground
        np.testing.assert_array_equal(fa.meas, fb.meas)
        np.testing.assert_array_equal(fa.true_accel, fb.true_accel)
        np.testing.assert_array_equal(fa.wind_enu, fb.wind_enu)


@pytest.mark.parametrize("n", [1, 4])
def test_batch_commands_are_the_bytes_of_the_per_link_path(n: int) -> None:
    with fake_plants(n) as plants:
        fast = [VehicleLink(i + 1, p.getsockname()) for i, p in enumerate(plants)]
        slow = [VehicleLink(i + 1, p.getsockname()) for i, p in enumerate(plants)]
        io = FleetIO(fast, GCS_SYSID, GCS_COMPID)
        try:
            for round_ in range(3):
                w = rng.normal(size=(n, 4))
                w[:, 0] = np.abs(w[:, 0]) * 10
                if round_ == 1:
                    w[0, 1:] = 0.0  # zero torque: truncated payload
                t = [1000 * round_ + i for i in range(n)]
                io.send_wrenches(list(range(n)), t, w)
                for i, lk in enumerate(slow):
                    lk.wrench(t[i], float(w[i, 0]), w[i, 1:4])
                for i, p in enumerate(plants):
                    got_fast, got_slow = p.recv(1024), p.recv(1024)
                    assert got_fast == got_slow
                    assert fast[i]._last_cmd == slow[i]._last_cmd == got_fast
                    msg = mavlink.MAVLink(None, 1, 1).decode(bytearray(got_fast))
                    assert msg.get_type() == "THRUST_TORQUE_TARGET" and msg.target_system == i + 1
                    assert math.isclose(msg.thrust, w[i, 0], rel_tol=1e-6)
        finally:
            io.close()
            for lk in fast + slow:
                lk.close()


def test_the_rows_are_each_links_newest_frame_and_forget_what_came_the_slow_way() -> None:
    """`FleetIO.newest_us` / `rows`: each link's newest frame taken by the batch path, in arrival order
    (two frames in one poll: the later); `behind(usec)` the links whose newest is not usec; `consumed`
    forgets the rows of the frames pacing took; a message the slow path may turn into a frame (or a
    reset's ack) makes its link's row unknown."""
    n = 4
    with fake_plants(n) as plants:
        links = [VehicleLink(i + 1, p.getsockname()) for i, p in enumerate(plants)]
        io = FleetIO(links, GCS_SYSID, GCS_COMPID)
        try:
            assert io.behind(0) == list(range(n))
            mavs = [mavlink.MAVLink(None, i + 1, 1) for i in range(n)]
            for i, p in enumerate(plants):
                p.sendto(telemetry(mavs[i], 2000), links[i].sock.getsockname())
                if i == 1:  # a second frame in the same poll: the newer one is the row
                    p.sendto(telemetry(mavs[i], 4000), links[i].sock.getsockname())
            drain(links, lambda: io.poll(0.01))
            assert io.newest_us.tolist() == [2000, 4000, 2000, 2000]
            assert io.behind(2000) == [1] and io.behind(4000) == [0, 2, 3]
            meas, acc, wind = io.rows()
            for name, rows in (("meas", meas), ("true_accel", acc), ("wind_enu", wind)):
                assert rows.flags.c_contiguous
                np.testing.assert_array_equal(rows, np.stack([getattr(lk.frame, name) for lk in links]))
            assert 2000 in links[1].frames and links[1].frame.time_usec == 4000
            io.consumed(2000)  # what pacing does once it took the period's frames off `frames`
            assert io.newest_us.tolist() == [-1, 4000, -1, -1] and io.behind(4000) == [0, 2, 3]
            for i in (0, 2, 3):  # the frames come again (as a plant's keep-alive): the rows say so again
                plants[i].sendto(telemetry(mavs[i], 2000), links[i].sock.getsockname())
            deadline = time.monotonic() + 2.0
            while (io.newest_us == -1).any() and time.monotonic() < deadline:
                io.poll(0.01)
            assert io.newest_us.tolist() == [2000, 4000, 2000, 2000]
            ack = mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_SKEIN_SIM_RESET, 0)
            plants[2].sendto(ack.pack(mavs[2]), links[2].sock.getsockname())
            deadline = time.monotonic() + 2.0
            while io.newest_us[2] != -1 and time.monotonic() < deadline:
                io.poll(0.01)
            assert io.newest_us.tolist() == [2000, 4000, -1, 2000] and links[2].frame is None
            assert io.behind(2000) == [1, 2]
        finally:
            io.close()
            for lk in links:
                lk.close()
