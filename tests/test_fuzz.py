"""Hostile input (issue 5): >= 100,000 random and mutated MAVLink frames thrown at a plant, which must
then still fly a normal command sequence correctly and must have counted what it was thrown.

What is thrown, per frame (seeded):
- every message the plant handles (HEARTBEAT, THRUST_TORQUE_TARGET, SET_ATTITUDE_TARGET, COMMAND_LONG
  of each supported command and of others, PARAM_SET, PARAM_REQUEST_READ, PARAM_REQUEST_LIST,
  MISSION_REQUEST_LIST), every field drawn from NaN, infinities, float32 extremes, denormals, signed
  zeros, integer limits, random bit patterns, known and garbage parameter names; addressed to the
  vehicle, to everyone (0), or to other systems (wrong target);
- the same messages with random payload bytes of random length (valid CRC), and MAVLink 1 frames;
- unknown message ids and known messages the plant does not handle (SETUP_SIGNING among them);
- corrupted frames: bad CRC, wrong length byte, truncated, 1-4 random bit flips, bad incompatibility
  flags, a signature flag without a signature, and plain garbage.
Valid frames go several to a datagram, corrupted ones one to a datagram (a resync budget per datagram
would otherwise hide the rest). The sender is paced on the plant's own datagram counter (in-process)
or on a probe's round trip (subprocess), so that the kernel drops nothing and every frame is parsed.
"""

from __future__ import annotations

import contextlib
import math
import random
import re
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from mavlink_dialect import mavlink
from sitl_plant.autopilot.params import PARAMS
from sitl_plant.config import PlantConfig, VehicleConfig
from sitl_plant.wire.server import Server, run_in_thread
from tests.plant_wire_helpers import Gcs, W, plant_subprocess, stop_process

FLT_MAX = float(np.finfo(np.float32).max)
FLT_MIN = float(np.finfo(np.float32).tiny)
FLOATS = [math.nan, -math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, -1.0, FLT_MAX, -FLT_MAX, FLT_MIN, -FLT_MIN,
          1e-45, -1e-45, 1e30, -1e30, 0.5, 2.0, 1e6, -1e6, 100.0, 1e-7]
SUPPORTED_COMMANDS = [mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_SKEIN_SIM_RESET,
                      mavlink.MAV_CMD_SKEIN_FAILSAFE_CLEAR, mavlink.MAV_CMD_REQUEST_MESSAGE,
                      mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES]
HANDLED = [mavlink.MAVLink_heartbeat_message, mavlink.MAVLink_thrust_torque_target_message,
           mavlink.MAVLink_set_attitude_target_message, mavlink.MAVLink_command_long_message,
           mavlink.MAVLink_param_set_message, mavlink.MAVLink_param_request_read_message,
           mavlink.MAVLink_param_request_list_message, mavlink.MAVLink_mission_request_list_message]
# Relative weights: list and mission requests make the plant answer with many messages; fewer of them.
HANDLED_WEIGHTS = [6, 30, 20, 20, 10, 8, 0.3, 2]
UNHANDLED = [mavlink.MAVLink_system_time_message, mavlink.MAVLink_request_data_stream_message,
             mavlink.MAVLink_setup_signing_message, mavlink.MAVLink_manual_control_message]
PARAM_NAMES = [d.name.encode() for d in PARAMS]
TTT = mavlink.MAVLink_thrust_torque_target_message


def _frame(msgid: int, crc_extra: int, payload: bytes, seq: int, sysid: int = 255, compid: int = 190,
           flags: int = 0, v1: bool = False) -> bytes:
    if v1:
        head = struct.pack("<BBBBBB", 0xFE, len(payload), seq, sysid, compid, msgid)
    else:
        head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), flags, 0, seq, sysid, compid, msgid & 0xFFFF,
                           msgid >> 16)
    crc = mavlink.x25crc(head[1:] + payload + bytes((crc_extra,))).crc
    return head + payload + struct.pack("<H", crc)


@dataclass
class Thrown:
    """What was thrown, and the lower bounds it implies for the plant's counters."""

    frames: int = 0
    datagrams: int = 0
    by_kind: Counter[str] = field(default_factory=Counter)
    valid: int = 0
    """Frames the plant must parse as valid (rx_frames)."""
    wrong_target: int = 0
    unknown: int = 0
    bad_wrench: int = 0
    """Valid THRUST_TORQUE_TARGETs for this vehicle with a NaN/inf or negative thrust (bad_values)."""
    corrupt: int = 0
    """Datagrams holding one corrupted frame or garbage."""


class Fuzzer:
    def __init__(self, seed: int, target: int = 1) -> None:
        self.rng = random.Random(seed)
        self.target = target
        self.seq = 0

    def _next_seq(self) -> int:
        self.seq = (self.seq + 1) & 0xFF
        return self.seq

    def float_(self) -> float:
        r = self.rng.random()
        if r < 0.6:
            return self.rng.choice(FLOATS)
        if r < 0.8:  # any float32 bit pattern: NaNs with payloads, denormals, huge
            return struct.unpack("<f", self.rng.randbytes(4))[0]
        return self.rng.uniform(-50.0, 50.0)

    def int_(self, ftype: str) -> int:
        bits = int(re.findall(r"\d+", ftype)[0])
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if ftype.startswith("int") else (0, (1 << bits) - 1)
        return self.rng.choice([lo, hi, 0, 1, hi - 1, self.rng.randint(lo, hi), self.rng.randint(lo, hi)])

    def name(self) -> bytes:
        r = self.rng.random()
        if r < 0.5:
            return self.rng.choice(PARAM_NAMES)
        if r < 0.7:
            return self.rng.choice(PARAM_NAMES)[: self.rng.randint(0, 8)] + self.rng.randbytes(self.rng.randint(0, 8))
        return self.rng.randbytes(self.rng.randint(0, 16))

    def values(self, cls: Any, wrong_target: bool) -> dict[str, Any]:
        """Field values by name (arrays as lists, char arrays as bytes)."""
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        out: dict[str, Any] = {}
        for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
            n = lengths[name]
            if ftype == "char":
                out[name] = self.name()[:n]
            elif ftype in ("float", "double"):
                out[name] = [self.float_() for _ in range(n)] if n else self.float_()
            else:
                out[name] = [self.int_(ftype) for _ in range(n)] if n else self.int_(ftype)
        if "target_system" in out:
            out["target_system"] = (self.rng.randint(2, 255) if self.target == 1 else 1) if wrong_target \
                else self.rng.choice([0, self.target, self.target])
        if cls is mavlink.MAVLink_command_long_message and self.rng.random() < 0.8:
            out["command"] = self.rng.choice(SUPPORTED_COMMANDS)
            out["param1"] = self.rng.choice([1.0, 0.0, -1.0, 7.0, 2.0**24, 0.5, *FLOATS, 0.0, 1.0,
                                             float(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
                                             float(mavlink.MAVLINK_MSG_ID_SKEIN_LINK_STATS)])
        return out

    def payload(self, cls: Any, vals: dict[str, Any]) -> bytes:
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        flat: list[Any] = []
        for name in cls.ordered_fieldnames:
            v = vals[name]
            if types[name] != "char" and lengths[name]:
                flat.extend(v)
            else:
                flat.append(v)
        body = cls.unpacker.pack(*flat)
        if self.rng.random() < 0.7:  # MAVLink 2 trims trailing zeros; the plant must zero-fill
            body = body.rstrip(b"\x00") or body[:1]
        return body

    def valid_frame(self, thrown: Thrown) -> bytes:
        rng = self.rng
        r = rng.random()
        if r < 0.62:  # a handled message, extreme values
            cls = rng.choices(HANDLED, HANDLED_WEIGHTS)[0]
            wrong = "target_system" in cls.fieldnames and rng.random() < 0.15
            vals = self.values(cls, wrong)
            kind = f"{cls.msgname}{' wrong target' if wrong else ''}"
            if wrong:
                thrown.wrong_target += 1
            elif cls is TTT and (not all(map(math.isfinite, [vals["thrust"], *vals["torque"]]))
                                 or struct.unpack("<f", struct.pack("<f", vals["thrust"]))[0] < 0):
                thrown.bad_wrench += 1
            payload = self.payload(cls, vals)
        elif r < 0.80:  # a handled message id, random payload bytes of random length (valid CRC)
            cls = rng.choices(HANDLED, HANDLED_WEIGHTS)[0]
            kind = f"{cls.msgname} random payload"
            payload = rng.randbytes(rng.randint(1, 255))
        elif r < 0.88:  # unknown ids and known messages the plant does not handle
            thrown.unknown += 1
            if rng.random() < 0.5:
                cls = rng.choice(UNHANDLED)
                kind = "unhandled"
                payload = self.payload(cls, self.values(cls, False))
            else:
                msgid = rng.randrange(1 << 24)
                while msgid in mavlink.mavlink_map:
                    msgid = rng.randrange(1 << 24)
                thrown.by_kind["unknown id"] += 1
                thrown.frames += 1
                thrown.valid += 1
                return _frame(msgid, rng.randrange(256), rng.randbytes(rng.randint(1, 255)), self._next_seq())
        else:  # MAVLink 1
            cls = rng.choice([c for c in HANDLED if c.id < 256])
            kind = "mavlink1"
            payload = self.payload(cls, self.values(cls, False)).ljust(cls.unpacker.size, b"\x00")
            thrown.by_kind[kind] += 1
            thrown.frames += 1
            thrown.valid += 1
            return _frame(cls.id, cls.crc_extra, payload, self._next_seq(), v1=True)
        thrown.by_kind[kind] += 1
        thrown.frames += 1
        thrown.valid += 1
        return _frame(cls.id, cls.crc_extra, payload, self._next_seq(), sysid=rng.randrange(256),
                      compid=rng.randrange(256))

    def corrupt_datagram(self, thrown: Thrown) -> bytes:
        rng = self.rng
        f = bytearray(self.valid_frame(Thrown()))
        while f[0] != 0xFD:  # the flag mutations need a MAVLink 2 frame
            f = bytearray(self.valid_frame(Thrown()))
        r = rng.random()
        if r < 0.2:
            kind = "bad crc"
            f[-1 - rng.randrange(2)] ^= rng.randint(1, 255)
        elif r < 0.35:
            kind = "wrong length"
            f[1] = (f[1] + rng.choice([-50, -3, -1, 1, 2, 7, 100])) % 256
        elif r < 0.5:
            kind = "truncated"
            f = f[: rng.randrange(1, len(f))]
        elif r < 0.75:
            kind = "bit flips"
            for _ in range(rng.randint(1, 4)):
                k = rng.randrange(len(f) * 8)
                f[k // 8] ^= 1 << (k % 8)
        elif r < 0.85:
            kind = "garbage"
            f = bytearray(rng.randbytes(rng.randint(1, 300)))
        elif r < 0.93:
            kind = "bad flags"
            f[2] = rng.randint(2, 255)
        else:
            kind = "signature flag, no signature"
            f[2] |= 1
        thrown.by_kind[kind] += 1
        thrown.frames += 1
        thrown.corrupt += 1
        thrown.datagrams += 1
        return bytes(f)

    def datagrams(self, n_frames: int, thrown: Thrown, corrupt_share: float = 0.4) -> Iterator[bytes]:
        while thrown.frames < n_frames:
            if self.rng.random() < corrupt_share / (corrupt_share + (1 - corrupt_share) / 6):
                yield self.corrupt_datagram(thrown)
            else:  # about six valid frames to a datagram
                thrown.datagrams += 1
                yield b"".join(self.valid_frame(thrown) for _ in range(self.rng.randint(1, 12)))


# --- checks after the storm --------------------------------------------------------------------------


def finite(msg: Any) -> bool:
    vals: list[float] = []
    for name in msg.get_fieldnames():
        v = getattr(msg, name)
        vals.extend(v if isinstance(v, list) else [v] if isinstance(v, float) else [])
    return all(map(math.isfinite, vals))


def restore_and_fly(g: Gcs, params: dict[str, float]) -> Any:
    """Reset, put every parameter back, then the normal sequence: arm, climb on thrust, telemetry
    sane and finite, land by disarming near the ground. Returns the last SKEIN_LINK_STATS."""
    assert g.command(mavlink.MAV_CMD_SKEIN_SIM_RESET, 0.0).result == mavlink.MAV_RESULT_ACCEPTED
    for name, value in params.items():
        assert g.param_set(name, value) == pytest.approx(value, rel=1e-6, abs=1e-9), name
    assert g.command(mavlink.MAV_CMD_SKEIN_SIM_RESET, 0.0).result == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(0.05)
    g.pump()
    lpn = g.wait("LOCAL_POSITION_NED")
    assert (lpn.x, lpn.y, lpn.z, lpn.vx, lpn.vy, lpn.vz) == (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert g.wait("HEARTBEAT").system_status == mavlink.MAV_STATE_STANDBY
    assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
    g.log.clear()
    g.fly_for(0.8, 1.4 * W)
    lpn = g.wait("LOCAL_POSITION_NED")
    assert lpn.z < -0.2 and lpn.vz < -0.5 and abs(lpn.x) < 1e-3 and abs(lpn.y) < 1e-3
    gt = g.wait("SKEIN_GROUND_TRUTH")
    assert gt.thrust_applied == pytest.approx(1.4 * W, rel=1e-5) and gt.on_ground == 0
    assert gt.accel_ned[2] == pytest.approx(-0.4 * 9.81, abs=0.05)
    att = g.wait("ATTITUDE")
    assert abs(att.roll) < 1e-6 and abs(att.pitch) < 1e-6
    assert all(finite(m) for _, m in g.log)
    assert {m.system_status for m in g.of("HEARTBEAT")} <= {mavlink.MAV_STATE_ACTIVE}
    g.fly_for(0.3, 0.9 * W)  # slow the climb, then stop the rotors by resetting (no crash landing)
    assert g.command(mavlink.MAV_CMD_SKEIN_SIM_RESET, 0.0).result == mavlink.MAV_RESULT_ACCEPTED
    return g.fresh_stats()


def check_counters(before: Any, after: Any, thrown: Thrown) -> None:
    d = {name: getattr(after, name) - getattr(before, name) for name in after.get_fieldnames()[1:]}
    assert d["rx_frames"] >= thrown.valid, (d, thrown)
    assert d["wrong_target"] >= thrown.wrong_target, (d, thrown)
    assert d["unknown_messages"] >= thrown.unknown, (d, thrown)
    assert d["bad_values"] >= thrown.bad_wrench, (d, thrown)
    # Nearly every corrupted frame is a bad frame; a few bit flips land in the message id and make a
    # valid-looking frame of an unknown id (whose CRC cannot be checked).
    assert 0.9 * thrown.corrupt <= d["bad_frames"] <= 2 * thrown.corrupt, (d, thrown)


def param_values(g: Gcs) -> dict[str, float]:
    values: dict[str, float] = {}
    g.send(mavlink.MAVLink_param_request_list_message(g.target, 1))
    end = time.monotonic() + 5.0
    while time.monotonic() < end and len(values) < len(PARAMS):
        for m in g.pump(0.02):
            if m.get_type() == "PARAM_VALUE":
                values[m.param_id] = m.param_value
    assert len(values) == len(PARAMS)
    return values


def throw(sock: socket.socket, addr: tuple[str, int], datagrams: Iterator[bytes],
          wait_for: Callable[[int], None], window: int = 256) -> tuple[int, float]:
    """Send everything, `window` datagrams at a time, each window after the plant has read the last
    (`wait_for(sent)`). Returns (datagrams, seconds)."""
    sent = 0
    t0 = time.monotonic()
    batch: list[bytes] = []
    for d in datagrams:
        batch.append(d)
        if len(batch) == window:
            for b in batch:
                sock.sendto(b, addr)
            sent += len(batch)
            batch.clear()
            wait_for(sent)
    for b in batch:
        sock.sendto(b, addr)
    sent += len(batch)
    wait_for(sent)
    return sent, time.monotonic() - t0


@contextlib.contextmanager
def plant_thread(cfg: PlantConfig) -> Iterator[tuple[Server, Any]]:
    srv = Server(cfg)
    th, stop = run_in_thread(srv)
    try:
        yield srv, th
    finally:
        stop.set()
        th.join(5.0)
        srv.close()
        assert not th.is_alive(), "server loop did not stop"


# --- the tests ---------------------------------------------------------------------------------------


def test_state_beyond_float32_neither_kills_the_telemetry_nor_flies_on() -> None:
    """Found by the fuzzer: absurd but in-range parameters made the state diverge; a value past
    float32's range made packing the frame raise, and the plant's loop died."""
    from sitl_plant.physics.dynamics import OMG, POS
    from sitl_plant.wire.telemetry import fleet_frames

    srv = Server(PlantConfig(vehicles=(VehicleConfig(sysid=1, port=0),)))
    try:
        ap = srv.autopilots[0]
        srv.plant.state[0, OMG] = 1e39  # finite in float64, not in float32
        frame = fleet_frames(srv.plant).payloads(0)
        att = mavlink.MAVLink_attitude_message.unpacker.unpack(frame[0][2])
        assert att[4] == pytest.approx(FLT_MAX)  # rollspeed: the largest float32, not an exception
        assert ap.arm(0.0) is None
        srv.plant.state[0, POS] = 2e12
        ap.after_step()
        assert ap.emergency and not ap.armed and np.abs(srv.plant.state[0]).max() < 1e12
        assert any("diverged" in text for _, text in ap.events)
    finally:
        srv.close()


@pytest.mark.slow
def test_fuzz_in_process_then_fly(capsys: pytest.CaptureFixture[str]) -> None:
    cfg = PlantConfig(vehicles=(VehicleConfig(sysid=1, port=0),))
    with plant_thread(cfg) as (srv, th):
        ep = srv.endpoints[0]
        addr = ep.address
        g = Gcs(addr, 1)
        fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fuzz.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # replies to the fuzzer: let them drop
        fuzz.bind(("127.0.0.1", 0))
        try:
            g.hello()
            params = param_values(g)
            before = g.fresh_stats()
            thrown = Thrown()
            datagrams = list(Fuzzer(seed=5).datagrams(110_000, thrown))  # generated first: the GIL is shared

            def caught_up(sent: int) -> None:
                target = before_datagrams + sent
                end = time.monotonic() + 10.0
                while ep.stats.rx_datagrams < target:
                    assert th.is_alive(), "the plant's loop died"
                    assert time.monotonic() < end, f"plant stuck at {ep.stats.rx_datagrams} of {target}"
                    time.sleep(0.0005)

            before_datagrams = ep.stats.rx_datagrams
            n, seconds = throw(fuzz, addr, iter(datagrams), caught_up)
            assert ep.stats.rx_datagrams - before_datagrams == n == thrown.datagrams  # none lost
            assert th.is_alive() and np.isfinite(srv.plant.state).all()
            assert ep.stats.internal_errors == 0
            with capsys.disabled():
                print(f"\nfuzz: {thrown.frames} frames in {n} datagrams, {seconds:.1f} s "
                      f"({thrown.frames / seconds:,.0f} frames/s, {n / seconds:,.0f} datagrams/s); "
                      f"kinds: {dict(thrown.by_kind.most_common())}")
            assert thrown.frames >= 100_000
            assert {"bad crc", "wrong length", "truncated", "bit flips", "garbage", "bad flags", "unknown id",
                    "mavlink1", "unhandled"} <= set(thrown.by_kind)
            for cls in HANDLED:
                assert thrown.by_kind[cls.msgname] > 0 and thrown.by_kind[f"{cls.msgname} random payload"] > 0
            assert thrown.by_kind["COMMAND_LONG wrong target"] > 0
            g.hello()  # the fuzzer was the last sender: take the link back
            after = restore_and_fly(g, params)
            check_counters(before, after, thrown)
            assert {p: srv.autopilots[0].get_param(p) for p in params} == pytest.approx(params)
        finally:
            g.close()
            fuzz.close()


@pytest.mark.slow
def test_fuzz_signed_plant_refuses_everything_unauthenticated() -> None:
    """With signing on, the same storm (unsigned, plus frames signed with a wrong key and mutated
    signed frames) changes nothing at all and is counted; the keyholder then flies."""
    from mavlink_dialect.signing import LinkSigning, generate_key

    key = generate_key()
    cfg = PlantConfig(vehicles=(VehicleConfig(sysid=1, port=0, signing_key=key),))
    with plant_thread(cfg) as (srv, th):
        ep = srv.endpoints[0]
        g = Gcs(ep.address, 1)
        LinkSigning(key).attach(g.mav)
        fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fuzz.bind(("127.0.0.1", 0))
        try:
            g.hello()
            params = param_values(g)
            before = g.fresh_stats()
            state0 = srv.plant.state.copy()
            thrown = Thrown()
            fz = Fuzzer(seed=11)
            wrong = mavlink.MAVLink(None, 255, 190)
            LinkSigning(generate_key()).attach(wrong)
            good = mavlink.MAVLink(None, 255, 190)
            LinkSigning(key, link_id=4).attach(good)
            arm = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0, 0, 0, 0,
                                                       0, 0, 0)
            datagrams = list(fz.datagrams(15_000, thrown))
            signed_bad = 0
            for k in range(5000):  # wrong key, and right-key frames with a bit flipped after the CRC
                if k % 2:
                    datagrams.append(bytes(arm.pack(wrong)))
                else:
                    f = bytearray(arm.pack(good))
                    bit = fz.rng.randrange(13 * 8)
                    f[-13 + bit // 8] ^= 1 << (bit % 8)
                    datagrams.append(bytes(f))
                signed_bad += 1
            fz.rng.shuffle(datagrams)
            start = ep.stats.rx_datagrams

            def caught_up(sent: int) -> None:
                end = time.monotonic() + 10.0
                while ep.stats.rx_datagrams < start + sent:
                    assert th.is_alive() and time.monotonic() < end
                    time.sleep(0.0005)
                g.pump()  # the station keeps reading (telemetry, the refusal reports)

            n, _ = throw(fuzz, ep.address, iter(datagrams), caught_up)
            assert ep.stats.rx_datagrams - start == n
            assert np.array_equal(srv.plant.state, state0) and not srv.autopilots[0].armed  # nothing happened
            assert {p: srv.autopilots[0].get_param(p) for p in params} == pytest.approx(params)
            st = g.fresh_stats()
            refused = sum(getattr(st, f) - getattr(before, f)
                          for f in ("unsigned_frames", "bad_signatures", "replayed_frames"))
            assert refused >= thrown.valid + signed_bad  # every valid frame refused, none reached a handler
            assert st.bad_signatures - before.bad_signatures >= signed_bad
            assert st.wrong_target == before.wrong_target and st.bad_values == before.bad_values
            assert st.unknown_messages == before.unknown_messages
            texts = [m.text for _, m in g.log if m.get_type() == "STATUSTEXT" and m.text.startswith("refused")]
            assert 1 <= len(texts) <= 4
            after = restore_and_fly(g, params)
            assert after.bad_signatures >= st.bad_signatures
        finally:
            g.close()
            fuzz.close()


@pytest.mark.slow
def test_fuzz_subprocess_then_fly(capsys: pytest.CaptureFixture[str]) -> None:
    with plant_subprocess(["--listen", "127.0.0.1:0"]) as (proc, addrs, _):
        addr = addrs[1]
        g = Gcs(addr, 1)
        probe = Gcs(addr, 1)
        fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fuzz.bind(("127.0.0.1", 0))
        try:
            g.hello()
            params = param_values(g)
            before = g.fresh_stats()
            thrown = Thrown()

            def caught_up(sent: int) -> None:
                # The plant reads its socket in order: when the probe is answered, all before it was read.
                probe.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", sent % len(PARAMS)))
                probe.wait("PARAM_VALUE", lambda m: m.param_index == sent % len(PARAMS), timeout=10.0)
                probe.log.clear()

            n, seconds = throw(fuzz, addr, Fuzzer(seed=9).datagrams(12_000, thrown), caught_up, window=128)
            with capsys.disabled():
                print(f"\nfuzz (sitl-plant process, paced by round trips): {thrown.frames} frames in {n} datagrams, "
                      f"{seconds:.1f} s ({thrown.frames / seconds:,.0f} frames/s)")
            assert proc.poll() is None
            g.hello()
            after = restore_and_fly(g, params)
            check_counters(before, after, thrown)
        finally:
            g.close()
            probe.close()
            fuzz.close()
        assert stop_process(proc) == 0
        assert proc.stderr is not None and "Traceback" not in proc.stderr.read()
