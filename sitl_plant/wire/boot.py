"""A plant's vehicles while its process compiles its kernels: MAVLink vehicles that are booting.

The first start after an install or an upgrade compiles the numba kernels, about 30 s on 2 cores
(`python benchmarks/bench_first_heartbeat.py`); later starts load them from numba's cache in about
a second. Meanwhile each vehicle sends HEARTBEAT at 1 Hz with MAV_STATE_BOOT, as an autopilot does
while it boots, to its configured `out` and to whoever has spoken to it (answering a ground
station's first message at once), so that the station sees it within a second of the start and
waits for it. Nothing else is answered, and what comes meanwhile is read and dropped: a station
repeats its requests until the vehicle is up (MAV_STATE_STANDBY).

The beacon owns the links' sockets until it stops; the process's loop takes them over after."""

from __future__ import annotations

import selectors
import threading
import time
from collections.abc import Callable
from types import TracebackType

from mavlink_dialect import mavlink
from sitl_plant.wire.link import Link, answerable

BEAT_S = 1.0
"""The heartbeat period, s (MAVLink's 1 Hz)."""
SAY_AFTER_S = 1.0
"""A warm-up still going after this long is a compilation: said once (a cached start takes about 1 s)."""


def booting_heartbeat() -> mavlink.MAVLink_heartbeat_message:
    """HEARTBEAT of a quadrotor that is booting: no mode, disarmed, MAV_STATE_BOOT."""
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                             mavlink.MAV_STATE_BOOT, 3)


class BootBeacon:
    """`with BootBeacon(links, say):` the links heartbeat as booting until the block ends; `say` gets
    one line if the block lasts longer than SAY_AFTER_S."""

    def __init__(self, links: list[Link], say: Callable[[str], None] | None = None) -> None:
        self.links = links
        self.say = say
        self.beats = 0
        """Heartbeats sent (every link's)."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sitl-plant-boot", daemon=True)

    def __enter__(self) -> BootBeacon:
        self._thread.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _beat(self, link: Link) -> None:
        link.send([booting_heartbeat()])
        self.beats += 1

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        for link in self.links:
            sel.register(link.sock, selectors.EVENT_READ, link)
        start = time.monotonic()
        next_beat = start
        said = self.say is None
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_beat:
                    for link in self.links:
                        self._beat(link)
                    next_beat = now + BEAT_S
                if not said and now - start >= SAY_AFTER_S:
                    said = True
                    assert self.say is not None
                    self.say("compiling the numba kernels (the first start after an install or an upgrade: "
                             "about 30 s; cached for the next starts); the vehicles report MAV_STATE_BOOT meanwhile")
                for key, _ in sel.select(min(0.05, max(next_beat - now, 0.0))):
                    link = key.data
                    for addr, data in link.read(16):
                        msgs, _ = link.decode(data)
                        if answerable(msgs):  # as the running loop's `VehicleEndpoint.datagram`
                            first = link.peer is None
                            link.peer = addr
                            if first:
                                self._beat(link)
        finally:
            sel.close()
