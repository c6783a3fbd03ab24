"""A real `sitl-plant` process flown by a plain pymavlink client, as a stock ground station would:
PX4 identity and modes, global position agreeing with the local one, takeoff, go-to, land and
auto-disarm, the mission protocol, prompt refusals (FTP, PING, a refused parameter set)."""

from __future__ import annotations

import math
import time

import pytest
from pymavlink import mavutil

from mavlink_dialect.frames import GeoOrigin, geodetic_to_ned
from tests.clients import HURRY
from tests.sitl_helpers import plant_process

ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)


def _connect(addr: tuple[str, int]) -> mavutil.mavfile:
    c = mavutil.mavlink_connection(f"udpout:{addr[0]}:{addr[1]}", source_system=255, source_component=190)
    c.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert c.wait_heartbeat(timeout=5) is not None
    return c


def _ack(c: mavutil.mavfile, cmd: int, timeout: float = 2.0) -> int:
    m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout,
                     condition=f"COMMAND_ACK.command=={cmd}")
    assert m is not None, f"no ACK for {cmd}"
    return int(m.result)


def _until(c: mavutil.mavfile, mtype: str, pred, timeout: float):  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = c.recv_match(type=mtype, blocking=True, timeout=0.5)
        if m is not None and pred(m):
            return m
    raise AssertionError(f"no {mtype} as expected within {timeout} s")


def _latest(c: mavutil.mavfile, mtype: str):  # type: ignore[no-untyped-def]
    """The newest message of a type: what waits in the socket is read first (it may be seconds old)."""
    while c.recv_match(blocking=False) is not None:
        pass
    return _until(c, mtype, lambda m: True, 2)


@pytest.mark.slow
def test_pymavlink_flies_takeoff_goto_land_and_a_mission() -> None:
    with plant_process([1], lockstep=False) as addrs:
        c = _connect(addrs[1])
        try:
            hb = c.messages["HEARTBEAT"]  # the one `_connect` waited for
            assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4 and mavutil.mode_string_v10(hb) == "LOITER"
            # Global and local positions agree (the local frame's origin is the geodetic origin).
            loc = c.location()
            assert (loc.lat, loc.lng, loc.alt) == pytest.approx((ORIGIN.lat_deg, ORIGIN.lon_deg, 488.0), abs=1e-6)
            # Prompt refusals: FTP NAK, unknown command, refused parameter set with the old value.
            t0 = time.monotonic()
            c.mav.file_transfer_protocol_send(0, 1, 1, [0] * 251)
            ftp = c.recv_match(type="FILE_TRANSFER_PROTOCOL", blocking=True, timeout=1)
            assert ftp is not None and ftp.payload[3] == 129 and time.monotonic() - t0 < 0.5
            c.mav.ping_send(123, 7, 0, 0)
            assert c.recv_match(type="PING", blocking=True, timeout=1).seq == 7
            c.mav.command_long_send(1, 1, 241, 0, 0, 0, 0, 0, 0, 0, 0)  # preflight calibration
            assert _ack(c, 241) == mavutil.mavlink.MAV_RESULT_UNSUPPORTED
            c.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 1e6, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            pv = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=1)
            assert pv.param_id == "MIS_TAKEOFF_ALT" and pv.param_value == pytest.approx(2.5)
            c.mav.command_long_send(1, 1, 512, 0, mavutil.mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
            assert _ack(c, 512) == mavutil.mavlink.MAV_RESULT_ACCEPTED  # home from the first fix, as PX4
            home = c.recv_match(type="HOME_POSITION", blocking=True, timeout=1)
            assert home is not None and home.latitude == round(ORIGIN.lat_deg * 1e7)
            # Modes by name; OFFBOARD without setpoints is refused.
            c.set_mode("POSCTL")
            assert _ack(c, 176) == 0
            c.set_mode("OFFBOARD")
            assert _ack(c, 176) == mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            c.set_mode("LOITER")
            assert _ack(c, 176) == 0
            for name, value in HURRY:
                c.mav.param_set_send(1, 1, name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
                pv = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=2,
                                  condition=f"PARAM_VALUE.param_id=='{name}'")
                assert pv is not None and pv.param_value == pytest.approx(value), (name, pv)
            # Arm, take off to MIS_TAKEOFF_ALT.
            c.arducopter_arm()
            c.motors_armed_wait()
            c.mav.command_long_send(1, 1, 22, 0, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
            assert _ack(c, 22) == 0
            _until(c, "HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "LOITER", 10)
            time.sleep(1.0)
            gp = _latest(c, "GLOBAL_POSITION_INT")
            assert gp.relative_alt / 1000 == pytest.approx(2.5, abs=0.2)
            lp = _until(c, "LOCAL_POSITION_NED", lambda m: True, 2)
            ned = geodetic_to_ned(gp.lat * 1e-7, gp.lon * 1e-7, gp.alt / 1000, ORIGIN)
            assert ned == pytest.approx([lp.x, lp.y, lp.z], abs=0.05)
            # Go to a point 3 m north (DO_REPOSITION as COMMAND_INT); the streamed home meanwhile.
            lat3 = ORIGIN.lat_deg + math.degrees(3.0 / 6371000.0)
            c.mav.command_int_send(1, 1, mavutil.mavlink.MAV_FRAME_GLOBAL_INT, 192, 0, 0, -1, 1, 0, math.nan,
                                   round(lat3 * 1e7), round(ORIGIN.lon_deg * 1e7), 490.5)
            t_goto = time.monotonic()
            assert _ack(c, 192) == 0
            home = _until(c, "HOME_POSITION", lambda m: True, 5)
            assert home.latitude == round(ORIGIN.lat_deg * 1e7)
            # 4.5 s for the go-to, or less once the vehicle rests there (within 0.1 m, under 0.1 m/s).
            end = t_goto + 4.5
            while time.monotonic() < end:
                m = c.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=end - time.monotonic())
                if m is not None and math.dist((m.x, m.y, m.z), (3.0, 0.0, -2.5)) < 0.1 \
                        and math.hypot(m.vx, m.vy, m.vz) < 0.1:
                    break
            lp = _latest(c, "LOCAL_POSITION_NED")
            assert (lp.x, lp.y, lp.z) == pytest.approx((3.0, 0.0, -2.5), abs=0.3)
            # Land and auto-disarm.
            c.mav.command_long_send(1, 1, 21, 0, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
            assert _ack(c, 21) == 0
            _until(c, "HEARTBEAT", lambda m: not m.base_mode & 128, 15)
            # A 4-waypoint mission: up, down, equal.
            items = []
            for k, (n, e) in enumerate(((0, 0), (3, 0), (3, 3), (0, 3))):
                lat = ORIGIN.lat_deg + math.degrees(n / 6371000.0)
                lon = ORIGIN.lon_deg + math.degrees(e / (6371000.0 * math.cos(math.radians(ORIGIN.lat_deg))))
                items.append((k, 6, 16, 0, 1, 0.0, 0.5, 0.0, math.nan, round(lat * 1e7), round(lon * 1e7), 3.0))
            c.mav.mission_count_send(1, 1, len(items), 0)
            for _ in items:
                req = c.recv_match(type="MISSION_REQUEST_INT", blocking=True, timeout=2)
                c.mav.mission_item_int_send(1, 1, *items[req.seq], 0)
            ack = c.recv_match(type="MISSION_ACK", blocking=True, timeout=2)
            assert ack.type == mavutil.mavlink.MAV_MISSION_ACCEPTED
            c.mav.mission_request_list_send(1, 1, 0)
            assert c.recv_match(type="MISSION_COUNT", blocking=True, timeout=2).count == 4
            for k in range(4):
                c.mav.mission_request_int_send(1, 1, k, 0)
                it = c.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=2)
                assert (it.seq, it.command, it.x, it.y, it.z) == (k, 16, items[k][9], items[k][10], 3.0)
            c.arducopter_arm()
            c.motors_armed_wait()
            c.set_mode("MISSION")
            assert _ack(c, 176) == 0
            reached = set()
            end = time.monotonic() + 40
            while len(reached) < 4 and time.monotonic() < end:
                m = c.recv_match(type="MISSION_ITEM_REACHED", blocking=True, timeout=1)
                if m is not None:
                    reached.add(m.seq)
            assert reached == {0, 1, 2, 3}
        finally:
            c.close()
