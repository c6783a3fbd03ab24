"""One `sitl-plant` process hosting a fleet, on loopback, with a lean raw-UDP client (issue 7).

    python benchmarks/bench_plant_fleet.py            # table
    python benchmarks/bench_plant_fleet.py --json     # JSON
    python benchmarks/bench_plant_fleet.py --vehicles 101 --seconds 5 --lockstep-vehicles 21

Measures (the plant is a real subprocess, the client is this process; the client never builds a
pymavlink object in its loop, so what is measured is the plant):
  realtime   N vehicles (default 101: 1 leader + 100 followers), hovering at 10 m, 100 Hz control
             (--control-period 0.01), 1 kHz physics, a frame per vehicle per control period; the
             client answers every frame with a THRUST_TORQUE_TARGET (hover thrust). Reports the
             plant's CPU use (from /proc: both its threads, all of its work) and its own SYS_STATUS
             load, the share of control periods whose frame arrived (a missed period shows as a gap
             in the frames' times), sim time / wall time, and the client's CPU use.
  lockstep   M vehicles (default 21) at 500 Hz control: steps/s and real-time factor.
  lockstep_one_socket[_batched]
             the same from ONE client socket for all M vehicles, as a one-socket station: the plant
             then batches the frames of the vehicles sharing that address into one datagram; the
             commands go one datagram per vehicle to its own port, or (batched) all in one datagram
             to vehicle 1's port, routed by target_system. Also frame datagrams received per step.
Targets (issue 7): real time held with 101 vehicles on well under one core; lockstep 21 >= 2x.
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
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mavlink_dialect import mavlink
from sitl_plant.physics.params import VehicleParams

ROOT = Path(__file__).resolve().parents[1]
HOVER_N = VehicleParams().hover_thrust_n
_GT_ID = struct.pack("<I", mavlink.MAVLINK_MSG_ID_SKEIN_GROUND_TRUTH)[:3]
_CLK = os.sysconf("SC_CLK_TCK")


PROFILE: str | None = None
"""--profile: run the plant under cProfile, stats written here (for where the plant's time goes)."""


_PROFILED = """
import cProfile, sys, time
from sitl_plant import cli
out = sys.argv.pop(1)
prof = cProfile.Profile(time.thread_time)  # CPU time, not wall: the machine may be shared
prof.enable()
try:
    cli.main(sys.argv[1:])
finally:
    prof.disable()
    prof.dump_stats(out)
"""


def plant_command() -> list[str]:
    if PROFILE:
        return [sys.executable, "-c", _PROFILED, PROFILE]
    # `-m` from this checkout (cwd): the code measured is this tree's, whatever is installed.
    return [sys.executable, "-m", "sitl_plant.cli"]


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (all threads), from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLK


class Plant:
    """`sitl-plant --config` with n vehicles on free ports, hovering at 10 m in a grid."""

    def __init__(self, n: int, lockstep: bool, control_period: float, extra: list[str]) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="bench_fleet_")
        toml = Path(self._dir.name) / "fleet.toml"
        lines = []
        for i in range(n):
            lines += ["[[vehicle]]", f"sysid = {i + 1}", "port = 0", "command_timeout_s = 2.0",
                      "[vehicle.initial]", f"pos_enu_m = [{2.0 * (i % 10)}, {2.0 * (i // 10)}, 10.0]"]
        toml.write_text("\n".join(lines) + "\n")
        args = ["--config", str(toml), "--control-period", str(control_period), *extra]
        if lockstep:
            args.append("--lockstep")
        self.proc = subprocess.Popen(plant_command() + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, cwd=ROOT)
        self.addrs: list[tuple[str, int]] = []
        deadline = time.monotonic() + 120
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
        self.stop()
        raise RuntimeError("sitl-plant did not start")

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self._dir.cleanup()


def frame_time(data: bytes) -> int | None:
    """time_usec of the datagram's SKEIN_GROUND_TRUTH (the frame's last message), None if none."""
    k = data.rfind(b"\xfd")
    while k >= 0:
        if data[k + 7:k + 10] == _GT_ID:
            return struct.unpack_from("<Q", data.ljust(k + 18, b"\x00"), k + 10)[0]
        k = data.rfind(b"\xfd", 0, k)
    return None


class Fleet:
    """One socket per vehicle; commands are pre-packed (pymavlink) and only re-stamped per frame."""

    def __init__(self, addrs: list[tuple[str, int]]) -> None:
        self.addrs = addrs
        self.socks = []
        for _ in addrs:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            self.socks.append(s)
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.poll = select.epoll()
        self.by_fd = {}
        for i, s in enumerate(self.socks):
            self.poll.register(s.fileno(), select.EPOLLIN)
            self.by_fd[s.fileno()] = i
        self.templates = [bytearray(mavlink.MAVLink_thrust_torque_target_message(
            0, i + 1, 1, HOVER_N, [0.0, 0.0, 0.0]).pack(self.mav)) for i in range(len(addrs))]

    def send(self, i: int, msg: object) -> None:
        self.socks[i].sendto(msg.pack(self.mav), self.addrs[i])  # type: ignore[attr-defined]

    def arm_all(self) -> None:
        for i in range(len(self.addrs)):
            self.send(i, mavlink.MAVLink_command_long_message(i + 1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                              1, 0, 0, 0, 0, 0, 0))

    def command(self, i: int, t_us: int) -> bytes:
        """THRUST_TORQUE_TARGET stamped t_us: the time and the CRC patched into the template."""
        b = self.templates[i]
        b[10:18] = struct.pack("<Q", t_us)
        crc = mavlink.x25crc(bytes(b[1:-2]) + bytes((mavlink.MAVLink_thrust_torque_target_message.crc_extra,))).crc
        b[-2:] = struct.pack("<H", crc)
        return bytes(b)

    def close(self) -> None:
        self.poll.close()
        for s in self.socks:
            s.close()


def bench_realtime(n: int, seconds: float, control_period: float, extra: list[str]) -> dict[str, float]:
    plant = Plant(n, lockstep=False, control_period=control_period, extra=extra)
    fleet = Fleet(plant.addrs)
    try:
        fleet.arm_all()
        cmds = [fleet.command(i, 0) for i in range(n)]  # real time: the stamp is not checked
        socks, addrs, by_fd = fleet.socks, fleet.addrs, fleet.by_fd
        times: list[list[int]] = [[] for _ in range(n)]
        loads: list[int] = []
        overloads = 0
        t_start = time.monotonic()
        t_measure = t_start + 1.5  # warm-up: arming, first frames
        t_end = t_measure + seconds
        measuring = False
        cpu0 = ccpu0 = wall0 = 0.0
        while True:
            now = time.monotonic()
            if not measuring and now >= t_measure:
                measuring = True
                times = [[] for _ in range(n)]
                loads = []
                cpu0, ccpu0, wall0 = cpu_seconds(plant.proc.pid), time.process_time(), now
            if now >= t_end:
                break
            for fd, _ in fleet.poll.poll(0.05):
                i = by_fd[fd]
                s = socks[i]
                while True:
                    try:
                        data = s.recv(65535)
                    except BlockingIOError:
                        break
                    t = frame_time(data)
                    if t is not None:
                        s.sendto(cmds[i], addrs[i])
                        times[i].append(t)
                    elif i == 0 and measuring:
                        # Housekeeping: SYS_STATUS load (vehicle 1) and overload notices.
                        for m in fleet.mav.parse_buffer(data) or []:
                            if m.get_type() == "SYS_STATUS":
                                loads.append(m.load)
                            elif m.get_type() == "STATUSTEXT" and "overload" in m.text:
                                overloads += 1
        wall = time.monotonic() - wall0
        cpu = cpu_seconds(plant.proc.pid) - cpu0
        ccpu = time.process_time() - ccpu0
        period_us = round(control_period * 1e6)
        met = expected = 0
        for ts in times:
            if len(ts) >= 2:
                expected += (ts[-1] - ts[0]) // period_us
                met += len(set(ts)) - 1
        lead = times[0]
        sim = (lead[-1] - lead[0]) / 1e6 if len(lead) >= 2 else 0.0
        return {"vehicles": n, "control_hz": 1.0 / control_period, "plant_cpu": cpu / wall,
                "plant_load_sys_status": (sum(loads) / len(loads) / 1000) if loads else -1.0,
                "periods_met": met / expected if expected else 0.0, "sim_per_wall": sim / wall,
                "overload_notices": overloads, "client_cpu": ccpu / wall,
                "frames_per_s": sum(len(t) for t in times) / wall}
    finally:
        fleet.close()
        plant.stop()


def bench_lockstep(n: int, seconds: float, control_period: float, extra: list[str]) -> dict[str, float]:
    plant = Plant(n, lockstep=True, control_period=control_period, extra=extra)
    fleet = Fleet(plant.addrs)
    try:
        fleet.arm_all()
        socks, addrs, by_fd = fleet.socks, fleet.addrs, fleet.by_fd
        steps = 0
        t_start = time.monotonic()
        t_measure = t_start + 1.0
        t_end = t_measure + seconds
        measuring = False
        t0 = cpu0 = ccpu0 = 0.0
        last = [-1] * n
        while True:
            now = time.monotonic()
            if not measuring and now >= t_measure:
                measuring, steps, t0 = True, 0, now
                cpu0, ccpu0 = cpu_seconds(plant.proc.pid), time.process_time()
            if now >= t_end:
                break
            for fd, _ in fleet.poll.poll(0.05):
                i = by_fd[fd]
                s = socks[i]
                while True:
                    try:
                        data = s.recv(65535)
                    except BlockingIOError:
                        break
                    t = frame_time(data)
                    if t is None or t == last[i]:
                        continue  # housekeeping, or a keep-alive repeat
                    last[i] = t
                    s.sendto(fleet.command(i, t), addrs[i])
                    if i == 0:
                        steps += 1
        wall = time.monotonic() - t0
        return {"vehicles": n, "control_hz": 1.0 / control_period, "steps_per_s": steps / wall,
                "rtf": steps * control_period / wall, "plant_cpu": (cpu_seconds(plant.proc.pid) - cpu0) / wall,
                "client_cpu": (time.process_time() - ccpu0) / wall}
    finally:
        fleet.close()
        plant.stop()


def frame_times(data: bytes) -> list[tuple[int, int]]:
    """(sysid, time_usec) of every SKEIN_GROUND_TRUTH in a datagram (unsigned MAVLink 2, as sent)."""
    out = []
    i, n = 0, len(data)
    while i + 12 <= n and data[i] == 0xFD:
        end = i + 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        if data[i + 7:i + 10] == _GT_ID:
            out.append((data[i + 5], struct.unpack_from("<Q", data[i + 10:end].ljust(8, b"\x00"))[0]))
        i = end
    return out


def bench_lockstep_shared(n: int, seconds: float, control_period: float, extra: list[str],
                          batched: bool) -> dict[str, float]:
    """Lockstep from ONE client socket for all vehicles (what a one-socket station does): frames from
    any vehicle's socket, parsed per frame; every period's commands in one datagram to vehicle 1's
    port (batched: routed by target_system), or one datagram per vehicle to its own port."""
    plant = Plant(n, lockstep=True, control_period=control_period, extra=extra)
    fleet = Fleet(plant.addrs)
    sock = fleet.socks[0]
    try:
        arm = [mavlink.MAVLink_command_long_message(i + 1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0,
                                                    0, 0).pack(fleet.mav) for i in range(n)]
        if batched:
            sock.sendto(b"".join(arm), plant.addrs[0])
        else:
            for a, addr in zip(arm, plant.addrs, strict=True):
                sock.sendto(a, addr)
        addrs = plant.addrs
        steps = datagrams = 0
        t_start = time.monotonic()
        t_measure = t_start + 1.0
        t_end = t_measure + seconds
        measuring = False
        t0 = cpu0 = ccpu0 = 0.0
        have = [-1] * n
        answered = -1
        ready = 0
        poll = select.epoll()
        poll.register(sock.fileno(), select.EPOLLIN)
        while True:
            now = time.monotonic()
            if not measuring and now >= t_measure:
                measuring, steps, datagrams, t0 = True, 0, 0, now
                cpu0, ccpu0 = cpu_seconds(plant.proc.pid), time.process_time()
            if now >= t_end:
                break
            if not poll.poll(0.05):
                continue
            while True:
                try:
                    data = sock.recv(65535)
                except BlockingIOError:
                    break
                got = frame_times(data)
                if got:
                    datagrams += 1
                for sysid, t in got:
                    i = sysid - 1
                    if t > have[i]:
                        have[i] = t
                        ready += 1
                if ready < n:
                    continue
                t = have[0]
                if t == answered or any(h != t for h in have):
                    ready = sum(h > answered for h in have)
                    continue
                answered, ready = t, 0
                cmds = [fleet.command(i, t) for i in range(n)]
                if batched:
                    sock.sendto(b"".join(cmds), addrs[0])
                else:
                    for c, addr in zip(cmds, addrs, strict=True):
                        sock.sendto(c, addr)
                steps += 1
        wall = time.monotonic() - t0
        poll.close()
        return {"vehicles": n, "control_hz": 1.0 / control_period, "steps_per_s": steps / wall,
                "rtf": steps * control_period / wall, "frame_datagrams_per_step": datagrams / max(steps, 1),
                "plant_cpu": (cpu_seconds(plant.proc.pid) - cpu0) / wall,
                "client_cpu": (time.process_time() - ccpu0) / wall}
    finally:
        fleet.close()
        plant.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--vehicles", type=int, default=101)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--control-period", type=float, default=0.01)
    ap.add_argument("--lockstep-vehicles", type=int, default=21, help="0: skip the lockstep case")
    ap.add_argument("--lockstep-period", type=float, default=0.002)
    ap.add_argument("--cases", nargs="*", default=["lockstep_one_socket", "lockstep_one_socket_batched"],
                    help="one-socket lockstep cases (besides realtime and lockstep)")
    ap.add_argument("--plant-args", default="", help="extra sitl-plant arguments, space-separated")
    ap.add_argument("--profile", metavar="PATH", help="run the plant under cProfile, stats to PATH")
    args = ap.parse_args()
    global PROFILE
    PROFILE = args.profile
    extra = args.plant_args.split()
    res: dict[str, dict[str, float]] = {}
    if args.vehicles > 0:
        res["realtime"] = bench_realtime(args.vehicles, args.seconds, args.control_period, extra)
    if args.lockstep_vehicles > 0:
        res["lockstep"] = bench_lockstep(args.lockstep_vehicles, args.seconds, args.lockstep_period, extra)
        for name, batched in (("lockstep_one_socket", False), ("lockstep_one_socket_batched", True)):
            if name in args.cases:
                res[name] = bench_lockstep_shared(args.lockstep_vehicles, args.seconds, args.lockstep_period, extra,
                                                  batched)
    if args.json:
        print(json.dumps(res, indent=2))
        return
    for name, r in res.items():
        for k, v in r.items():
            print(f"{name + ' ' + k:<40} {v:>12.3f}")


if __name__ == "__main__":
    main()
