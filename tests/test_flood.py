"""Floods and packet loss (issue 5).

- A flood at ten times the normal command rate (500 Hz -> 5 kHz) against a real `sitl-plant` in real
  time: the plant stays in real time (sim/wall within 2 %, every telemetry frame sent, no stall) and
  keeps answering its ground station (heartbeats at 1 Hz, parameter reads within a bound), and it
  applied the commands. Once from the station itself, once (signing on) from a stranger whose
  unsigned flood must neither slow the plant nor take the link from the keyholder.
- The loss option (`--loss-rate`, `--loss-seed`): drops about P of the datagrams each way,
  reproducibly; lockstep gets through it by its keep-alive and stays bit-identical.
"""

from __future__ import annotations

import gc
import itertools
import math
import socket
import statistics
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pytest

from mavlink_dialect import mavlink
from mavlink_dialect.signing import LinkSigning, write_key_file
from sitl_plant.cli import _parser, build_config
from sitl_plant.config import PlantConfig, VehicleConfig
from sitl_plant.wire.reports import LossInjector
from tests.plant_wire_helpers import ROOT, Gcs, P, W, payload, plant_command, plant_subprocess, running

NORMAL_HZ = 500.0
FLOOD_HZ = 10 * NORMAL_HZ
FLOOD_S = 5.0
PARAM_PERIOD_S = 0.1
PARAM_BOUND_S = 0.1
"""A parameter read must be answered within this, during the flood (the median is far lower)."""


@dataclass
class Observed:
    frames: list[tuple[float, int]] = field(default_factory=list)
    """(wall time received, SKEIN_GROUND_TRUTH.time_usec)."""
    heartbeats: list[float] = field(default_factory=list)
    param_latency: list[float] = field(default_factory=list)
    texts: list[tuple[float, str]] = field(default_factory=list)
    last_lpn: Any = None
    stats: list[Any] = field(default_factory=list)


def _fly_and_flood(station: Gcs, flooder: socket.socket, flood: list[bytes], station_cmd: Callable[[], None] | None,
                   addr: tuple[str, int]) -> tuple[Observed, int]:
    """For FLOOD_S: `flood` datagrams from `flooder` at FLOOD_HZ, the station's own commands at NORMAL_HZ
    (if given), a PARAM_REQUEST_READ every PARAM_PERIOD_S; everything the station receives recorded.
    The test process's garbage collector is held meanwhile (not run first: frames queued during a
    collection would all read as received at its end): late in a test session a full collection of
    its own heap can pause this loop for a tenth of a second, which would read as a plant stall."""
    gc.disable()
    try:
        return _flood_loop(station, flooder, flood, station_cmd, addr)
    finally:
        gc.enable()


def _flood_loop(station: Gcs, flooder: socket.socket, flood: list[bytes], station_cmd: Callable[[], None] | None,
                addr: tuple[str, int]) -> tuple[Observed, int]:
    obs = Observed()
    pending: dict[int, float] = {}
    sent = k_station = 0
    station.sock.setblocking(False)
    t0 = time.monotonic()
    next_param = t0
    index = 0
    while True:
        now = time.monotonic()
        if now - t0 >= FLOOD_S:
            break
        due = int((now - t0) * FLOOD_HZ)
        while sent < due:
            try:
                flooder.sendto(flood[sent % len(flood)], addr)
            except BlockingIOError:  # our own send buffer is full: the rest goes next turn
                break
            sent += 1
        if station_cmd is not None:
            while k_station < int((now - t0) * NORMAL_HZ):
                station_cmd()
                k_station += 1
        if now >= next_param:
            index = (index + 1) % 20
            station.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", index))
            pending[index] = now
            next_param += PARAM_PERIOD_S
        while True:
            try:
                data = station.sock.recv(65535)
            except BlockingIOError:
                break
            t = time.monotonic()
            for m in station.mav.parse_buffer(data) or []:
                kind = m.get_type()
                if kind == "SKEIN_GROUND_TRUTH":
                    obs.frames.append((t, m.time_usec))
                elif kind == "HEARTBEAT":
                    obs.heartbeats.append(t)
                elif kind == "PARAM_VALUE" and m.param_index in pending:
                    obs.param_latency.append(t - pending.pop(m.param_index))
                elif kind == "STATUSTEXT":
                    obs.texts.append((t, m.text))
                elif kind == "LOCAL_POSITION_NED":
                    obs.last_lpn = m
                elif kind == "SKEIN_LINK_STATS":
                    obs.stats.append(m)
        time.sleep(0.0002)
    station.sock.setblocking(True)
    assert not pending, f"parameter reads never answered: {sorted(pending)}"
    return obs, sent


def _sim_over_wall(frames: list[tuple[float, int]]) -> float:
    """The plant's sim-time rate against this process's clock, from the least-delayed frame of the
    flood's first second and of its last. A frame can only arrive late, never early, so the least
    delayed is the best reading of the plant's clock; the first and last frames alone read this
    process's own pauses (a frame queued while the test slept, read at once with later ones) as the
    plant's rate."""
    s_first, s_last = frames[0][1], frames[-1][1]
    head = [f for f in frames if f[1] - s_first <= 1_000_000]
    tail = [f for f in frames if s_last - f[1] <= 1_000_000]
    (w0, s0), (w1, s1) = (min(part, key=lambda f: f[0] - f[1] / 1e6) for part in (head, tail))
    return (s1 - s0) / 1e6 / (w1 - w0)


def _check_real_time(obs: Observed) -> None:
    ratio = _sim_over_wall(obs.frames)
    assert abs(ratio - 1.0) < 0.02, ratio
    s0, s1 = obs.frames[0][1], obs.frames[-1][1]
    # Frames keep coming: no stall, and few skipped. (A control period stepped late, in a catch-up batch,
    # sends only its newest frame; on this loaded 2-core VM that is ~5 % of frames even without a flood.)
    distinct = len({t for _, t in obs.frames})
    assert distinct >= 0.8 * (s1 - s0) / 2000, (distinct, (s1 - s0) / 2000)
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(obs.frames)]
    assert max(gaps) < 0.1, max(gaps)  # no stall; a loaded VM alone can delay one frame by ~50 ms
    hb = obs.heartbeats
    assert len(hb) >= FLOOD_S - 1 and all(0.7 < b - a < 1.3 for a, b in itertools.pairwise(hb)), hb
    lat = obs.param_latency
    assert len(lat) >= FLOOD_S / PARAM_PERIOD_S - 2
    assert max(lat) < PARAM_BOUND_S and statistics.median(lat) < 0.02, (max(lat), statistics.median(lat))


def test_rate_reading_sees_a_slow_plant_through_a_late_start() -> None:
    # 5 s of frames at 500 Hz, each delayed 0.1 to 1 ms; the first 0.15 s queued and read at once.
    def frames(rate: float) -> list[tuple[float, int]]:
        out = []
        for k in range(2500):
            wall = k * 0.002 / rate + 0.0001 + 0.0009 * ((k * 7919) % 97) / 97
            out.append((max(wall, 0.15), k * 2000))
        return out

    assert _sim_over_wall(frames(1.0)) == pytest.approx(1.0, abs=0.002)
    assert _sim_over_wall(frames(0.97)) == pytest.approx(0.97, abs=0.002)


@pytest.mark.slow
@pytest.mark.alone
def test_flood_from_the_station_at_ten_times_the_command_rate() -> None:
    with plant_subprocess(["--listen", "127.0.0.1:0", "--command-timeout", "5"]) as (proc, addrs, _):
        g = Gcs(addrs[1], 1)
        try:
            g.hello()
            g.wait("HEARTBEAT", timeout=5.0)
            assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
            before = g.fresh_stats()
            cmds = [g.pack(mavlink.MAVLink_thrust_torque_target_message(0, 1, 1, 1.01 * W, [0.0, 0.0, 0.0]))
                    for _ in range(16)]
            obs, sent = _fly_and_flood(g, g.sock, cmds, None, addrs[1])
            assert sent >= 0.98 * FLOOD_HZ * FLOOD_S  # the flood really was 5 kHz
            _check_real_time(obs)
            after = g.fresh_stats()
            # It applied them: every command parsed and taken, and it climbed as 1.01 W climbs.
            assert after.rx_frames - before.rx_frames >= sent
            assert after.refused_commands == before.refused_commands and after.bad_frames == before.bad_frames
            climbed = -obs.last_lpn.z
            expect = 0.5 * 0.01 * P.gravity_mps2 * FLOOD_S**2
            assert climbed == pytest.approx(expect, rel=0.25), (climbed, expect)
            assert proc.poll() is None
        finally:
            g.close()


@pytest.mark.slow
@pytest.mark.alone
def test_unsigned_flood_from_a_stranger_changes_nothing(tmp_path: Path) -> None:
    key_file = tmp_path / "v1.key"
    write_key_file(key_file)
    args = ["--listen", "127.0.0.1:0", "--command-timeout", "5", "--signing-key-file", str(key_file)]
    with plant_subprocess(args) as (proc, addrs, _):
        from mavlink_dialect.signing import load_key

        g = Gcs(addrs[1], 1)
        LinkSigning(load_key(key_file)).attach(g.mav)
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.1", 0))
        stranger.settimeout(0.05)
        try:
            g.hello()
            g.wait("HEARTBEAT", timeout=5.0)
            assert g.arm() == mavlink.MAV_RESULT_ACCEPTED
            before = g.fresh_stats()
            loud = Gcs(addrs[1], 1)  # only to pack: unsigned arm and full-thrust commands
            flood = [loud.pack(mavlink.MAVLink_thrust_torque_target_message(0, 1, 1, 3 * W, [0.5, 0.0, 0.0])),
                     loud.pack(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                                    0.0, 0, 0, 0, 0, 0, 0))]
            loud.close()

            def hover() -> None:
                g.wrench(1.01 * W)

            obs, sent = _fly_and_flood(g, stranger, flood, hover, addrs[1])
            _check_real_time(obs)
            after = g.fresh_stats()
            assert after.unsigned_frames - before.unsigned_frames >= 0.99 * sent
            assert after.bad_values == before.bad_values and after.refused_commands == before.refused_commands
            climbed = -obs.last_lpn.z  # the keyholder's 1.01 W, not the stranger's 3 W or its disarm
            assert climbed == pytest.approx(0.5 * 0.01 * P.gravity_mps2 * FLOOD_S**2, rel=0.25)
            refusals = [t for t, text in obs.texts if text.startswith("refused")]
            assert 1 <= len(refusals) <= FLOOD_S + 2
            with pytest.raises(TimeoutError):  # never answered, never sent telemetry
                stranger.recv(65535)
            assert proc.poll() is None
        finally:
            g.close()
            stranger.close()


# --- loss injection ----------------------------------------------------------------------------------


def test_loss_injector_is_seeded_per_vehicle_and_direction() -> None:
    a, b, c = LossInjector(0.1, 7, 1), LossInjector(0.1, 7, 1), LossInjector(0.1, 8, 1)
    seq_a = [(a.drop_rx(), a.drop_tx()) for _ in range(2000)]
    assert seq_a == [(b.drop_rx(), b.drop_tx()) for _ in range(2000)]
    assert seq_a != [(c.drop_rx(), c.drop_tx()) for _ in range(2000)]
    assert [r for r, _ in seq_a] != [t for _, t in seq_a]  # the directions are independent
    share = sum(r + t for r, t in seq_a) / 4000
    assert share == pytest.approx(0.1, abs=0.02)


@pytest.mark.slow
def test_loss_option_drops_about_p_each_way() -> None:
    rate = 0.2
    cfg = replace(PlantConfig(vehicles=(VehicleConfig(sysid=1, port=0),)), loss_rate=rate, loss_seed=3)
    with running(cfg) as srv:
        g = Gcs(srv.endpoints[0].address, 1)
        try:
            for _ in range(20):  # the first ones may be dropped
                g.hello()
                if g.pump(0.05):
                    break
            stats = srv.endpoints[0].stats
            rx0, inj0 = stats.rx_frames, stats.injected_losses
            n = 3000
            for k in range(n):
                g.hello()
                if k % 100 == 0:
                    g.pump()
            time.sleep(0.2)
            got = stats.rx_frames - rx0
            sigma = math.sqrt(n * rate * (1 - rate))
            assert abs(got - n * (1 - rate)) < 4 * sigma, got
            g.pump()
            g.datagrams.clear()
            deadline = time.monotonic() + 5.0
            while len(g.datagrams) < 300 and time.monotonic() < deadline:  # about 1 s: 80 % of 500 Hz
                g.pump(0.1)
            # What arrives of what the plant sent, by the sequence numbers of its messages: a datagram it
            # dropped took its numbers with it, while periods a loaded machine skips (_check_real_time)
            # were never sent, so the share is 80 % however loaded the machine (5 sigma at 300 datagrams).
            seqs = [m.get_seq() for d in g.datagrams for m in d]
            share = len(seqs) / (1 + sum((b - a) % 256 for a, b in itertools.pairwise(seqs)))
            assert len(g.datagrams) >= 300 and 0.68 < share < 0.92, (share, len(g.datagrams))
            assert stats.injected_losses - inj0 > n * rate * 0.8
            st = g.fresh_stats(timeout=5.0)
            assert st.injected_losses > 0
        finally:
            g.close()


def _reliable(g: Gcs, msg: Any, reply: Callable[[Any], bool], tries: int = 40) -> Any:
    for _ in range(tries):
        g.send(msg)
        for m in g.pump(0.15):
            if reply(m):
                return m
    raise AssertionError(f"no answer to {msg.get_type()}")


def _lockstep_frames(loss_rate: float, steps: int) -> list[tuple[bytes, ...]]:
    cfg = replace(PlantConfig(vehicles=(VehicleConfig(sysid=1, port=0),), lockstep=True), loss_rate=loss_rate,
                  loss_seed=1)
    out: list[tuple[bytes, ...]] = []
    with running(cfg) as srv:
        g = Gcs(srv.endpoints[0].address, 1)
        try:
            arm = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0, 0, 0, 0, 0,
                                                       0, 0)
            _reliable(g, arm, lambda m: m.get_type() == "COMMAND_ACK" and m.result == mavlink.MAV_RESULT_ACCEPTED)
            t_next, last_cmd = 0, None
            end = time.monotonic() + 30
            while len(out) < steps:
                assert time.monotonic() < end, f"lockstep stuck at {t_next} us"
                for m in g.pump(0.05):
                    if m.get_type() != "SKEIN_GROUND_TRUTH":
                        continue
                    if m.time_usec == t_next:  # a new frame: the datagram holds all three messages
                        d = next(d for d in reversed(g.datagrams) if d and d[-1] is m)
                        out.append(tuple(payload(x) for x in d))
                        last_cmd = mavlink.MAVLink_thrust_torque_target_message(
                            t_next, 1, 1, 1.3 * W, [0.001, -0.002, 0.0])
                        g.send(last_cmd)
                        t_next += 2000
                    elif m.time_usec == t_next - 2000 and last_cmd is not None:
                        g.send(last_cmd)  # a keep-alive repeat: our command was lost
        finally:
            g.close()
    return out


@pytest.mark.slow
def test_lockstep_gets_through_loss_bit_identical() -> None:
    clean = _lockstep_frames(0.0, 40)
    lossy = _lockstep_frames(0.1, 40)
    assert lossy == clean


@pytest.mark.slow
def test_loss_options_on_the_command_line(tmp_path: Path) -> None:
    cfg = build_config(_parser().parse_args(["--listen", "127.0.0.1:0", "--loss-rate", "0.1", "--loss-seed", "4"]))
    assert (cfg.loss_rate, cfg.loss_seed) == (0.1, 4)
    assert build_config(_parser().parse_args(["--listen", "127.0.0.1:0"])).loss_rate == 0.0  # off by default
    toml = tmp_path / "p.toml"
    toml.write_text("loss_rate = 0.6\n")
    for args, key in ((["--listen", "127.0.0.1:0", "--loss-rate", "0.7"], "--loss-rate"),
                      (["--listen", "127.0.0.1:0", "--loss-rate", "-0.1"], "--loss-rate"),
                      (["--listen", "127.0.0.1:0", "--loss-seed", "-1"], "--loss-seed"),
                      (["--config", str(toml)], "loss_rate")):
        r = subprocess.run([*plant_command(), *args], cwd=ROOT, capture_output=True, text=True, timeout=60)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and key in lines[0], r.stderr
    with plant_subprocess(["--listen", "127.0.0.1:0", "--loss-rate", "0.1", "--loss-seed", "4"]) as (_, _, lines):
        assert "dropping 10% of datagrams each way (seed 4)" in lines[-1]
