"""Starting and stopping real `sitl-plant` processes for tests and benchmarks (loopback, free ports)."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
from collections.abc import Iterator


def free_udp_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@contextlib.contextmanager
def plant_process(sysids: list[int], lockstep: bool = True, extra: list[str] | None = None
                  ) -> Iterator[dict[int, tuple[str, int]]]:
    """One plant process hosting the given vehicles; yields {sysid: (host, port)}; always stopped."""
    ports = free_udp_ports(len(sysids))
    args = [sys.executable, "-m", "sitl_plant.cli", "--listen", f"127.0.0.1:{ports[0]}", "--sysid", str(sysids[0])]
    for sysid, port in zip(sysids[1:], ports[1:], strict=True):
        args += ["--vehicle", f"sysid={sysid},port={port}"]
    if lockstep:
        args.append("--lockstep")
    proc = subprocess.Popen(args + (extra or []), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield {s: ("127.0.0.1", p) for s, p in zip(sysids, ports, strict=True)}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
