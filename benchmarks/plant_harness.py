"""One lockstep plant `Server` in the benchmark's process, every vehicle armed, and a loopback socket
that plays its station (`bench_commands.py`, `bench_plant_turn.py`)."""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from mavlink_dialect import mavlink
from sitl_plant.config import PlantConfig, VehicleConfig
from sitl_plant.wire.server import Server


@dataclass
class ArmedPlant:
    srv: Server
    station: socket.socket
    """Bound on loopback, non-blocking."""
    mav: mavlink.MAVLink
    """The station's packer (system 255, component 190)."""
    receive: Callable[[bytes, float], None]
    """Send one datagram to the first vehicle's port (routed by target system) and have the server
    take it (`Server._receive`) at the given time."""

    def drain(self) -> None:
        """Read away what the plant sent the station."""
        while True:
            try:
                self.station.recv(65536)
            except BlockingIOError:
                return


@contextlib.contextmanager
def armed_plant(n: int, who: str) -> Iterator[ArmedPlant]:
    """A plant of n vehicles (system ids 1..n, lockstep) with every vehicle armed and its first frame
    sent; closed however the block ends. `who` names the benchmark in its errors."""
    srv = Server(PlantConfig(vehicles=tuple(VehicleConfig(sysid=i + 1, port=0) for i in range(n)), lockstep=True))
    station = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        station.bind(("127.0.0.1", 0))
        station.setblocking(False)
        station.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 24)
        eps = srv.endpoints
        to = eps[0].link.address

        def receive(data: bytes, now: float) -> None:
            station.sendto(data, to)
            deadline = time.monotonic() + 5.0
            while not srv._selector.select(0.1):
                if time.monotonic() > deadline:
                    raise SystemExit(f"{who}: a datagram never arrived")
            srv._receive([eps[0]], now)

        plant = ArmedPlant(srv, station, mavlink.MAVLink(None, 255, 190), receive)
        receive(b"".join(mavlink.MAVLink_command_long_message(ep.sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(plant.mav)
                         for ep in eps), 0.0)
        if not all(ep.ap.armed for ep in eps):
            raise SystemExit(f"{who}: the vehicles did not arm")
        srv._send_frames(0.0)
        yield plant
    finally:
        station.close()
        srv.close()
