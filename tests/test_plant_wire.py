"""The vehicle behind MAVLink (issue 2), seen from a plain pymavlink client over loopback UDP.

Most tests run the server loop in a thread of this process (fast to start); one runs the real
`sitl-plant` console program. Every server and process is stopped in a `finally`, bounded in time.
"""

from __future__ import annotations

import math
import os
import random
import re
import signal
import socket
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mavlink_dialect import mavlink
from sitl_plant.autopilot.params import PARAMS
from sitl_plant.config import VehicleConfig
from sitl_plant.physics.wind import WindParams
from tests.plant_wire_helpers import (
    ROOT,
    Gcs,
    Msg,
    P,
    W,
    config,
    gcs_for,
    payload,
    plant_command,
    running,
    stop_process,
)

# --- real time ------------------------------------------------------------------------------------


@pytest.mark.slow
def test_heartbeat_and_telemetry_rates() -> None:
    with running(config()) as srv, gcs_for(srv) as g:
        g.wait("HEARTBEAT")
        t0 = time.monotonic()
        g.pump(2.6)
        hb = [(t, m) for t, m in g.log if m.get_type() == "HEARTBEAT"]
        assert 2 <= len(hb) <= 4
        for _, m in hb:
            assert m.type == mavlink.MAV_TYPE_QUADROTOR and m.autopilot == mavlink.MAV_AUTOPILOT_PX4
            assert not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert m.system_status == mavlink.MAV_STATE_STANDBY
        gaps = np.diff([t for t, _ in hb])
        # 1 Hz as this process reads them: a loaded machine delays a read by a few hundred ms, never by a beat.
        assert np.all((gaps > 0.5) & (gaps < 1.5)), gaps
        window = [m for t, m in g.log if t0 + 0.5 <= t < t0 + 2.5]
        n_att = sum(m.get_type() == "ATTITUDE" for m in window) / 2.0
        n_gt = sum(m.get_type() == "SKEIN_GROUND_TRUTH" for m in window) / 2.0
        assert 350 <= n_att <= 650, n_att  # every control period: 500 Hz
        assert abs(n_gt - n_att) <= 2
        assert 1 <= sum(m.get_type() == "SYS_STATUS" for m in window) <= 3
        assert 1 <= sum(m.get_type() == "SKEIN_LINK_STATS" for m in window) <= 3
        assert 10 <= sum(m.get_type() == "VFR_HUD" for m in window) <= 30
        # Every frame is one datagram ATTITUDE, LOCAL_POSITION_NED, SKEIN_GROUND_TRUTH of one time.
        frames = [d for d in g.datagrams if any(m.get_type() == "SKEIN_GROUND_TRUTH" for m in d)]
        for d in frames:
            assert [m.get_type() for m in d] == ["ATTITUDE", "LOCAL_POSITION_NED", "SKEIN_GROUND_TRUTH"]
            assert d[0].time_boot_ms == d[1].time_boot_ms == d[2].time_usec // 1000
        # Sim time follows the wall clock.
        (ta, a), (tb, b) = [(t, m) for t, m in g.log if m.get_type() == "SKEIN_GROUND_TRUTH"][::len(frames) - 1]
        assert (b.time_usec - a.time_usec) / 1e6 == pytest.approx(tb - ta, rel=0.1, abs=0.05)
        att = g.of("ATTITUDE")[-1]
        lpn = g.of("LOCAL_POSITION_NED")[-1]
        assert att.yaw == pytest.approx(math.pi / 2, abs=1e-6)  # ENU yaw 0 faces east: NED yaw +90 deg
        assert (lpn.x, lpn.y, lpn.z) == (0.0, 0.0, 0.0)
        gt = g.of("SKEIN_GROUND_TRUTH")[-1]
        assert gt.on_ground == 1 and gt.thrust_applied == 0.0 and list(gt.rotor_speed) == [0.0] * 4
    slow = replace(config(), telemetry_period_s=0.01)
    with running(slow) as srv, gcs_for(srv) as g:
        g.wait("ATTITUDE")
        g.log.clear()
        g.pump(1.0)
        assert 70 <= len(g.of("ATTITUDE")) <= 130  # 100 Hz


@pytest.mark.slow
def test_refused_while_disarmed_then_arm_climb_disarm() -> None:
    with running(config()) as srv, gcs_for(srv) as g:
        g.wait("HEARTBEAT")
        g.wrench(1.5 * W)
        st = g.fresh_stats()
        assert st.refused_commands == 1
        assert any("refused" in t and "disarmed" in t for t in g.texts())
        assert g.wait("LOCAL_POSITION_NED").z == 0.0
        assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
        g.fly_for(1.1, 0.5 * W)  # armed, on the ground; commands keep the failsafe away
        assert "armed" in g.texts()
        hb = [m for m in g.of("HEARTBEAT") if m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED]
        assert hb and hb[-1].system_status == mavlink.MAV_STATE_ACTIVE
        assert g.wait("LOCAL_POSITION_NED").z == 0.0
        g.fly_for(0.8, 1.4 * W)
        lpn = g.wait("LOCAL_POSITION_NED")
        assert lpn.z < -0.3 and lpn.vz < -0.5  # climbing: z_ned falls
        gt = g.wait("SKEIN_GROUND_TRUTH")
        assert gt.thrust_applied == pytest.approx(1.4 * W, rel=1e-5) and gt.on_ground == 0
        assert gt.accel_ned[2] == pytest.approx(-0.4 * 9.81, abs=0.05)
        assert g.arm(False) == mavlink.MAV_RESULT_ACCEPTED
        hb = g.wait("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb.system_status == mavlink.MAV_STATE_STANDBY
        assert g.wait("SKEIN_GROUND_TRUTH").thrust_applied == 0.0


@pytest.mark.slow
def test_failsafe_on_silence_lands_and_disarms() -> None:
    with running(config()) as srv, gcs_for(srv) as g:
        assert g.param_set("FS_TIMEOUT", 0.2) == pytest.approx(0.2)
        assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
        g.fly_for(0.5, 1.3 * W)
        g.fly_for(0.2, W)
        # Timed on the plant's clock (its frames' sim time), not on this process's wall clock, which a
        # loaded machine stretches while the plant keeps time: from the newest frame before the last
        # command was sent (the plant took it later) to the first frame the failsafe flew, told apart
        # by its thrust. (A plant that fell behind flies a catch-up batch and sends only its newest
        # frame: any one command's frames may all be missing.)
        sent_after_us = g.wait("SKEIN_GROUND_TRUTH", timeout=5.0).time_usec
        last = 0.99 * W
        g.wrench(last)
        g.wait("STATUSTEXT", lambda m: "failsafe" in m.text, timeout=5.0)
        g.pump(0.05)  # the failsafe's first frame may come just after its text
        commanded = (1.3 * W, W, last)
        fired = next(m for m in g.of("SKEIN_GROUND_TRUTH") if m.time_usec > sent_after_us
                     and not any(m.thrust_applied == pytest.approx(c, rel=1e-5) for c in commanded))
        assert (fired.time_usec - sent_after_us) / 1e6 < 0.6
        g.wait("HEARTBEAT", lambda m: m.system_status == mavlink.MAV_STATE_CRITICAL, timeout=1.5)
        # Commands are refused until cleared; then accepted again.
        before = g.fresh_stats().refused_commands
        g.wrench(W)
        assert g.fresh_stats().refused_commands == before + 1
        # A longer timeout while the commands flow again: this process reads every telemetry message, and
        # on a loaded machine it read the clear's answer more than 0.2 s after the plant cleared it, so
        # the plant, rightly, fired again before the first new command came.
        assert g.param_set("FS_TIMEOUT", 1.0) == pytest.approx(1.0)
        assert g.command(mavlink.MAV_CMD_SKEIN_FAILSAFE_CLEAR).result == mavlink.MAV_RESULT_ACCEPTED
        g.log.clear()
        # Commands are accepted again: no refusals, ACTIVE; and a climb, so that the next silence starts in
        # the air however far down the first failsafe got (a loaded machine gives it longer).
        g.fly_for(1.1, 1.2 * W)
        assert g.of("SKEIN_LINK_STATS")[-1].refused_commands == before + 1
        assert {m.system_status for m in g.of("HEARTBEAT")} == {mavlink.MAV_STATE_ACTIVE}, g.texts()
        # Silence again: levels, descends at about 0.5 m/s, lands, disarms.
        assert g.param_set("FS_TIMEOUT", 0.2) == pytest.approx(0.2)
        g.log.clear()
        g.wait("STATUSTEXT", lambda m: "failsafe landing complete" in m.text, timeout=8.0)
        g.wait("HEARTBEAT", lambda m: m.system_status == mavlink.MAV_STATE_STANDBY
               and not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, timeout=1.5)
        assert any(t.startswith("landed at 0.") for t in g.texts()), g.texts()
        vz = [m.vz for m in g.of("LOCAL_POSITION_NED")]
        assert max(vz) == pytest.approx(0.5, abs=0.1)  # NED: positive is down
        att = g.of("ATTITUDE")
        assert max(abs(m.roll) + abs(m.pitch) for m in att) < 0.05
        assert g.wait("LOCAL_POSITION_NED").z == 0.0
        assert not any("EMERGENCY" in t for t in g.texts())


def _quat_ned(roll: float, pitch: float, yaw: float) -> list[float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy]


@pytest.mark.slow
def test_set_attitude_target_flown_by_onboard_controller() -> None:
    with running(config()) as srv, gcs_for(srv) as g:
        assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
        q = _quat_ned(0.2, -0.1, math.pi / 2)
        throttle = 1.1 * W / P.thrust_max_n
        # PX4's offboard rule: setpoints stream first, then the switch to OFFBOARD; only then are they flown.
        g.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0b111, q, 0, 0, 0, throttle))
        assert g.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            g.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0b111, q, 0, 0, 0, throttle))
            g.pump(0.02)
        att = g.wait("ATTITUDE")
        assert att.roll == pytest.approx(0.2, abs=0.02) and att.pitch == pytest.approx(-0.1, abs=0.02)
        assert att.yaw == pytest.approx(math.pi / 2, abs=0.02)
        assert g.wait("LOCAL_POSITION_NED").z < -0.05
        # Body rates only (attitude ignored): a yaw rate of 0.5 rad/s, FRD.
        end = time.monotonic() + 1.0
        mask = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE | 0b011
        while time.monotonic() < end:
            g.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, mask, [1, 0, 0, 0], 0, 0, 0.5, throttle))
            g.pump(0.02)
        assert g.wait("ATTITUDE").yawspeed == pytest.approx(0.5, abs=0.05)
        g.arm(False)


def test_parameters_list_read_set_and_range_checks() -> None:
    with running(config(command_timeout_s=30.0)) as srv, gcs_for(srv) as g:
        g.send(mavlink.MAVLink_param_request_list_message(1, 1))
        end = time.monotonic() + 3.0
        values: dict[str, Msg] = {}
        while time.monotonic() < end and (not values or len(values) < next(iter(values.values())).param_count):
            for m in g.pump(0.02):
                if m.get_type() == "PARAM_VALUE":
                    values[m.param_id] = m
        required = {"SIM_MASS", "SIM_IXX", "SIM_IYY", "SIM_IZZ", "SIM_CT", "SIM_CD", "SIM_ARM", "SIM_IR",
                    "SIM_WMAX", "SIM_RHO", "SIM_CDRAG", "SIM_AX", "SIM_AY", "SIM_AZ", "SIM_RCX", "SIM_RCY",
                    "SIM_RCZ", "SIM_TAU_M", "SIM_INIT_N", "SIM_INIT_E", "SIM_INIT_D", "SIM_INIT_YAW",
                    "SIM_WIND_SPD", "SIM_WIND_DIR", "SIM_WIND_OMG", "SIM_WIND_VZ", "SIM_WIND_SEED", "FS_TIMEOUT"}
        assert required <= set(values) and len(values) == len(PARAMS)
        assert sorted(m.param_index for m in values.values()) == list(range(len(PARAMS)))
        assert all(m.param_type == mavlink.MAV_PARAM_TYPE_REAL32 and len(n) <= 16 for n, m in values.items())
        assert values["SIM_MASS"].param_value == pytest.approx(1.3)
        assert values["SIM_INIT_YAW"].param_value == pytest.approx(math.pi / 2)
        assert values["FS_TIMEOUT"].param_value == pytest.approx(30.0)
        # Read by name and by index.
        g.send(mavlink.MAVLink_param_request_read_message(1, 1, b"SIM_IXX", -1))
        assert g.wait("PARAM_VALUE", lambda m: m.param_id == "SIM_IXX").param_value == pytest.approx(0.081)
        g.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", 0))
        assert g.wait("PARAM_VALUE").param_id == PARAMS[0].name
        # Set, with range checks: refused values leave the parameter unchanged, with a reason.
        assert g.param_set("SIM_MASS", 1.5) == pytest.approx(1.5)
        assert g.param_set("SIM_MASS", float("nan")) == pytest.approx(1.5)
        assert g.param_set("SIM_MASS", -1.0) == pytest.approx(1.5)
        assert g.param_set("FS_TIMEOUT", 0.001) == pytest.approx(30.0)
        texts = g.texts()
        assert any("SIM_MASS" in t and "finite" in t for t in texts)
        assert any("SIM_MASS" in t and "outside" in t for t in texts)
        assert any("FS_TIMEOUT" in t and "outside" in t for t in texts)
        g.send(mavlink.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
        g.wait("STATUSTEXT", lambda m: "unknown parameter" in m.text)
        # Initial state (NED) moves the vehicle while disarmed.
        g.param_set("SIM_INIT_N", 2.0)
        g.param_set("SIM_INIT_E", -1.0)
        g.param_set("SIM_INIT_YAW", 0.0)
        time.sleep(0.05)
        g.pump()
        lpn = g.wait("LOCAL_POSITION_NED")
        assert (lpn.x, lpn.y, lpn.z) == pytest.approx((2.0, -1.0, 0.0))
        assert g.wait("ATTITUDE").yaw == pytest.approx(0.0, abs=1e-6)  # facing north
        # Wind: 5 m/s towards ENU direction 0 (east) = NED +y.
        g.param_set("SIM_WIND_SPD", 5.0)
        time.sleep(0.05)
        g.pump()
        gt = g.wait("SKEIN_GROUND_TRUTH")
        assert gt.wind_ned[1] == pytest.approx(5.0, abs=0.6) and abs(gt.wind_ned[0]) < 0.1
        # While armed: physical parameters refused, the initial state stored but not applied.
        assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
        assert g.param_set("SIM_MASS", 1.4) == pytest.approx(1.5)
        assert any("SIM_MASS" in t and "armed" in t for t in g.texts())
        assert g.param_set("SIM_INIT_N", 3.0) == pytest.approx(3.0)
        time.sleep(0.05)
        g.pump()
        assert g.wait("LOCAL_POSITION_NED").x == pytest.approx(2.0)
        assert srv.plant.params[0].mass_kg == 1.5


@pytest.mark.slow
def test_bad_input_never_breaks_the_plant() -> None:
    with running(config(command_timeout_s=30.0)) as srv, gcs_for(srv) as g:
        g.wait("HEARTBEAT")
        rng = random.Random(1)
        arm = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        good = g.pack(arm)
        g.send_raw(bytes(rng.randrange(256) for _ in range(600)))  # garbage
        g.send_raw(good[:-1] + bytes([good[-1] ^ 0x55]))  # bad CRC
        g.send_raw(good[:-5])  # truncated
        g.send_raw(b"\xfd")  # a lone magic byte
        g.send_raw(b"\x00\x01garbage" + g.pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
        g.send_raw(g.pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), v1=True))  # MAVLink 1 is fine
        g.send(replace_target(arm, 42))  # for another vehicle
        g.send(mavlink.MAVLink_system_time_message(0, 0))  # valid, not handled here
        assert g.command(31999).result == mavlink.MAV_RESULT_UNSUPPORTED
        # A flood: garbage and valid-but-unhandled messages, far faster than the plant reads.
        junk = bytes(rng.randrange(256) for _ in range(200))
        rds = g.pack(mavlink.MAVLink_request_data_stream_message(1, 1, 0, 10, 1))
        t_flood = time.monotonic()
        for k in range(6000):
            g.send_raw(junk if k % 2 else rds)
        for _ in range(50):  # expensive to parse: every byte a frame start with bad flags
            g.send_raw(b"\xfd" * 60000)
        g.pump(0.3)
        assert any("for system 42" in t for t in g.texts())
        # Still alive, still disarmed, still real time, state untouched.
        g.log.clear()
        g.pump(1.0)
        gts = g.of("SKEIN_GROUND_TRUTH")
        assert len(gts) > 300
        sim = (gts[-1].time_usec - gts[0].time_usec) / 1e6
        assert sim == pytest.approx(1.0, abs=0.25)
        assert g.wait("HEARTBEAT").system_status == mavlink.MAV_STATE_STANDBY
        st = g.fresh_stats()
        assert st.bad_frames >= 5 and st.wrong_target == 1 and st.unknown_messages >= 2
        assert st.rx_frames >= 5
        # Bad values: NaN, inf, negative thrust; a wrench beyond reach is saturated, not refused.
        assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
        for _ in range(100):
            g.wrench(float("nan"))
            g.wrench(W, (float("inf"), 0.0, 0.0))
            g.wrench(-1.0)
        g.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0, [float("nan")] * 4, 0, 0, 0, 0.5))
        g.send(mavlink.MAVLink_param_set_message(1, 1, b"SIM_MASS", float("nan"), mavlink.MAV_PARAM_TYPE_REAL32))
        g.pump(0.2)
        assert g.wait("LOCAL_POSITION_NED").z == 0.0
        assert g.wait("SKEIN_GROUND_TRUTH").thrust_applied == 0.0
        g.wrench(0.2 * W, (0.0, 0.0, 1.0))  # yaw torque beyond reach; too little thrust to lift off
        gt = g.wait("SKEIN_GROUND_TRUTH", lambda m: m.thrust_applied > 0)
        assert gt.saturated_rotors != 0
        st = g.fresh_stats()
        assert st.bad_values == 302 and st.saturated_commands == 1 and st.refused_commands == 0
        sys_status = g.wait("SYS_STATUS")
        assert sys_status.errors_comm == min(st.bad_frames, 0xFFFF) and sys_status.errors_count2 == 302
        texts = g.texts()
        assert any("rejected" in t for t in texts) and any("saturated" in t for t in texts)
        g.wait_text(lambda t: re.match(r"x\d+ wrench rejected", t) is not None)  # a summary with a count
        assert sum("rejected" in t for t in g.texts()) <= 4  # rate limited
        # And then it flies a normal sequence.
        g.fly_for(0.8, 1.4 * W)
        assert g.wait("LOCAL_POSITION_NED").z < -0.2
        assert time.monotonic() - t_flood < 10


def replace_target(msg: Msg, target: int) -> Msg:
    msg.target_system = target
    return msg


def test_out_address_gets_pushed_without_asking() -> None:
    sink = Gcs(("127.0.0.1", 9))  # never sends anything
    try:
        with running(replace(config(), vehicles=(VehicleConfig(port=0, out=sink.sock.getsockname()),))):
            hb = sink.wait("HEARTBEAT", timeout=2.0)
            assert hb.type == mavlink.MAV_TYPE_QUADROTOR
            sink.wait("SKEIN_GROUND_TRUTH")
    finally:
        sink.close()


def test_a_mavutil_ground_station_sees_a_quadrotor() -> None:
    """What MAVProxy does on connecting: mavutil udpout, plain ardupilotmega dialect (no Skein)."""
    from pymavlink import mavutil

    # mavutil "upgrades" to MAVLink 2 process-wide (environment, module global): put them back after.
    saved_env, saved_module = os.environ.get("MAVLINK20"), mavutil.mavlink
    with running(config()) as srv:
        host, port = srv.endpoints[0].address
        conn = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=255, dialect="ardupilotmega")
        try:
            conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb = conn.wait_heartbeat(timeout=5)
            assert hb is not None and hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
            conn.param_fetch_all()
            end = time.monotonic() + 5
            while time.monotonic() < end and len(conn.params) < len(PARAMS):
                conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
            assert len(conn.params) == len(PARAMS) and conn.params["SIM_MASS"] == pytest.approx(1.3)
            att = conn.recv_match(type="ATTITUDE", blocking=True, timeout=2)
            hud = conn.recv_match(type="VFR_HUD", blocking=True, timeout=2)
            # VFR_HUD's altitude is above mean sea level: the default origin's 488 m at local height 0.
            assert att is not None and abs(att.roll) < 1e-6 and hud is not None and hud.alt == 488.0
        finally:
            conn.close()
            if saved_env is None:
                os.environ.pop("MAVLINK20", None)
            else:
                os.environ["MAVLINK20"] = saved_env
            mavutil.mavlink = saved_module


# --- lockstep -------------------------------------------------------------------------------------


def _frames(g: Gcs, t_us: int | None = None, timeout: float = 2.0) -> Msg:
    """The next frame's SKEIN_GROUND_TRUTH (after its ATTITUDE and LOCAL_POSITION_NED), of time t_us
    if given (skipping keep-alive repeats of the one before)."""
    return g.wait("SKEIN_GROUND_TRUTH", lambda m: t_us is None or m.time_usec == t_us, timeout=timeout)


def _frame_of(g: Gcs, gt: Msg) -> list[Msg]:
    return next(d for d in reversed(g.datagrams) if d and d[-1] is gt)


def _lockstep_run(seed: int, steps: int) -> list[tuple[bytes, bytes, bytes]]:
    cfg = replace(config(lockstep=True, wind=WindParams(speed_mps=5.0, direction_rad=7 * math.pi / 4)), seed=seed)
    out: list[tuple[bytes, bytes, bytes]] = []
    with running(cfg) as srv, gcs_for(srv) as g:
        assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
        seen: set[int] = set()
        while len(out) < steps:
            gt = _frames(g)
            if gt.time_usec in seen:
                continue  # a keep-alive repeat
            seen.add(gt.time_usec)
            d = _frame_of(g, gt)
            assert [m.get_type() for m in d] == ["ATTITUDE", "LOCAL_POSITION_NED", "SKEIN_GROUND_TRUTH"]
            assert gt.time_usec == 2000 * len(out)
            out.append(tuple(payload(m) for m in d))  # type: ignore[arg-type]
            k = len(out)
            thrust = 1.3 * W if k < steps // 2 else 0.9 * W
            g.wrench(thrust, (0.002, -0.003, 0.001), gt.time_usec)
    return out


def test_lockstep_runs_are_bit_identical() -> None:
    a = _lockstep_run(seed=7, steps=300)
    b = _lockstep_run(seed=7, steps=300)
    assert a == b
    c = _lockstep_run(seed=8, steps=20)
    assert c != a[:20]  # the seed matters (wind noise)
    z = mavlink.MAVLink_local_position_ned_message.unpacker.unpack(
        a[-1][1].ljust(mavlink.MAVLink_local_position_ned_message.unpacker.size, b"\x00"))[3]
    assert z < -0.1  # it flew: the runs are not trivially equal


def test_lockstep_handshake_multi_vehicle() -> None:
    with running(config(n=2, lockstep=True)) as srv, gcs_for(srv, 0) as g1, gcs_for(srv, 1) as g2:
        assert _frames(g1).time_usec == 0 and _frames(g2).time_usec == 0
        # Vehicle 1 answers, vehicle 2 does not: nothing advances, vehicle 2 gets keep-alives.
        g1.wrench(W, t_us=0)
        g2.log.clear()
        g1.log.clear()
        g2.pump(0.55)
        g1.pump()
        assert [m.time_usec for m in g2.of("SKEIN_GROUND_TRUTH")] in ([0, 0], [0, 0, 0])
        assert g1.of("SKEIN_GROUND_TRUTH") == []
        # Vehicle 2 (disarmed, so refused) still completes the handshake.
        g2.wrench(W, t_us=0)
        first = _frame_of(g1, _frames(g1, 2000))
        _frames(g2, 2000)
        # A duplicate (previous frame's time): the current frame again, same bytes.
        g1.wrench(W, t_us=0)
        again = _frame_of(g1, _frames(g1, 2000))
        assert again is not first and [payload(m) for m in again] == [payload(m) for m in first]
        # Stale: counted, ignored.
        g1.wrench(W, t_us=123456)
        st = g1.fresh_stats()
        assert st.refused_commands == 2  # disarmed (t=0) and stale
        assert any("stale" in t for t in g1.texts())
        for g in (g1, g2):
            g.wrench(W, t_us=2000)
        _frames(g1, 4000)
        _frames(g2, 4000)
        # Reset: ACK, then the t = 0 frames, back at the initial state.
        assert g2.command(mavlink.MAV_CMD_SKEIN_SIM_RESET, 3.0).result == mavlink.MAV_RESULT_ACCEPTED
        _frames(g1, 0)
        _frames(g2, 0)
        assert srv.seed == 3
        g1.wait_text(lambda t: "reset" in t)


def test_lockstep_nonfinite_state_is_an_emergency_not_a_crash() -> None:
    with running(config(lockstep=True)) as srv, gcs_for(srv) as g:
        assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
        _frames(g, 0)
        g.wrench(1.2 * W, t_us=0)
        _frames(g, 2000)
        srv.plant.state[0, 0] = float("nan")  # the loop is waiting for our command: no race
        g.wrench(1.2 * W, t_us=2000)
        gt = _frames(g, 4000)
        att, lpn, _ = _frame_of(g, gt)
        assert all(math.isfinite(v) for v in (att.roll, att.pitch, att.yaw, lpn.x, lpn.y, lpn.z))
        assert gt.thrust_applied == 0.0
        g.wait_text(lambda t: "EMERGENCY" in t)
        g.wait("HEARTBEAT", lambda m: m.system_status == mavlink.MAV_STATE_EMERGENCY, timeout=1.5)
        assert g.arm() == mavlink.MAV_RESULT_DENIED
        assert g.command(mavlink.MAV_CMD_SKEIN_SIM_RESET, -1.0).result == mavlink.MAV_RESULT_ACCEPTED
        _frames(g, 0)
        assert g.arm() == mavlink.MAV_RESULT_ACCEPTED


@pytest.mark.slow
def test_lockstep_attitude_target_counts_and_a_crash_is_an_emergency() -> None:
    with running(config(lockstep=True)) as srv, gcs_for(srv) as g:
        assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
        level = _quat_ned(0.0, 0.0, math.pi / 2)
        t_us = 0
        for k in range(1400):
            gt = _frames(g, t_us)
            if k == 1:  # streamed once, now OFFBOARD (PX4's rule): flown from here on
                assert g.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED
            if k < 500:  # climb on the onboard attitude controller: time_boot_ms answers the frame
                g.send(mavlink.MAVLink_set_attitude_target_message(t_us // 1000, 1, 1, 0b111, level, 0, 0, 0, 0.7))
            else:  # then cut the thrust
                g.wrench(0.0, t_us=t_us)
            if k == 499:
                assert _frame_of(g, gt)[1].z < -1.5
            if gt.on_ground and k > 500:
                break
            t_us += 2000
        else:
            raise AssertionError("never came down")
        assert any("crashed" in t for t in g.texts()) or g.wait_text(lambda t: "crashed" in t)
        g.wait("HEARTBEAT", lambda m: m.system_status == mavlink.MAV_STATE_EMERGENCY, timeout=1.5)
        assert srv.autopilots[0].emergency and not srv.autopilots[0].armed


# --- the real program -----------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sitl_plant_subprocess(sig: int) -> None:
    args = ["--listen", "127.0.0.1:0", "--vehicle", "sysid=2,port=0,x=1,y=0.5"]
    if sig == signal.SIGINT:
        args.append("--lockstep")
    proc = subprocess.Popen(plant_command() + args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None
        addrs = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line, proc.stderr.read() if proc.stderr else ""
            m = re.search(r"sysid (\d+) on udp ([\d.]+):(\d+)", line)
            if m:
                addrs.append((int(m.group(1)), (m.group(2), int(m.group(3)))))
            if line.startswith("sitl-plant: running"):
                break
        assert [a[0] for a in addrs] == [1, 2]
        g = Gcs(addrs[1][1], 2)
        try:
            g.hello()
            hb = g.wait("HEARTBEAT", timeout=5.0)
            assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.get_srcSystem() == 2
            lpn = g.wait("LOCAL_POSITION_NED", timeout=5.0)
            assert (lpn.x, lpn.y) == pytest.approx((0.5, 1.0))  # ENU (1, 0.5) is NED (0.5, 1)
        finally:
            g.close()
        assert stop_process(proc, sig) == 0
        assert "stopped" in proc.stdout.read()
        for _, addr in addrs:  # sockets closed: the ports are free again
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(addr)
            s.close()
    finally:
        stop_process(proc, signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.parametrize(("args", "key"), [
    (["--listen", "127.0.0.1:notaport"], "--listen"),
    (["--vehicle", "sysid=2"], "--vehicle #1.port"),
    (["--listen", "127.0.0.1:0", "--control-period", "0.0015"], "control_period_s"),
    (["--config", "BADTOML"], "vehicle[0].prot"),
])
def test_sitl_plant_bad_config_exits_2_with_one_line(args: list[str], key: str, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[[vehicle]]\nsysid = 1\nprot = 5\n")
    args = [str(bad) if a == "BADTOML" else a for a in args]
    proc = subprocess.run(plant_command() + args, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in proc.stderr, proc.stderr
