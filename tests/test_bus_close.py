"""The Zenoh close hang (docs/reliability.md, "The close hang"): `Session.close` waits for the
runtime's tasks, and a reconnect in flight to a peer that accepts TCP but never answers the Zenoh
handshake (a peer dying, frozen or starved) held it for Zenoh's default open timeout, 10 s, during
which no Python signal handler runs. Skein's sessions bound the handshake (1 s on loopback)."""

from __future__ import annotations

import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from sitl_plant.bus.session import HANDSHAKE_LOOPBACK_MS, open_session, zenoh_config
from tests.sitl_helpers import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
CLOSE_BOUND_S = HANDSHAKE_LOOPBACK_MS / 1000 + 0.7
"""A close may wait out one handshake in flight, plus slack for a loaded machine; Zenoh's default
would be up to 10 s."""


@contextmanager
def silent_peer() -> Iterator[int]:
    """A loopback TCP listener that accepts connections (the kernel completes them) and never
    speaks: what a dying or frozen peer's still-open socket looks like to a reconnecting session."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(64)
    try:
        yield srv.getsockname()[1]
    finally:
        srv.close()


def test_close_with_a_handshake_in_flight_is_bounded() -> None:
    with silent_peer() as port:
        worst = 0.0
        for wait_s in (0.2, 0.8):  # at two points of the reconnect's handshake
            s = open_session(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
            time.sleep(wait_s)
            t = time.monotonic()
            s.close()
            worst = max(worst, time.monotonic() - t)
    assert worst < CLOSE_BOUND_S, f"close took {worst:.2f} s"


def test_the_handshake_bound_is_in_every_config() -> None:
    import json

    for cfg in (zenoh_config(), zenoh_config(listen=["tcp/127.0.0.1:7448"]),
                zenoh_config(router="tcp/127.0.0.1:7447"),
                zenoh_config(connect=["tcp/10.0.0.2:7448"], insecure_ok=True)):
        unicast = json.loads(cfg.get_json("transport/unicast"))
        assert unicast["open_timeout"] <= 3000 and unicast["accept_timeout"] <= 3000, unicast


class _Child:
    """A tests.bus_close_child process and its output lines, read with a timeout (a hung close
    fails the test instead of hanging it)."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "tests.bus_close_child", *args], cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.strip())

    def line(self, timeout_s: float) -> str:
        try:
            return self.lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"no line within {timeout_s} s (exit {self.proc.poll()})") from None


@pytest.mark.slow
def test_sessions_whose_peers_die_together_close_fifty_times() -> None:
    """A station-like listener and two plant-like peers connected to it end their sessions at the
    same moment, 50 times. Each closes its session on its main thread (no backstop) within the
    bound, every time. (The silent peer that made the stall is the first test's.)"""
    rounds = 50
    station = f"tcp/127.0.0.1:{free_tcp_port()}"
    common = ["--rounds", str(rounds)]
    kids = [_Child("--listen", station, "--name", "station", *common),
            _Child("--connect", station, "--name", "plant1", *common),
            _Child("--connect", station, "--name", "plant2", *common)]
    try:
        for round_ in range(rounds):
            for k in kids:
                assert k.line(20.0) == "ready", round_
            time.sleep(0.1)  # linked, and putting
            for k in kids:
                k.proc.send_signal(signal.SIGUSR1)
            for k in kids:
                word, took = k.line(CLOSE_BOUND_S + 5.0).split()
                assert word == "closed" and float(took) < CLOSE_BOUND_S, (round_, took)
        for k in kids:
            assert k.proc.wait(5) == 0
    finally:
        for k in kids:
            if k.proc.poll() is None:
                k.proc.kill()
                k.proc.wait(5)
