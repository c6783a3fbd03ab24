"""Throughput of one `sitl-plant` process on loopback: lockstep step rate, telemetry and commands.

    python benchmarks/bench_plant_wire.py            # table
    python benchmarks/bench_plant_wire.py --json     # JSON
    python benchmarks/bench_plant_wire.py --seconds 5 --vehicles 1 10 --repeat 5

Measures (the plant is a real subprocess, the client is this process):
  lockstep N   steps/s a trivial client reaches (armed, hover thrust, zero torque, one
               THRUST_TORQUE_TARGET per vehicle per frame), N vehicles in one process; plus the
               telemetry messages/s it received meanwhile. The client parses every datagram with
               pymavlink, or (second table) only reads the frame time from the raw bytes.
               Median of --repeat runs (the machine may be shared: look at the spread too).
  realtime N   telemetry messages/s and sim-time/wall-time ratio of a real-time plant with N vehicles
               at the default rates (500 Hz frames).
  commands     THRUST_TORQUE_TARGETs/s the real-time plant parses and applies (SKEIN_LINK_STATS
               rx_frames) while a client sends as fast as it can, and whether it kept real time.
Target (issue 2): lockstep above 5,000 steps/s for one vehicle.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mavlink_dialect import mavlink
from sitl_plant.physics.params import VehicleParams

HOVER_N = VehicleParams().hover_thrust_n


def plant_command() -> list[str]:
    # `-m` from this checkout (cwd): the code measured is this tree's, whatever is installed.
    return [sys.executable, "-m", "sitl_plant.cli"]


class PlantProcess:
    """`sitl-plant` on free ports; the addresses are read from its start-up lines."""

    def __init__(self, n: int, lockstep: bool) -> None:
        args = ["--listen", "127.0.0.1:0"] + [a for i in range(2, n + 1) for a in ("--vehicle", f"sysid={i},port=0")]
        if lockstep:
            args.append("--lockstep")
        self.proc = subprocess.Popen(plant_command() + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, cwd=Path(__file__).resolve().parents[1])
        self.addrs: list[tuple[str, int]] = []
        deadline = time.monotonic() + 60
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"sitl-plant exited: {self.proc.stderr.read() if self.proc.stderr else ''}")
            m = re.search(r"on udp ([\d.]+):(\d+)", line)
            if m:
                self.addrs.append((m.group(1), int(m.group(2))))
            if line.startswith("sitl-plant: running"):
                return
        raise RuntimeError("sitl-plant did not start")

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)


class Client:
    def __init__(self, addr: tuple[str, int], sysid: int) -> None:
        self.addr, self.sysid = addr, sysid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.mav.robust_parsing = True

    def send(self, msg: object) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)  # type: ignore[attr-defined]
        self.mav.seq = (self.mav.seq + 1) & 0xFF

    def arm(self) -> None:
        self.send(mavlink.MAVLink_command_long_message(self.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                       1, 0, 0, 0, 0, 0, 0))


_GT = struct.pack("<I", mavlink.MAVLINK_MSG_ID_SKEIN_GROUND_TRUTH)[:3]


def _frame_time_fast(data: bytes) -> int | None:
    """Frame time from the raw datagram: the SKEIN_GROUND_TRUTH frame is the last of the datagram."""
    # ATTITUDE and LOCAL_POSITION_NED come first; find the GT header by its message id.
    k = data.rfind(b"\xfd")
    while k >= 0:
        if data[k + 7:k + 10] == _GT:
            return struct.unpack_from("<Q", data, k + 10)[0]
        k = data.rfind(b"\xfd", 0, k)
    return None


def _frame_time(c: Client, data: bytes) -> tuple[int | None, int]:
    t, n = None, 0
    for m in c.mav.parse_buffer(data) or []:
        n += 1
        if m.get_msgId() == mavlink.MAVLINK_MSG_ID_SKEIN_GROUND_TRUTH:
            t = m.time_usec
    return t, n


def bench_lockstep(n: int, seconds: float, fast: bool) -> dict[str, float]:
    plant = PlantProcess(n, lockstep=True)
    try:
        clients = [Client(a, i + 1) for i, a in enumerate(plant.addrs)]
        for c in clients:
            c.arm()
        by_fd = {c.sock.fileno(): c for c in clients}
        cmd_seq = [0] * n
        steps = msgs = 0
        t_start = time.monotonic()
        t_measure = t_start + 1.0  # warm-up: numba loading, first frames
        t_end = t_measure + seconds
        measuring = False
        while True:
            now = time.monotonic()
            if not measuring and now >= t_measure:
                measuring, steps, msgs, t0 = True, 0, 0, now
            if now >= t_end:
                break
            ready, _, _ = select.select(list(by_fd), [], [], 0.5)
            for fd in ready:
                c = by_fd[fd]
                while True:
                    try:
                        data = c.sock.recv(65535)
                    except BlockingIOError:
                        break
                    if fast:
                        t, k = _frame_time_fast(data), 3
                    else:
                        t, k = _frame_time(c, data)
                    msgs += k
                    if t is None:
                        continue
                    c.send(mavlink.MAVLink_thrust_torque_target_message(t, c.sysid, 1, HOVER_N, [0.0, 0.0, 0.0]))
                    cmd_seq[c.sysid - 1] += 1
                    if c.sysid == 1:
                        steps += 1
        wall = time.monotonic() - t0
        return {"vehicles": n, "steps_per_s": steps / wall, "telemetry_msgs_per_s": msgs / wall,
                "vehicle_steps_per_s": steps * n / wall}
    finally:
        plant.stop()


def bench_realtime(n: int, seconds: float) -> dict[str, float]:
    plant = PlantProcess(n, lockstep=False)
    try:
        clients = [Client(a, i + 1) for i, a in enumerate(plant.addrs)]
        for c in clients:
            c.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        by_fd = {c.sock.fileno(): c for c in clients}
        time.sleep(0.5)
        for c in clients:  # what queued up meanwhile would fake a faster-than-real-time plant
            while True:
                try:
                    c.sock.recv(65535)
                except BlockingIOError:
                    break
        msgs, first_t, last_t = 0, None, None
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            ready, _, _ = select.select(list(by_fd), [], [], 0.2)
            for fd in ready:
                c = by_fd[fd]
                while True:
                    try:
                        data = c.sock.recv(65535)
                    except BlockingIOError:
                        break
                    t, k = _frame_time(c, data)
                    msgs += k
                    if t is not None and c.sysid == 1:
                        first_t = t if first_t is None else first_t
                        last_t = t
        wall = time.monotonic() - t0
        ratio = (last_t - first_t) / 1e6 / wall if first_t is not None and last_t is not None else 0.0
        return {"vehicles": n, "telemetry_msgs_per_s": msgs / wall, "sim_per_wall": ratio}
    finally:
        plant.stop()


def bench_commands(seconds: float) -> dict[str, float]:
    plant = PlantProcess(1, lockstep=False)
    try:
        c = Client(plant.addrs[0], 1)
        c.arm()
        cmd = mavlink.MAVLink_thrust_torque_target_message(0, 1, 1, HOVER_N, [0.0, 0.0, 0.0]).pack(c.mav)
        stats: list[tuple[float, int, int]] = []  # (wall, rx_frames, sim time us)
        sent = 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            for _ in range(50):
                try:
                    c.sock.sendto(cmd, c.addr)
                    sent += 1
                except BlockingIOError:
                    break
            while True:
                try:
                    data = c.sock.recv(65535)
                except BlockingIOError:
                    break
                for m in c.mav.parse_buffer(data) or []:
                    if m.get_msgId() == mavlink.MAVLINK_MSG_ID_SKEIN_LINK_STATS:
                        stats.append((time.monotonic(), m.rx_frames, m.time_usec))
        wall = time.monotonic() - t0
        if len(stats) < 2:
            return {"sent_per_s": sent / wall, "processed_per_s": 0.0, "sim_per_wall": 0.0}
        (w0, r0, s0), (w1, r1, s1) = stats[0], stats[-1]
        return {"sent_per_s": sent / wall, "processed_per_s": (r1 - r0) / (w1 - w0),
                "sim_per_wall": (s1 - s0) / 1e6 / (w1 - w0)}
    finally:
        plant.stop()


@dataclass
class Results:
    lockstep: list[dict[str, float]]
    lockstep_fast_client: list[dict[str, float]]
    realtime: list[dict[str, float]]
    commands: dict[str, float]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--vehicles", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--repeat", type=int, default=3, help="lockstep runs per case; the median is reported")
    args = ap.parse_args()

    def median_run(n: int, fast: bool) -> dict[str, float]:
        runs = sorted((bench_lockstep(n, args.seconds, fast) for _ in range(args.repeat)),
                      key=lambda r: r["steps_per_s"])
        return runs[len(runs) // 2]

    res = Results(
        lockstep=[median_run(n, fast=False) for n in args.vehicles],
        lockstep_fast_client=[median_run(n, fast=True) for n in args.vehicles],
        realtime=[bench_realtime(n, args.seconds) for n in args.vehicles],
        commands=bench_commands(args.seconds))
    if args.json:
        print(json.dumps(asdict(res), indent=2))
        return
    def row(label: str, value: float, fmt: str = ".0f") -> None:
        print(f"{label:<48} {value:>12{fmt}}")

    print(f"{'measurement':<48} {'value':>12}")
    for name, rows in (("lockstep, pymavlink client", res.lockstep),
                       ("lockstep, raw-bytes client", res.lockstep_fast_client)):
        for r in rows:
            row(f"{name}, {r['vehicles']:.0f} veh: steps/s", r["steps_per_s"])
            row("   telemetry msgs/s received", r["telemetry_msgs_per_s"])
    for r in res.realtime:
        row(f"real time, {r['vehicles']:.0f} veh: telemetry msgs/s", r["telemetry_msgs_per_s"])
        row("   sim time / wall time", r["sim_per_wall"], ".3f")
    c = res.commands
    row("commands: sent/s (client, as fast as it can)", c["sent_per_s"])
    row("commands: parsed+applied/s (plant)", c["processed_per_s"])
    row("   sim time / wall time during the flood", c["sim_per_wall"], ".3f")


if __name__ == "__main__":
    main()
