"""The plant seen over the wire, shared by the wire, fuzz, flood and signing tests: a plant server in a
thread of this process (`running`), a minimal pymavlink ground station (`Gcs`), and the real `sitl-plant`
console program (`plant_command`, `plant_subprocess`, `stop_process`). Every server and process is
stopped in a `finally`, bounded in time.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from mavlink_dialect import mavlink
from sitl_plant.config import PlantConfig, VehicleConfig
from sitl_plant.physics.params import VehicleParams
from sitl_plant.wire.server import Server, run_in_thread

ROOT = Path(__file__).resolve().parents[1]
P = VehicleParams()
W = P.hover_thrust_n
Msg = Any


def config(n: int = 1, lockstep: bool = False, **kw: Any) -> PlantConfig:
    vehicles = tuple(VehicleConfig(sysid=i + 1, port=0, **kw) for i in range(n))
    return PlantConfig(vehicles=vehicles, lockstep=lockstep)


@contextmanager
def running(cfg: PlantConfig) -> Iterator[Server]:
    srv = Server(cfg)
    th, stop = run_in_thread(srv)
    try:
        yield srv
    finally:
        stop.set()
        th.join(5.0)
        srv.close()
        assert not th.is_alive(), "server loop did not stop"


class Gcs:
    """A minimal ground station: one UDP socket, the generated parser, a log of what arrived."""

    def __init__(self, addr: tuple[str, int], target: int = 1) -> None:
        self.addr, self.target = addr, target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.mav.robust_parsing = True
        self.log: list[tuple[float, Msg]] = []
        self.datagrams: list[list[Msg]] = []

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: Msg) -> None:
        self.send_raw(self.pack(msg))

    def pack(self, msg: Msg, v1: bool = False) -> bytes:
        b = msg.pack(self.mav, force_mavlink1=v1)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return b

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def hello(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))

    def _datagram(self, timeout: float) -> list[Msg] | None:
        self.sock.settimeout(max(timeout, 1e-4))
        try:
            data = self.sock.recv(65535)
        except (TimeoutError, BlockingIOError):
            return None
        msgs = [m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        now = time.monotonic()
        self.datagrams.append(msgs)
        self.log.extend((now, m) for m in msgs)
        return msgs

    def pump(self, seconds: float = 0.0) -> list[Msg]:
        """Read for `seconds` (at least whatever is already waiting); returns what arrived."""
        got: list[Msg] = []
        end = time.monotonic() + seconds
        while True:
            msgs = self._datagram(end - time.monotonic())
            if msgs is None:
                return got
            got.extend(msgs)

    def wait(self, mtype: str, pred: Callable[[Msg], bool] = lambda m: True, timeout: float = 10.0) -> Msg:
        """The next message of this type (arriving from now on) that satisfies pred."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self._datagram(end - time.monotonic()) or []:
                if m.get_type() == mtype and pred(m):
                    return m
        raise AssertionError(f"no {mtype} matching within {timeout} s")

    def command(self, cmd: int, *params: float, target: int | None = None) -> Msg:
        """Send a COMMAND_LONG and return its ACK, sending it again every 2 s (as a ground station does):
        right after a fuzz storm or a flood the plant's socket buffer may be full, and UDP drops."""
        p = [*params, *[0.0] * (7 - len(params))]
        for _ in range(5):
            self.send(mavlink.MAVLink_command_long_message(self.target if target is None else target, 1, cmd, 0, *p))
            try:
                return self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout=2.0)
            except AssertionError:
                continue
        raise AssertionError(f"no COMMAND_ACK for command {cmd} after 5 tries")

    def arm(self, on: bool = True) -> int:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if on else 0.0).result

    def wrench(self, thrust: float, torque_frd: tuple[float, float, float] = (0.0, 0.0, 0.0), t_us: int = 0,
               target: int | None = None) -> None:
        self.send(mavlink.MAVLink_thrust_torque_target_message(t_us, self.target if target is None else target, 1,
                                                               thrust, list(torque_frd)))

    def param_set(self, name: str, value: float) -> float:
        self.send(mavlink.MAVLink_param_set_message(self.target, 1, name.encode(), value,
                                                    mavlink.MAV_PARAM_TYPE_REAL32))
        return self.wait("PARAM_VALUE", lambda m: m.param_id == name).param_value

    def fresh_stats(self, timeout: float = 2.5) -> Msg:
        """A SKEIN_LINK_STATS sent after everything sent so far was handled (they come at 1 Hz)."""
        time.sleep(0.01)
        self.pump()  # whatever is queued may predate our last messages
        return self.wait("SKEIN_LINK_STATS", timeout=timeout)

    def wait_text(self, pred: Callable[[str], bool], timeout: float = 3.0) -> str:
        """A STATUSTEXT already received or arriving within the timeout."""
        for t in self.texts():
            if pred(t):
                return t
        return self.wait("STATUSTEXT", lambda m: pred(m.text), timeout).text

    def texts(self) -> list[str]:
        return [m.text for _, m in self.log if m.get_type() == "STATUSTEXT"]

    def of(self, mtype: str) -> list[Msg]:
        return [m for _, m in self.log if m.get_type() == mtype]

    def fly_for(self, seconds: float, thrust: float, rate_hz: float = 100.0) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.wrench(thrust)
            self.pump(1.0 / rate_hz)


@contextmanager
def gcs_for(srv: Server, index: int = 0) -> Iterator[Gcs]:
    g = Gcs(srv.endpoints[index].address, srv.cfg.vehicles[index].sysid)
    try:
        g.hello()
        yield g
    finally:
        g.close()


def payload(m: Msg) -> bytes:
    """The message's wire payload (header and CRC cut: the sequence number may differ)."""
    return bytes(m.get_msgbuf()[10:-2])


def plant_command() -> list[str]:
    exe = shutil.which("sitl-plant", path=str(Path(sys.executable).parent))
    if exe:
        return [exe]
    # Not installed as a console script (no `pip install -e .` yet): the same entry point.
    return [sys.executable, "-m", "sitl_plant.cli"]


def stop_process(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> int:
    if proc.poll() is None:
        os.kill(proc.pid, sig)
        try:
            return proc.wait(10)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
            return -9
    return proc.returncode


@contextmanager
def plant_subprocess(args: list[str]) -> Iterator[tuple[subprocess.Popen[str], dict[int, tuple[str, int]], list[str]]]:
    """A real `sitl-plant` with these arguments; yields it, {sysid: address} and its start-up lines;
    always stopped."""
    proc = subprocess.Popen([*plant_command(), *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None
        addrs: dict[int, tuple[str, int]] = {}
        lines: list[str] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line, proc.stderr.read() if proc.stderr else ""
            lines.append(line)
            m = re.search(r"sysid (\d+) on udp ([\d.]+):(\d+)", line)
            if m:
                addrs[int(m.group(1))] = (m.group(2), int(m.group(3)))
            if line.startswith("sitl-plant: running"):
                break
        assert addrs
        yield proc, addrs, lines
    finally:
        stop_process(proc, signal.SIGKILL)
