"""Zenoh sessions for tests: loopback only, explicit tcp/127.0.0.1 endpoints on free ports, no scouting."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import zenoh

from sitl_plant.bus.session import zenoh_config
from tests.sitl_helpers import free_tcp_port

SessionPair = tuple[zenoh.Session, zenoh.Session, str]
"""(a, b, endpoint): `a` listens on the endpoint, `b` connects to it."""


def loopback_endpoint() -> str:
    """A Zenoh endpoint on a free loopback TCP port."""
    return f"tcp/127.0.0.1:{free_tcp_port()}"


def wait_until(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


@contextmanager
def session_pair(timeout_s: float = 5.0) -> Iterator[SessionPair]:
    """Two sessions of this process: `a` listens on a loopback port, `b` connects to it; yielded once
    `a` sees `b` (its only peer), closed after."""
    ep = loopback_endpoint()
    a = zenoh.open(zenoh_config(listen=[ep]))
    try:
        b = zenoh.open(zenoh_config(connect=[ep]))
        try:
            assert wait_until(lambda: len(list(a.info.peers_zid())) == 1, timeout_s), "the sessions never met"
            yield a, b, ep
        finally:
            b.close()
    finally:
        a.close()
