"""MAVLink 2 signing (issue 5): key files, the shared signing state, and the plant with signing on.

Signatures are checked here independently of `mavlink_dialect.signing` (hashlib over the frame) and
against stock pymavlink signing, both ways. Plants run in a thread of this process, except where the
console program itself is the subject. Every server and process is stopped, bounded in time.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import os
import re
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from mavlink_dialect import mavlink
from mavlink_dialect.signing import (
    MAVLINK_EPOCH_UNIX_S,
    NEW_STREAM_WINDOW,
    KeyFileError,
    LinkSigning,
    Verdict,
    generate_key,
    key_id,
    load_key,
    parse_key,
    parse_key_spec,
    timestamp_now,
    write_key_file,
)
from sitl_plant.config import PlantConfig, VehicleConfig
from tests.plant_wire_helpers import ROOT, Gcs, Msg, W, plant_command, running, stop_process

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


def signed_config(key: bytes, **kw: Any) -> PlantConfig:
    return PlantConfig(vehicles=(VehicleConfig(sysid=1, port=0, signing_key=key, **kw),))


def signed_gcs(addr: tuple[str, int], key: bytes, **kw: Any) -> tuple[Gcs, LinkSigning]:
    g = Gcs(addr, 1)
    sig = LinkSigning(key, **kw)
    sig.attach(g.mav)
    return g, sig


def native_gcs(addr: tuple[str, int], key: bytes, timestamp: int | None = None) -> Gcs:
    """A ground station signing with pymavlink's own code (no Skein helper)."""
    g = Gcs(addr, 1)
    g.mav.signing.secret_key = key
    g.mav.signing.sign_outgoing = True
    g.mav.signing.link_id = 3
    g.mav.signing.timestamp = timestamp_now() if timestamp is None else timestamp
    return g


def split_frames(data: bytes) -> list[bytes]:
    """The MAVLink 2 frames of a datagram the plant sent (it sends nothing else)."""
    out, i = [], 0
    while i < len(data):
        assert data[i] == 0xFD
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        out.append(data[i:i + n])
        i += n
    return out


def independently_signed(frame: bytes, key: bytes) -> bool:
    return bool(frame[2] & 1) and hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:]


def arm_msg(on: bool = True) -> Msg:
    return mavlink.MAVLink_command_long_message(1, 1, ARM, 0, 1.0 if on else 0.0, 0, 0, 0, 0, 0, 0)


def wrench_msg(thrust: float) -> Msg:
    return mavlink.MAVLink_thrust_torque_target_message(0, 1, 1, thrust, [0.0, 0.0, 0.0])


# --- key files ---------------------------------------------------------------------------------------


def test_key_file_formats(tmp_path: Path) -> None:
    key = generate_key()
    hexkey = key.hex()
    for i, text in enumerate([hexkey, hexkey + "\n", f"  {hexkey.upper()}\r\n", " ".join([hexkey[:32], hexkey[32:]])]):
        (tmp_path / f"k{i}").write_text(text)
        assert load_key(tmp_path / f"k{i}") == key
    bad = {
        "short": (hexkey[:-1], "found 63 characters"),
        "long": (hexkey + "0", "found 65 characters"),
        "nonhex": (hexkey[:-1] + "g", "other characters"),
        "empty": ("", "found 0 characters"),
        "zero": ("0" * 64, "all-zero"),
        "prefixed": ("0x" + hexkey[2:], "other characters"),
    }
    for name, (text, why) in bad.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(KeyFileError) as exc:
            load_key(tmp_path / name)
        msg = str(exc.value)
        assert why in msg and name in msg and "\n" not in msg
        assert hexkey[:16] not in msg.lower() and hexkey[-16:] not in msg.lower()
    (tmp_path / "binary").write_bytes(key * 2)
    with pytest.raises(KeyFileError, match="binary"):
        load_key(tmp_path / "binary")
    with pytest.raises(KeyFileError, match="cannot read"):
        load_key(tmp_path / "missing")
    with pytest.raises(KeyFileError, match="cannot read"):
        load_key(tmp_path)  # a directory
    with pytest.raises(KeyFileError, match="too large"):
        (tmp_path / "huge").write_text("a" * 10000)
        load_key(tmp_path / "huge")
    assert parse_key(hexkey, "x") == key
    # The ground station's per-vehicle form.
    assert parse_key_spec(f"2={tmp_path / 'k0'}") == (2, key)
    for spec, why in (("k0", "SYSID=PATH"), ("0=k0", "1..255"), ("x=k0", "SYSID=PATH"), ("3=", "SYSID=PATH"),
                      (f"3={tmp_path / 'short'}", "found 63")):
        with pytest.raises(KeyFileError, match=why) as exc:
            parse_key_spec(spec, "--signing-key-file")
        assert str(exc.value).startswith("--signing-key-file: ")


@pytest.mark.slow
def test_keygen_writes_0600_and_never_overwrites(tmp_path: Path) -> None:
    path = tmp_path / "vehicle1.key"
    cmd = [sys.executable, "-m", "mavlink_dialect.signing"]
    r = subprocess.run([*cmd, "keygen", str(path)], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    text = path.read_text()
    assert re.fullmatch(r"[0-9a-f]{64}\n", text)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = load_key(path)
    assert text.strip() not in r.stdout + r.stderr
    assert f"key id {key_id(key)}" in r.stdout
    r = subprocess.run([*cmd, "keygen", str(path)], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 2 and "refusing to overwrite" in r.stderr and len(r.stderr.splitlines()) == 1
    assert path.read_text() == text
    r = subprocess.run([*cmd, "check", str(path)], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 0 and key_id(key) in r.stdout and text.strip() not in r.stdout
    path.chmod(0o644)
    r = subprocess.run([*cmd, "check", str(path)], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 0 and "chmod 600" in r.stderr
    (tmp_path / "bad.key").write_text("abc\n")
    r = subprocess.run([*cmd, "check", str(tmp_path / "bad.key")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1 and "64 hex" in r.stderr
    # Distinct keys, and the key never in a repr.
    other = tmp_path / "other.key"
    write_key_file(other)
    assert load_key(other) != key
    assert key.hex() not in repr(LinkSigning(key)) and key.hex() not in repr(VehicleConfig(signing_key=key))


# --- the signing state -------------------------------------------------------------------------------


def test_timestamps_follow_the_spec() -> None:
    assert timestamp_now(MAVLINK_EPOCH_UNIX_S) == 0
    assert timestamp_now(MAVLINK_EPOCH_UNIX_S + 1.5) == 150_000  # 10 us ticks
    assert NEW_STREAM_WINDOW == 6_000_000  # one minute
    clock = [MAVLINK_EPOCH_UNIX_S + 1000.0]
    s = LinkSigning(generate_key(), clock=lambda: clock[0])
    a, b = s.next_timestamp(), s.next_timestamp()
    assert a - 100_000_000 in (0, 1) and b == a + 1  # strictly increasing, even within one tick
    clock[0] += 2.0
    assert s.next_timestamp() == 100_200_000  # and tied to the clock


def _packed(mav: Any, msg: Msg) -> bytes:
    b = msg.pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return bytes(b)


def test_verify_refuses_unsigned_wrong_key_replayed_and_old_streams() -> None:
    key = generate_key()
    rx = LinkSigning(key)
    tx_mav = mavlink.MAVLink(None, 255, 190)
    LinkSigning(key).attach(tx_mav)
    f1, f2 = _packed(tx_mav, arm_msg()), _packed(tx_mav, arm_msg())
    assert independently_signed(f1, key) and independently_signed(f2, key)
    assert rx.verify(f2) is Verdict.ACCEPTED
    assert rx.verify(f1) is Verdict.REPLAYED  # older than the stream's last
    assert rx.verify(f2) is Verdict.REPLAYED  # the same again
    assert rx.verify(_packed(mavlink.MAVLink(None, 255, 190), arm_msg())) is Verdict.UNSIGNED
    assert rx.verify(_packed(mavlink.MAVLink(None, 255, 190), arm_msg()).replace(b"\xfd", b"\xfe", 1)) \
        is Verdict.UNSIGNED
    wrong = mavlink.MAVLink(None, 255, 190)
    LinkSigning(generate_key()).attach(wrong)
    assert rx.verify(_packed(wrong, arm_msg())) is Verdict.BAD_SIGNATURE
    flipped = bytearray(_packed(tx_mav, arm_msg()))
    flipped[-1] ^= 1
    assert rx.verify(flipped) is Verdict.BAD_SIGNATURE
    # A new stream (link id 5) a little behind is fine; more than a minute behind is a replay.
    late = mavlink.MAVLink(None, 255, 190)
    LinkSigning(key, link_id=5, clock=lambda: time.time() - 30).attach(late)
    assert rx.verify(_packed(late, arm_msg())) is Verdict.ACCEPTED
    old = mavlink.MAVLink(None, 255, 191)
    LinkSigning(key, link_id=5, clock=lambda: time.time() - 90).attach(old)
    assert rx.verify(_packed(old, arm_msg())) is Verdict.REPLAYED
    c = rx.counters
    assert (c.accepted, c.unsigned, c.bad_signature, c.replayed) == (2, 2, 2, 3)
    # Streams are per (link id, system, component): another component's older stamps are its own.
    assert set(rx.streams) == {(0, 255, 190), (5, 255, 190)}


def test_forged_frame_cannot_lock_out_the_real_sender() -> None:
    """pymavlink's check_signature stores the timestamp before checking the signature: one forged frame
    with a huge timestamp would make every later real frame look old. verify() checks first."""
    key = generate_key()
    rx = LinkSigning(key)
    forger = mavlink.MAVLink(None, 255, 190)
    forger.signing.secret_key, forger.signing.sign_outgoing = generate_key(), True
    forger.signing.timestamp = 2**48 - 2
    assert rx.verify(_packed(forger, arm_msg())) is Verdict.BAD_SIGNATURE
    assert rx.streams == {}
    real = mavlink.MAVLink(None, 255, 190)
    LinkSigning(key).attach(real)
    assert rx.verify(_packed(real, arm_msg())) is Verdict.ACCEPTED


def test_interoperates_with_stock_pymavlink_signing() -> None:
    key = generate_key()
    # Stock pymavlink signs, the helper verifies (through attach, as a station would use it).
    native = mavlink.MAVLink(None, 255, 190)
    native.signing.secret_key, native.signing.sign_outgoing = key, True
    native.signing.timestamp, native.signing.link_id = timestamp_now(), 2
    rx = mavlink.MAVLink(None, 1, 1)
    rx.robust_parsing = True
    sig = LinkSigning(key)
    sig.attach(rx)
    wire = b"".join(_packed(native, wrench_msg(float(k))) for k in range(5))
    msgs = rx.parse_buffer(wire) or []
    assert [m.get_type() for m in msgs] == ["THRUST_TORQUE_TARGET"] * 5
    assert all(m.get_signed() for m in msgs) and sig.counters.accepted == 5
    assert [m.get_type() for m in rx.parse_buffer(wire) or []] == ["BAD_DATA"] * 5  # replayed
    unsigned = _packed(mavlink.MAVLink(None, 255, 190), wrench_msg(1.0))
    assert [m.get_type() for m in rx.parse_buffer(unsigned) or []] == ["BAD_DATA"]
    assert (sig.counters.replayed, sig.counters.unsigned) == (5, 1)
    # ... unless the station lets that id through unsigned; a bad signature is never let through.
    rx2 = mavlink.MAVLink(None, 1, 1)
    rx2.robust_parsing = True
    sig2 = LinkSigning(key)
    sig2.attach(rx2, accept_unsigned=lambda msgid: msgid == mavlink.MAVLINK_MSG_ID_THRUST_TORQUE_TARGET)
    assert [m.get_type() for m in rx2.parse_buffer(unsigned) or []] == ["THRUST_TORQUE_TARGET"]
    forged = mavlink.MAVLink(None, 255, 190)
    LinkSigning(generate_key()).attach(forged)
    assert [m.get_type() for m in rx2.parse_buffer(_packed(forged, wrench_msg(1.0))) or []] == ["BAD_DATA"]
    assert (sig2.counters.unsigned, sig2.counters.bad_signature) == (1, 1)
    # The helper signs, stock pymavlink verifies.
    tx = mavlink.MAVLink(None, 255, 190)
    LinkSigning(key).attach(tx)
    stock = mavlink.MAVLink(None, 1, 1)
    stock.signing.secret_key = key
    got = stock.parse_buffer(b"".join(_packed(tx, wrench_msg(2.0)) for _ in range(3))) or []
    assert [m.get_signed() for m in got] == [True] * 3 and stock.signing.goodsig_count == 3


# --- the plant with signing on -----------------------------------------------------------------------


@pytest.mark.slow
def test_signed_telemetry_and_signed_commands_fly() -> None:
    key = generate_key()
    with running(signed_config(key)) as srv:
        addr = srv.endpoints[0].address
        g, sig = signed_gcs(addr, key)
        try:
            g.hello()
            assert g.wait("HEARTBEAT").get_signed()
            # Every frame of every datagram is signed with the key, with a timestamp near the wall clock.
            raw: list[bytes] = []
            end = time.monotonic() + 1.2
            while time.monotonic() < end:
                with contextlib.suppress(TimeoutError, BlockingIOError):
                    raw.append(g.sock.recv(65535))
            frames = [f for d in raw for f in split_frames(d)]
            kinds = {f[7] | f[8] << 8 | f[9] << 16 for f in frames}
            assert {mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                    mavlink.MAVLINK_MSG_ID_SKEIN_GROUND_TRUTH, mavlink.MAVLINK_MSG_ID_SKEIN_LINK_STATS,
                    mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_VFR_HUD} <= kinds
            assert len(frames) > 400 and all(independently_signed(f, key) for f in frames)
            stamps = [int.from_bytes(f[-12:-6], "little") for f in frames]
            assert all(b > a for a, b in itertools.pairwise(stamps))  # strictly increasing
            assert abs(stamps[-1] - timestamp_now()) < 5 * 100_000
            # Correct signed commands are accepted: arm, climb on thrust.
            assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
            g.fly_for(0.8, 1.4 * W)
            lpn = g.wait("LOCAL_POSITION_NED")
            assert lpn.z < -0.2 and lpn.vz < -0.5 and lpn.get_signed()
            assert g.command(mavlink.MAV_CMD_SKEIN_SIM_RESET, -1.0).result == mavlink.MAV_RESULT_ACCEPTED
            st = g.fresh_stats()
            assert (st.unsigned_frames, st.bad_signatures, st.replayed_frames) == (0, 0, 0)
            assert st.rx_frames > 50 and st.refused_commands == 0
            assert sig.counters.bad_signature == sig.counters.replayed == 0 and sig.counters.unsigned == 0
            # A station signing with stock pymavlink (its own link id) flies the vehicle too.
            n = native_gcs(addr, key)
            try:
                n.hello()
                assert n.arm() == mavlink.MAV_RESULT_ACCEPTED
                assert n.wait("HEARTBEAT").get_signed() and n.mav.signing.goodsig_count > 0
                assert n.arm(False) == mavlink.MAV_RESULT_ACCEPTED
            finally:
                n.close()
        finally:
            g.close()


@pytest.mark.slow
def test_unsigned_wrong_key_and_replayed_commands_are_refused_counted_reported() -> None:
    key = generate_key()
    with running(signed_config(key, command_timeout_s=30.0)) as srv:
        addr = srv.endpoints[0].address
        g, _ = signed_gcs(addr, key)
        u = Gcs(addr, 1)  # no key
        w, _ = signed_gcs(addr, generate_key())  # another key
        old, _ = signed_gcs(addr, key, link_id=9, clock=lambda: time.time() - 120)  # a stale new stream
        forger = native_gcs(addr, generate_key(), timestamp=2**48 - 100)
        try:
            g.hello()
            g.wait("HEARTBEAT")
            captured = g.pack(arm_msg())  # a real signed arm, recorded off the air
            g.send_raw(captured)
            assert g.wait("COMMAND_ACK").result == mavlink.MAV_RESULT_ACCEPTED
            assert g.arm(False) == mavlink.MAV_RESULT_ACCEPTED
            g.log.clear()
            sent = {"unsigned": 0, "bad": 0, "replay": 0}
            t0 = time.monotonic()
            k = 0
            while time.monotonic() - t0 < 2.6:
                u.send(arm_msg() if k % 2 else wrench_msg(1.5 * W))
                w.send(arm_msg() if k % 2 else wrench_msg(1.5 * W))
                (g if k % 2 else u).send_raw(captured)  # replayed, from the station's address or another
                sent["unsigned"] += 1
                sent["bad"] += 1
                sent["replay"] += 1
                if k == 10:
                    forger.send(arm_msg())  # wrong key, huge timestamp, the real station's stream id
                    old.send(arm_msg())
                    sent["bad"] += 1
                    sent["replay"] += 1
                k += 1
                g.pump(0.005)
            g.pump(1.2)  # the last summary
            # Nothing they sent took effect, and none of them was answered.
            assert not srv.autopilots[0].armed
            assert {m.system_status for m in g.of("HEARTBEAT")} == {mavlink.MAV_STATE_STANDBY}
            for other in (u, w, old, forger):
                assert other.pump(0.05) == [] and other.log == []
            st = g.fresh_stats()
            assert st.unsigned_frames == sent["unsigned"]
            assert st.bad_signatures == sent["bad"]
            assert st.replayed_frames == sent["replay"]
            assert st.refused_commands == 0  # refused frames never reach the command checks
            # STATUSTEXT says so, at most once a second, by reason.
            texts = [(t, m.text) for t, m in g.log if m.get_type() == "STATUSTEXT" and "refused" in m.text]
            assert 2 <= len(texts) <= 5, texts
            gaps = [b[0] - a[0] for a, b in itertools.pairwise(texts)]
            assert min(gaps) > 0.9, texts
            summary = texts[-1][1] if len(texts) == 2 else texts[1][1]
            assert re.search(r"\d+ unsigned", summary) and re.search(r"\d+ bad sig", summary)
            assert re.search(r"\d+ replayed", summary)
            reported = sum(int(n) for _, text in texts for n in re.findall(r"(\d+) (?:unsigned|bad|replayed)", text))
            assert reported <= sum(sent.values())
            # The real station is still in charge, with its very next signed commands.
            assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
            g.fly_for(0.8, 1.4 * W)
            assert g.wait("LOCAL_POSITION_NED").z < -0.2
        finally:
            for s in (g, u, w, old, forger):
                s.close()


def test_lockstep_advances_only_on_signed_commands() -> None:
    key = generate_key()
    cfg = PlantConfig(vehicles=(VehicleConfig(sysid=1, port=0, signing_key=key),), lockstep=True)
    with running(cfg) as srv:
        addr = srv.endpoints[0].address
        g, _ = signed_gcs(addr, key)
        u = Gcs(addr, 1)
        try:
            assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
            for k in range(20):
                gt = g.wait("SKEIN_GROUND_TRUTH", lambda m, k=k: m.time_usec == 2000 * k)
                assert gt.get_signed()
                g.wrench(1.3 * W, t_us=gt.time_usec)
            # An unsigned command stamped with the pending frame's time does not complete the handshake.
            gt = g.wait("SKEIN_GROUND_TRUTH", lambda m: m.time_usec == 40_000)
            u.wrench(1.3 * W, t_us=40_000)
            g.log.clear()
            g.pump(0.5)
            assert {m.time_usec for m in g.of("SKEIN_GROUND_TRUTH")} == {40_000}  # keep-alive repeats only
            assert srv.periods == 20
            g.wrench(1.3 * W, t_us=40_000)
            g.wait("SKEIN_GROUND_TRUTH", lambda m: m.time_usec == 42_000)
            assert g.fresh_stats().unsigned_frames == 1
        finally:
            g.close()
            u.close()


# --- the console program -----------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize(("content", "why"), [
    (None, "cannot read"),
    ("abc123\n", "found 6 characters"),
    ("zz" * 32 + "\n", "other characters"),
    ("0" * 64, "all-zero"),
])
def test_bad_key_file_exits_2_with_one_line(content: str | None, why: str, tmp_path: Path) -> None:
    path = tmp_path / "vehicle.key"
    if content is not None:
        path.write_text(content)
    r = subprocess.run([*plant_command(), "--listen", "127.0.0.1:0", "--signing-key-file", str(path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "--signing-key-file" in lines[0] and str(path) in lines[0] and why in lines[0]
    assert "Traceback" not in r.stderr and r.stdout == ""
    if content:
        assert content.strip() not in r.stderr
    # The same from a TOML vehicle, named by its key (relative to the file).
    toml = tmp_path / "plant.toml"
    toml.write_text('[[vehicle]]\nport = 0\nsigning_key_file = "vehicle.key"\n')
    r = subprocess.run([*plant_command(), "--config", str(toml)], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "vehicle[0].signing_key_file" in r.stderr and why in r.stderr


@pytest.mark.slow
def test_signed_plant_process_never_shows_its_key(tmp_path: Path) -> None:
    key_path = tmp_path / "k1.key"
    write_key_file(key_path)
    key = load_key(key_path)
    (tmp_path / "k2.key").write_text(generate_key().hex())
    (tmp_path / "k2.key").chmod(0o644)
    toml = tmp_path / "plant.toml"
    toml.write_text('[[vehicle]]\nsysid = 2\nport = 0\nsigning_key_file = "k2.key"\n')
    args = ["--config", str(toml), "--listen", "127.0.0.1:0", "--signing-key-file", str(key_path)]
    proc = subprocess.Popen([*plant_command(), *args],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line, proc.stderr.read() if proc.stderr else ""
            lines.append(line)
            if line.startswith("sitl-plant: running"):
                break
        addrs = {int(m.group(1)): (m.group(2), int(m.group(3)))
                 for m in (re.search(r"sysid (\d+) on udp ([\d.]+):(\d+)", x) for x in lines) if m}
        assert f"signed (key id {key_id(key)})" in "".join(lines)
        assert f"signed (key id {key_id(load_key(tmp_path / 'k2.key'))})" in "".join(lines)
        g, _ = signed_gcs(addrs[1], key)
        u = Gcs(addrs[1], 1)
        try:
            g.hello()
            assert g.wait("HEARTBEAT", timeout=5.0).get_signed()
            u.hello()
            u.send(arm_msg())
            assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
            g.wait_text(lambda t: "refused" in t)
            assert u.pump(0.1) == []
        finally:
            g.close()
            u.close()
        assert stop_process(proc) == 0
        out, err = proc.stdout.read(), proc.stderr.read() if proc.stderr else ""
    finally:
        stop_process(proc, signal.SIGKILL)
    everything = ("".join(lines) + out + err).lower()
    for k in (key, load_key(tmp_path / "k2.key")):
        assert k.hex() not in everything and k.hex()[:12] not in everything
    assert "k2.key: key file is accessible by other users" in err  # a warning, not an error


def test_config_never_shows_the_key(tmp_path: Path) -> None:
    key = generate_key()
    (tmp_path / "k.key").write_text(key.hex())
    from sitl_plant.cli import _parser, build_config

    cfg = build_config(_parser().parse_args(["--listen", "127.0.0.1:0", "--signing-key-file",
                                             str(tmp_path / "k.key"), "--vehicle", "sysid=2,port=0"]))
    assert [v.signing_key for v in cfg.vehicles] == [key, key]
    assert key.hex() not in repr(cfg) and repr(key) not in repr(cfg)
    assert os.fspath(tmp_path / "k.key") in repr(cfg)  # the file name is fine
    plain = build_config(_parser().parse_args(["--listen", "127.0.0.1:0"]))
    assert plain.vehicles[0].signing_key is None  # off by default
