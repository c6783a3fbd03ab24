"""Free loopback ports for a run's children (and the tests'): asked of the kernel, never guessed."""

from __future__ import annotations

import contextlib
import socket


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    return free_ports(1, kind)[0]


def free_ports(n: int, kind: int = socket.SOCK_DGRAM) -> list[int]:
    """n distinct free ports of 127.0.0.1: all held open while they are picked, so that the kernel
    cannot hand out the same one twice."""
    with contextlib.ExitStack() as stack:
        ports = []
        for _ in range(n):
            s = stack.enter_context(socket.socket(socket.AF_INET, kind))
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
        return ports


def port_free(port: int, kind: int = socket.SOCK_STREAM) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True
