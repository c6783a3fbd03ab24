"""The floor under a lockstep period: a UDP round trip between two Python processes on loopback.

    python benchmarks/udp_pingpong.py [--rounds 20000] [--bytes 400]

One datagram of --bytes each way per round (a lockstep period's telemetry and commands are about
that size for the paper scenario), with both processes spinning on non-blocking sockets (as the
plant and the station do in lockstep) and with both blocking in recv. No MAVLink, no work: what is
left of a period once everything else is gone.
"""

from __future__ import annotations

import argparse
import os
import socket
import time


def round_trip_us(rounds: int, size: int, spin: bool, timeout_s: float = 30.0) -> float:
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))
    payload = b"x" * size
    deadline = time.monotonic() + timeout_s

    def recv(sock: socket.socket) -> None:
        while True:
            try:
                sock.recv(65536)
                return
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TimeoutError("udp_pingpong: the other process stopped answering") from None

    for sock in (a, b):
        if spin:
            sock.setblocking(False)
        else:
            sock.settimeout(timeout_s)
    pid = os.fork()
    if pid == 0:  # the echo side: exits after its rounds, or when the parent goes quiet
        try:
            for _ in range(rounds):
                recv(b)
                b.sendto(payload, a.getsockname())
        finally:
            os._exit(0)
    try:
        t0 = time.perf_counter()
        for _ in range(rounds):
            a.sendto(payload, b.getsockname())
            recv(a)
        return (time.perf_counter() - t0) / rounds * 1e6
    finally:
        os.waitpid(pid, 0)
        a.close()
        b.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=20000)
    ap.add_argument("--bytes", type=int, default=400)
    args = ap.parse_args()
    for spin in (True, False):
        us = round_trip_us(args.rounds, args.bytes, spin)
        print(f"UDP round trip, {args.bytes} bytes each way, both processes {'spinning' if spin else 'blocking'}: "
              f"{us:.1f} us")


if __name__ == "__main__":
    main()
