"""The plant's fleet-level paths (issue 7) against the per-vehicle code they replace: the same bytes,
states, events and counters, bit for bit.

- `Fleet.control` / `Fleet.after_step` (one compiled check, Python only where needed) against each
  autopilot's own `control` / `after_step`;
- `fleet_frames` (one compiled call, fastcodec packing) against `tests/frame_reference.py` + `Link.pack`;
- `decode_commands` (one fastcodec scan per batch) against pymavlink's decode, datagram by datagram;
- whole lockstep sessions of a many-vehicle process with the fleet paths on and off;
- housekeeping spread over its period, and the VFR_HUD default for many vehicles.
"""

from __future__ import annotations

import itertools
import math
import random
import select
import socket
import struct
import time
from typing import Any

import numpy as np
import pytest

from mavlink_dialect import mavlink
from mavlink_dialect.frames import frd_to_flu
from sitl_plant.autopilot.fleet import Fleet
from sitl_plant.config import PlantConfig, VehicleConfig, config_from_dict
from sitl_plant.physics.dynamics import resting, resting_fleet
from sitl_plant.physics.params import InitialState, VehicleParams
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.rotors import mix, mix_checked, rotor_thrusts, saturated_bits, wrench, wrench_fleet
from sitl_plant.physics.wind import PaperWind, WindParams
from sitl_plant.wire import server as server_mod
from sitl_plant.wire.commands import decode_commands
from sitl_plant.wire.housekeeping import Rota
from sitl_plant.wire.link import Link
from sitl_plant.wire.reports import LinkStats
from sitl_plant.wire.server import Server
from sitl_plant.wire.telemetry import fleet_frames
from tests.autopilot_helpers import Env
from tests.frame_reference import frame_payloads
from tests.plant_wire_helpers import running

P = VehicleParams()
W = P.hover_thrust_n
COMMAND_IDS = (mavlink.MAVLINK_MSG_ID_THRUST_TORQUE_TARGET, mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET)


def _fleet_plant(n: int, seed: int) -> Plant:
    rng = np.random.default_rng(seed)
    params = [P.varied(1.0 + 0.02 * (i % 5), 1.0 - 0.01 * (i % 3)) for i in range(n)]
    height = [3.0 if i % 3 == 0 else 0.3 if i % 6 == 5 else 0.0 for i in range(n)]  # 0.3 m: lands when dropped
    init = [InitialState((float(i), 0.0, height[i]), float(rng.uniform(-3, 3))) for i in range(n)]
    plant = Plant(params, init)
    plant.wind = PaperWind([WindParams(speed_mps=float(i % 4)) for i in range(n)], seed, list(range(1, n + 1)))
    return plant


# --- compiled fleet kernels against their per-vehicle versions -------------------------------------------


def test_fleet_kernels_equal_the_per_vehicle_functions() -> None:
    plant = _fleet_plant(40, 1)
    rng = np.random.default_rng(2)
    plant.rotor_cmd[:] = rng.uniform(-1.0, 40.0, plant.rotor_cmd.shape)
    plant.rotor_cmd[::5] = 0.0
    plant.rotor_cmd[1::7] = P.rotor_speed_max
    plant.step(3)
    Pk = plant.packed_params
    applied = wrench_fleet(plant.rotor_cmd, Pk)
    rest = resting_fleet(plant.state, plant.rotor_cmd, plant.wind_now, Pk)
    truth, applied2, sat, rest2 = plant.frame_outputs()
    assert np.array_equal(truth, plant.truth()) and np.array_equal(applied, applied2) and np.array_equal(rest, rest2)
    for i in range(plant.n):
        t, tau = wrench(plant.rotor_cmd[i], Pk[i])
        assert applied[i, 0] == t and np.array_equal(applied[i, 1:], tau)
        assert rest[i] == resting(plant.state[i], plant.rotor_cmd[i], plant.wind_now[i], Pk[i])
        w = plant.rotor_cmd[i]
        assert sat[i] == saturated_bits(w, Pk[i]) == sum(1 << k for k in range(4) if w[k] <= 0.0
                                                          or w[k] >= plant.params[i].rotor_speed_max)
    assert rest.any() and not rest.all() and sat.any() and (sat == 0).any()


def test_premix_equals_command_wrench_mixing() -> None:
    plant = _fleet_plant(6, 3)
    rng = np.random.default_rng(4)
    k = 500
    vehicles = rng.integers(0, plant.n, k)
    thrust = rng.uniform(0.0, 3.0 * W, k)
    torque = rng.normal(0.0, 0.5, (k, 3)) * rng.choice([0.0, 0.01, 1.0], (k, 1))
    f_max = np.array([p.rotor_thrust_max_n for p in plant.params])
    sat, w = mix_checked(thrust, torque, vehicles, plant.packed_params, f_max)
    for j in range(k):
        p = plant.packed_params[vehicles[j]]
        f = rotor_thrusts(thrust[j], torque[j], p).tolist()
        tol = 1e-9 * f_max[vehicles[j]]
        assert sat[j] == (min(f) < -tol or max(f) > f_max[vehicles[j]] + tol)
        assert np.array_equal(w[j], mix(float(thrust[j]), torque[j], p))
    assert sat.any() and not sat.all()


# --- Fleet.control / after_step against the autopilots one by one ---------------------------------------


def _twin(n: int, seed: int) -> tuple[Plant, Fleet]:
    plant = _fleet_plant(n, seed)
    cfgs = [VehicleConfig(sysid=i + 1, command_timeout_s=0.05 + 0.02 * (i % 3)) for i in range(n)]
    return plant, Fleet(plant, cfgs, Env(), 0.01)


@pytest.mark.slow
def test_fleet_periods_equal_per_vehicle_periods_bit_for_bit() -> None:
    n = 24
    a, fa = _twin(n, 5)
    b, fb = _twin(n, 5)
    rng = random.Random(6)
    now = 0.0
    for ap in (*fa.autopilots, *fb.autopilots):
        if ap.i % 6 != 5:
            ap.arm(now)
    for period in range(400):
        now += 0.01
        for i in range(n):
            # The same commands on both: some stop commanding (failsafe), some fly attitude, some
            # saturate, some cut thrust (fall, land or crash), one goes non-finite.
            r = rng.random()
            kind = i % 6
            if kind == 0 or (kind == 1 and period < 100):
                t = W * (1.4 if period < 150 else 0.7) * (1.0 + 0.02 * (i % 5))
                tq = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.0])
                for f in (fa, fb):
                    f.autopilots[i].command_wrench(t, tq.copy(), now)
            elif kind == 2 and r < 0.9:
                for f in (fa, fb):
                    f.autopilots[i].command_wrench(3.5 * W, np.array([0.5, -0.4, 0.2]), now)
            elif kind == 3 and period < 250:
                from sitl_plant.autopilot.attitude import AttitudeSetpoint

                sp = AttitudeSetpoint((0.05, -0.03, 0.2), (0.0, 0.0, 0.1), 0.6 * 4 * P.rotor_thrust_max_n)
                for f in (fa, fb):
                    f.autopilots[i].command_attitude(sp, now)
            elif kind == 4 and period == 200:
                for f in (fa, fb):
                    f.autopilots[i].command_wrench(0.0, np.zeros(3), now)
        if period == 120:
            a.state[7, 3] = b.state[7, 3] = math.nan
        if period == 160:
            a.state[13, 9] = b.state[13, 9] = 2e12
        fa.control(now, realtime=True)
        for ap in fb.autopilots:
            ap.control(now, realtime=True)
        a.step(10)
        b.step(10)
        fa.after_step()
        for ap in fb.autopilots:
            ap.after_step()
        assert a.state.tobytes() == b.state.tobytes(), period
        assert a.rotor_cmd.tobytes() == b.rotor_cmd.tobytes(), period
        for x, y in zip(fa.autopilots, fb.autopilots, strict=True):
            assert (x.armed, x.failsafe, x.emergency, x.airborne, x.events) == \
                (y.armed, y.failsafe, y.emergency, y.airborne, y.events), (period, x.i)
            assert np.array_equal(x._last_good, y._last_good)
    texts = " ".join(t for ap in fa.autopilots for _, t in ap.events)
    for what in ("failsafe", "landed", "EMERGENCY", "non-finite", "diverged"):
        assert what in texts, what  # the scenario went through every branch


# --- telemetry frames --------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["nominal", "nan", "inf", "float32 overflow", "yaw wrap edges"])
def test_fleet_frames_are_frame_payloads(case: str) -> None:
    plant = _fleet_plant(30, 7)
    rng = np.random.default_rng(8)
    plant.rotor_cmd[:] = rng.uniform(0.0, 40.0, plant.rotor_cmd.shape)
    plant.rotor_cmd[::4] = 0.0
    plant.step(5)
    if case == "nan":
        plant.state[3, 1] = math.nan
    elif case == "inf":
        plant.state[4, 10] = -math.inf
    elif case == "float32 overflow":
        plant.state[5, 9] = 1e39
        plant.state[6, 2] = math.inf  # clamped too, as struct's fallback does for the whole fleet
    elif case == "yaw wrap edges":  # yaw_ned = wrap(pi/2 - yaw): exactly +-pi, just past, and far out
        edges = [-math.pi / 2, 3 * math.pi / 2, -math.pi / 2 + 1e-15, -math.pi / 2 - 1e-15, 101.0, -57.3, 0.0]
        for i, yaw in enumerate(edges):
            plant.state[i, 8] = yaw
    t_us, ref = frame_payloads(plant)
    ff = fleet_frames(plant)
    assert ff.t_us == t_us
    for i in range(plant.n):
        assert ff.payloads(i) == ref[i], i


def test_fleet_packing_is_link_pack_byte_for_byte() -> None:
    n = 12
    plant = _fleet_plant(n, 9)
    plant.rotor_cmd[:] = 20.0
    plant.step(4)
    _, ref = frame_payloads(plant)
    links = [Link("127.0.0.1", 0, None, 10 + i, 1 + i % 2, LinkStats()) for i in range(n)]
    try:
        for i, lk in enumerate(links):
            lk.tx.seq = (250 + 3 * i) % 256
        seq = np.array([lk.tx.seq for lk in links], np.uint8)
        buf, off = fleet_frames(plant).pack(seq, np.array([10 + i for i in range(n)], np.uint8),
                                           np.array([1 + i % 2 for i in range(n)], np.uint8))
        for i, lk in enumerate(links):
            assert buf[off[i]:off[i + 1]] == b"".join(lk.pack(*p) for p in ref[i])
            assert seq[i] == lk.tx.seq
    finally:
        for lk in links:
            lk.close()


# --- command decoding ---------------------------------------------------------------------------------


def _random_datagrams(rng: random.Random, k: int) -> list[bytes]:
    mav = mavlink.MAVLink(None, 255, 190)
    signed = mavlink.MAVLink(None, 255, 190)
    signed.signing.secret_key = bytes(32)
    signed.signing.sign_outgoing = True
    signed.signing.timestamp = 1

    def wrench(target: int) -> bytes:
        vals = [rng.choice([0.0, 1.0, -2.5, 1e30, math.nan, math.inf, rng.uniform(-50, 50)]) for _ in range(4)]
        m = mavlink.MAVLink_thrust_torque_target_message(rng.randrange(0, 2**40), target, 1, vals[0], vals[1:])
        out = m.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return out

    def attitude(target: int) -> bytes:
        q = [rng.uniform(-1, 1) for _ in range(4)]
        m = mavlink.MAVLink_set_attitude_target_message(rng.randrange(0, 2**32), target, 1, rng.randrange(256), q,
                                                         rng.uniform(-3, 3), 0.0, rng.uniform(-1, 1), rng.random())
        return m.pack(mav)

    out = []
    for _ in range(k):
        r = rng.random()
        target = rng.choice([0, 1, 1, 1, 2])
        if r < 0.4:
            out.append(wrench(target))
        elif r < 0.55:
            out.append(attitude(target))
        elif r < 0.65:
            out.append(wrench(target) + attitude(target))
        elif r < 0.7:
            out.append(wrench(target) + mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav))
        elif r < 0.75:
            b = bytearray(wrench(target))
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            out.append(bytes(b))
        elif r < 0.8:
            out.append(wrench(target)[:-3])
        elif r < 0.85:
            out.append(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5)
                       .pack(mav, force_mavlink1=True))
        elif r < 0.9:
            out.append(mavlink.MAVLink_thrust_torque_target_message(5, 1, 1, 1.0, [0, 0, 0]).pack(signed))
        elif r < 0.95:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40))))
        else:
            out.append(b"")
    return out


def test_decode_commands_agrees_with_pymavlink() -> None:
    rng = random.Random(10)
    datagrams = _random_datagrams(rng, 600)
    batch = decode_commands(datagrams)
    stats = LinkStats()
    link = Link("127.0.0.1", 0, None, 1, 1, stats)
    try:
        fast = 0
        for data, cmds in zip(datagrams, batch.per_datagram, strict=True):
            bad0 = stats.bad_frames
            msgs, _ = link.decode(data)
            # The fast path takes a datagram iff pymavlink finds nothing wrong in it and it is only
            # unsigned MAVLink 2 commands; everything else goes to pymavlink, which counts it.
            only_commands = bool(msgs) and all(
                m.get_msgId() in COMMAND_IDS and m.get_msgbuf()[0] == 0xFD and not m.get_header().incompat_flags & 1
                for m in msgs)
            assert (cmds is not None) == (stats.bad_frames == bad0 and only_commands), data.hex()
            if cmds is None:
                continue
            fast += 1
            assert stats.bad_frames == bad0 and len(msgs) == len(cmds)
            for m, c in zip(msgs, cmds, strict=True):
                assert m.get_msgId() == c.msgid and m.target_system == c.target_system and m.get_type() == c.get_type()
                if c.msgid == mavlink.MAVLINK_MSG_ID_THRUST_TORQUE_TARGET:
                    assert m.time_usec == c.time_usec
                    assert struct.pack("<d", float(m.thrust)) == struct.pack("<d", c.thrust)
                    flu = frd_to_flu(m.torque).tolist()  # what `_on_wrench` does
                    assert struct.pack("<3d", *flu) == struct.pack("<3d", *c.torque_flu.tolist())
                else:
                    assert (m.time_boot_ms, m.type_mask) == (c.time_boot_ms, c.type_mask)
                    assert struct.pack("<8d", *m.q, m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust) == \
                        struct.pack("<8d", *c.q, c.body_roll_rate, c.body_pitch_rate, c.body_yaw_rate, c.thrust)
        assert fast > 300
        assert len(batch.wrenches) == len(batch.datagram) == len(batch.thrust) == len(batch.torque_flu)
    finally:
        link.close()


# --- whole sessions: fleet paths on and off -------------------------------------------------------------


def _session(n: int, steps: int) -> tuple[list[list[tuple[int, bytes]]], list[dict[str, int]]]:
    """A lockstep session of n vehicles doing different things; every frame's payloads, and each
    vehicle's SKEIN_LINK_STATS counters at the end."""
    vehicles = tuple(VehicleConfig(sysid=i + 1, port=0, params=P.varied(1.0 + 0.01 * i, 1.0),
                                   initial=InitialState((float(i), 0.0, 2.0 if i % 5 == 4 else 0.0), 0.2 * i),
                                   wind=WindParams(speed_mps=1.0 + i) if i % 2 else WindParams(0.0, noise_mps=0.0))
                     for i in range(n))
    frames: list[list[tuple[int, bytes]]] = [[] for _ in range(n)]
    stats: list[dict[str, int]] = [{} for _ in range(n)]
    with running(PlantConfig(vehicles=vehicles, lockstep=True, seed=3)) as srv:
        socks, mavs = [], []
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.settimeout(5.0)
            socks.append(s)
            mavs.append(mavlink.MAVLink(None, 255, 190))

        sent = [0] * n

        def send(i: int, m: Any) -> None:
            socks[i].sendto(m.pack(mavs[i]), srv.endpoints[i].address)
            mavs[i].seq = (mavs[i].seq + 1) & 0xFF
            sent[i] += 1

        def frame(i: int, t_us: int) -> None:
            while True:
                msgs = [m for m in mavs[i].parse_buffer(socks[i].recv(65535)) or [] if m.get_type() != "BAD_DATA"]
                for m in msgs:
                    if m.get_type() == "SKEIN_LINK_STATS":
                        stats[i] = {f: getattr(m, f) for f in m.fieldnames[1:]}
                new = not frames[i] or frames[i][-1][0] != t_us  # not a keep-alive repeat
                if msgs and msgs[-1].get_type() == "SKEIN_GROUND_TRUTH" and msgs[-1].time_usec == t_us and new:
                    frames[i].append((t_us, b"".join(bytes(m.get_payload()) for m in msgs)))
                    return

        try:
            for i in range(n):
                send(i, mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
            for i in range(n):
                frame(i, 0)
                if i % 5 != 2:
                    send(i, mavlink.MAVLink_command_long_message(i + 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
            time.sleep(0.1)
            for k in range(steps):
                t_us = 2000 * k
                if k:
                    for i in range(n):
                        frame(i, t_us)
                for i in range(n):
                    kind = i % 5
                    if kind == 1:
                        send(i, mavlink.MAVLink_set_attitude_target_message(t_us // 1000, i + 1, 1, 0b111,
                                                                             [1.0, 0.02, -0.01, 0.1], 0, 0, 0, 0.7))
                    elif kind == 3 and k % 10 == 3:  # a stale one, a wrong target, then the real one
                        send(i, mavlink.MAVLink_thrust_torque_target_message(t_us + 1, i + 1, 1, W, [0, 0, 0]))
                        send(i, mavlink.MAVLink_thrust_torque_target_message(t_us, 99, 1, W, [0, 0, 0]))
                        send(i, mavlink.MAVLink_thrust_torque_target_message(t_us, i + 1, 1, math.nan, [0, 0, 0]))
                    else:
                        thrust = (1.3 if k < steps // 2 else 0.8) * W * (3.0 if kind == 3 and k % 7 == 0 else 1.0)
                        send(i, mavlink.MAVLink_thrust_torque_target_message(t_us, i + 1, 1, thrust,
                                                                             [0.01 * kind, -0.3 * (kind == 3), 0.0]))
            for i in range(n):
                frame(i, 2000 * steps)
                send(i, mavlink.MAVLink_command_long_message(i + 1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                             mavlink.MAVLINK_MSG_ID_SKEIN_LINK_STATS, 0, 0, 0, 0, 0,
                                                             0))
            for i in range(n):
                # The reply to the request counts every frame sent (one sent earlier may still be queued).
                end = time.monotonic() + 2.0
                stats[i] = {}
                while stats[i].get("rx_frames", -1) < sent[i] and time.monotonic() < end:
                    for m in mavs[i].parse_buffer(socks[i].recv(65535)) or []:
                        if m.get_type() == "SKEIN_LINK_STATS":
                            stats[i] = {f: getattr(m, f) for f in m.fieldnames[1:]}
        finally:
            for s in socks:
                s.close()
    return frames, stats


@pytest.mark.slow
def test_many_vehicle_lockstep_is_the_same_with_and_without_the_fleet_paths(
        monkeypatch: pytest.MonkeyPatch) -> None:
    fast = _session(10, 150)
    monkeypatch.setattr(server_mod, "_BATCH_MIN", 10**9)  # pymavlink decode
    slow = _session(10, 150)
    assert fast[0] == slow[0]
    assert fast[1] == slow[1] and all(s["rx_frames"] > 150 for s in fast[1])
    assert any(s["refused_commands"] > 0 for s in fast[1]) and any(s["wrong_target"] > 0 for s in fast[1])
    assert any(s["bad_values"] > 0 for s in fast[1])


# --- housekeeping --------------------------------------------------------------------------------------


def test_rota_spreads_each_vehicle_once_per_period() -> None:
    n, period = 101, 1.0
    rota = Rota(n, period, 100.0)
    assert sorted(rota.due(100.0)) == list(range(n))  # everyone at the start
    sent: dict[int, list[float]] = {i: [] for i in range(n)}
    per_tick = []
    t = 100.0
    while t < 110.0:
        t += 0.01
        due = rota.due(t)
        per_tick.append(len(due))
        for i in due:
            sent[i].append(t)
    assert max(per_tick) <= -(-n // 10)  # at most one group of ~n/10 at a time
    for ts in sent.values():
        assert len(ts) in (9, 10) and np.allclose(np.diff(ts), period, atol=0.011)
    one = Rota(1, period, 0.0)  # one vehicle: the plain schedule
    assert one.due(0.0) == [0] and one.due(0.99) == [] and one.due(1.0) == [0]
    assert one.due(5.5) == [0] and one.due(5.9) == [] and one.due(6.0) == [0]  # late: once, then its phase


def test_vfr_hud_default_depends_on_the_vehicle_count() -> None:
    few = PlantConfig(vehicles=tuple(VehicleConfig(sysid=i + 1) for i in range(10)))
    many = PlantConfig(vehicles=tuple(VehicleConfig(sysid=i + 1) for i in range(11)))
    assert few.hud_period == 0.1 and many.hud_period == 1.0
    assert PlantConfig(vehicles=many.vehicles, hud_period_s=0.1).hud_period == 0.1
    table = {"vehicle": [{"sysid": i + 1, "port": 0} for i in range(11)]}
    assert config_from_dict(table).hud_period == 1.0
    assert config_from_dict({**table, "hud_period_s": 0.0}).hud_period == 0.0


# --- one station socket for the whole process: batched frames, routed commands --------------------------


def _shared_session(n: int, steps: int, batched: bool) -> dict[str, Any]:
    """A lockstep session of n vehicles flown from ONE client socket that sends every period's commands
    in one datagram to vehicle 1's port (batched), or from one socket per vehicle each sending to its
    own port (not batched). Every frame's payloads per vehicle, the datagrams that carried frames
    (source, [(sysid, seq, type)]), every message's (sysid, seq) in arrival order, the counters."""
    vehicles = tuple(VehicleConfig(sysid=i + 1, port=0, params=P.varied(1.0 + 0.01 * i, 1.0),
                                   initial=InitialState((float(i), 0.0, 0.0), 0.2 * i),
                                   wind=WindParams(speed_mps=1.0 + i) if i % 2 else WindParams(0.0, noise_mps=0.0))
                     for i in range(n))
    out: dict[str, Any] = {"frames": [[] for _ in range(n)], "carriers": [], "seqs": [],
                           "stats": [{} for _ in range(n)]}
    frames: list[list[tuple[int, bytes]]] = out["frames"]
    with running(PlantConfig(vehicles=vehicles, lockstep=True, seed=3)) as srv:
        addrs = [ep.address for ep in srv.endpoints]
        socks = []
        for _ in range(1 if batched else n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        mav = mavlink.MAVLink(None, 255, 190)
        rx = [mavlink.MAVLink(None, 255, 190) for _ in socks]

        def send(msgs: list[tuple[int, Any]]) -> None:
            """(vehicle, message) pairs: one datagram to vehicle 1 (batched), else one each to its own."""
            packed = []
            for i, m in msgs:
                packed.append((i, m.pack(mav)))
                mav.seq = (mav.seq + 1) & 0xFF
            if batched:
                socks[0].sendto(b"".join(b for _, b in packed), addrs[0])
            else:
                for i, b in packed:
                    socks[i].sendto(b, addrs[i])

        def read(k: int) -> None:
            data, src = socks[k].recvfrom(65535)
            msgs = [m for m in rx[k].parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
            if batched:
                out["seqs"].extend((m.get_srcSystem(), m.get_seq()) for m in msgs)
            if any(m.get_type() == "SKEIN_GROUND_TRUTH" for m in msgs):
                out["carriers"].append((src, [(m.get_srcSystem(), m.get_seq(), m.get_type()) for m in msgs]))
            by_sys: dict[int, list[Any]] = {}
            for m in msgs:
                by_sys.setdefault(m.get_srcSystem(), []).append(m)
                if m.get_type() == "SKEIN_LINK_STATS":
                    out["stats"][m.get_srcSystem() - 1] = {f: getattr(m, f) for f in m.fieldnames[1:]}
            for sysid, ms in by_sys.items():
                gt = ms[-1]
                if gt.get_type() == "SKEIN_GROUND_TRUTH":
                    fr = frames[sysid - 1]
                    if not fr or fr[-1][0] != gt.time_usec:  # not a keep-alive repeat
                        fr.append((gt.time_usec, b"".join(bytes(m.get_payload()) for m in ms[-3:])))

        def drain(timeout: float) -> None:
            for s in select.select(socks, [], [], timeout)[0]:
                read(socks.index(s))

        def wait_frames(t_us: int) -> None:
            end = time.monotonic() + 5.0
            while not all(fr and fr[-1][0] == t_us for fr in frames):
                assert time.monotonic() < end, f"no frame {t_us} us"
                drain(0.5)

        try:
            send([(i, mavlink.MAVLink_command_long_message(i + 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)) for i in range(n)])
            wait_frames(0)
            for k in range(steps):
                t_us = 2000 * k
                if k:
                    wait_frames(t_us)
                cmds: list[tuple[int, Any]] = []
                for i in range(n):
                    if i % 3 == 1:
                        cmds.append((i, mavlink.MAVLink_set_attitude_target_message(
                            t_us // 1000, i + 1, 1, 0b111, [1.0, 0.02, -0.01, 0.1], 0, 0, 0, 0.7)))
                    else:
                        ttt = mavlink.MAVLink_thrust_torque_target_message
                        if k % 10 == 3:  # a stale one first, and (vehicle 1) one for a system not in the process
                            cmds.append((i, ttt(t_us + 1, i + 1, 1, W, [0] * 3)))
                            if i == 0:
                                cmds.append((i, ttt(t_us, 99, 1, W, [0] * 3)))
                        cmds.append((i, mavlink.MAVLink_thrust_torque_target_message(
                            t_us, i + 1, 1, (1.3 if k < steps // 2 else 0.9) * W, [0.01 * i, -0.002, 0.0])))
                send(cmds)
            wait_frames(2000 * steps)
            send([(i, mavlink.MAVLink_command_long_message(i + 1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                           mavlink.MAVLINK_MSG_ID_SKEIN_LINK_STATS, 0, 0, 0, 0, 0, 0))
                  for i in range(n)])
            out["stats"] = [{} for _ in range(n)]
            end = time.monotonic() + 5.0
            while not all(out["stats"]) and time.monotonic() < end:
                drain(0.5)
            out["address"] = addrs[0]
        finally:
            for s in socks:
                s.close()
    return out


@pytest.mark.parametrize("path", ["fleet", "per-vehicle"])
def test_one_station_socket_gets_one_datagram_per_period_and_routes_commands(
        path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    n, steps = 3, 60
    if path == "per-vehicle":  # pymavlink decoding (the fleet path: fastcodec)
        monkeypatch.setattr(server_mod, "_BATCH_MIN_BYTES", 10**9)
    else:
        monkeypatch.setattr(server_mod, "_BATCH_MIN_BYTES", 1)
    shared = _shared_session(n, steps, batched=True)
    alone = _shared_session(n, steps, batched=False)
    # Each vehicle's frames, bit for bit, and its counters: as if each had its own station socket.
    assert [len(f) for f in shared["frames"]] == [steps + 1] * n
    assert shared["frames"] == alone["frames"]
    assert shared["stats"] == alone["stats"] and all(shared["stats"])
    for i, s in enumerate(shared["stats"]):
        assert s["rx_frames"] >= steps + 1 and s["bad_frames"] == 0
        # The stale commands: refused, counted by their target; the foreign-target ones: by the receiver, as before.
        assert s["refused_commands"] == (steps // 10 if i % 3 != 1 else 0)
        assert s["wrong_target"] == (steps // 10 if i == 0 else 0)
    # One datagram per period, from vehicle 1's socket, all three frames in vehicle order.
    batches = [(src, msgs) for src, msgs in shared["carriers"] if len(msgs) == 3 * n]
    assert len(batches) >= steps
    for src, msgs in batches:
        assert src == shared["address"]
        assert [m[0] for m in msgs] == [1, 1, 1, 2, 2, 2, 3, 3, 3]
        assert [m[2] for m in msgs] == ["ATTITUDE", "LOCAL_POSITION_NED", "SKEIN_GROUND_TRUTH"] * n
    times = [[t for t, _ in f] for f in shared["frames"]]
    assert times == [[2000 * k for k in range(steps + 1)]] * n
    # Sequence numbers stay per vehicle: everything each vehicle sent, batched or not, counts up by one.
    for sysid in range(1, n + 1):
        seqs = [q for s, q in shared["seqs"] if s == sysid]
        assert len(seqs) > 3 * steps
        assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs)), sysid
    # Not batched: one datagram per vehicle per period, as before.
    assert all(len(msgs) == 3 for _, msgs in alone["carriers"])


def test_routing_skips_signed_vehicles() -> None:
    key = bytes(range(32))
    vehicles = (VehicleConfig(sysid=1, port=0), VehicleConfig(sysid=2, port=0),
                VehicleConfig(sysid=3, port=0, signing_key=key))
    srv = Server(PlantConfig(vehicles=vehicles, lockstep=True))
    try:
        eps = srv.endpoints
        assert eps[0].router is eps[1].router is not None and set(eps[0].router) == {1, 2}
        assert eps[2].router is None
        mav = mavlink.MAVLink(None, 255, 190)
        arm = [mavlink.MAVLink_command_long_message(t, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav) for t in (2, 3)]
        eps[0].datagram(("127.0.0.1", 9), b"".join(arm), 0.0)
        eps[0].finish_poll(0.0, True)
        assert eps[1].ap.armed and eps[1].link.peer == ("127.0.0.1", 9) and eps[1].stats.rx_frames == 1
        assert not eps[2].ap.armed and eps[2].link.peer is None and eps[2].stats.rx_frames == 0
        assert eps[0].stats.rx_frames == 1 and eps[0].stats.wrong_target == 1  # the signed one's: as today
    finally:
        srv.close()
