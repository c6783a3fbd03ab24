"""Starting and stopping real `sitl-plant` processes for tests and benchmarks (loopback, free ports)."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from gcs_formation.run.ports import free_port, free_ports

ROOT = Path(__file__).resolve().parents[1]


def free_udp_ports(n: int) -> list[int]:
    return free_ports(n)


@contextlib.contextmanager
def plant_process(sysids: list[int], lockstep: bool = True, extra: list[str] | None = None,
                  ready_timeout_s: float = 120.0) -> Iterator[dict[int, tuple[str, int]]]:
    """One plant process hosting the given vehicles; yields {sysid: (host, port)} once it runs (its
    "running" line: ports bound, kernels loaded); always stopped. A plant that exits first (a port
    taken meanwhile by another process) raises RuntimeError with its last words, at once."""
    ports = free_udp_ports(len(sysids))
    args = [sys.executable, "-m", "sitl_plant.cli", "--listen", f"127.0.0.1:{ports[0]}", "--sysid", str(sysids[0])]
    for sysid, port in zip(sysids[1:], ports[1:], strict=True):
        args += ["--vehicle", f"sysid={sysid},port={port}"]
    if lockstep:
        args.append("--lockstep")
    proc = subprocess.Popen(args + (extra or []), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    running = threading.Event()
    last: list[str] = []

    def read_output() -> None:  # drained to the end, so the plant never blocks on a full pipe
        assert proc.stdout is not None
        for line in proc.stdout:
            last[:] = [*last[-4:], line.rstrip()]
            if line.startswith("sitl-plant: running"):
                running.set()

    reader = threading.Thread(target=read_output, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + ready_timeout_s
        while not running.wait(0.05):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"sitl-plant did not start (exit {proc.poll()}): {' | '.join(last)}")
        yield {s: ("127.0.0.1", p) for s, p in zip(sysids, ports, strict=True)}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        reader.join(2.0)


def fly_station(scenario, addresses, duration_s: float, lockstep: bool = True, log=None):
    """Connect, configure, arm and fly a `Station` to `addresses`; returns (record, station), closed."""
    from gcs_formation.formation_controller import FormationController
    from gcs_formation.station.flight import Station

    station = Station(scenario, addresses, **({} if log is None else {"log": log}))
    try:
        station.connect(10.0)
        station.configure()
        station.arm()
        return station.fly(FormationController(scenario), lockstep=lockstep, duration_s=duration_s), station
    finally:
        station.close()


def namespace_ok() -> bool:
    """Loopback-only network namespaces (`unshare -n`) can be made here."""
    import shutil

    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    r = subprocess.run(["unshare", "-n", "--", "sh", "-c", "ip link set lo up"], capture_output=True, timeout=10)
    return r.returncode == 0


def in_loopback_namespace(module: str, timeout_s: float, args: list[str] | None = None) -> dict[str, Any]:
    """`python -m module [args]` inside a fresh loopback-only network namespace; its last line of JSON
    (skips the test where namespaces cannot be made; fails on an "error" key)."""
    import json
    import shlex

    import pytest

    if not namespace_ok():
        pytest.skip("no network namespaces here (unshare -n)")
    tail = " ".join(shlex.quote(a) for a in args or [])
    cmd = ["unshare", "-n", "--", "sh", "-c", f"ip link set lo up && exec {sys.executable} -m {module} {tail}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        import os
        import signal

        os.killpg(proc.pid, signal.SIGKILL)  # its own session: the client and every process it started
        out, err = proc.communicate(timeout=10)
        raise AssertionError(f"{module} took longer than {timeout_s} s: {err[-2000:]}") from None
    lines = [line for line in out.splitlines() if line.startswith("{")]
    assert lines, f"{module} printed no result (exit {proc.returncode}): {err[-2000:]}"
    result: dict[str, Any] = json.loads(lines[-1])
    assert "error" not in result, result
    return result


def free_tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)


def child_pids(pid: int) -> list[int]:
    """The live children of a process (from /proc: its own children only, never anyone else's)."""
    import os

    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(entry))
    return out


def alive(pid: int) -> bool:
    """Running, not a zombie: a stopped child reaped by its parent is gone from /proc."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""
