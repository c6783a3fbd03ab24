"""A plant's vehicles while its kernels compile (sitl_plant/wire/boot.py): HEARTBEAT with
MAV_STATE_BOOT at 1 Hz, the first one at once to a ground station that speaks first; an unsigned
stranger on a signed link is not answered; one line said when the warm-up lasts; the links are the
loop's again after."""

from __future__ import annotations

import math
import os
import select
import socket
import time

import pytest

from mavlink_dialect import mavlink
from mavlink_dialect.signing import LinkSigning, generate_key
from sitl_plant.wire import boot
from sitl_plant.wire.boot import BootBeacon
from sitl_plant.wire.link import Link
from sitl_plant.wire.reports import LinkStats


def _gcs() -> tuple[socket.socket, mavlink.MAVLink]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.05)
    return s, mavlink.MAVLink(None, 255, 190)


def _heartbeats(sock: socket.socket, mav: mavlink.MAVLink, until: float) -> list[tuple[float, object]]:
    got = []
    while time.monotonic() < until:
        try:
            data = sock.recv(65535)
        except TimeoutError:
            continue
        got += [(time.monotonic(), m) for m in mav.parse_buffer(data) or [] if m.get_type() == "HEARTBEAT"]
    return got


def test_booting_vehicles_heartbeat_and_answer_a_station_at_once(monkeypatch) -> None:
    said: list[str] = []
    monkeypatch.setattr(boot, "SAY_AFTER_S", 0.5)
    plain = Link("127.0.0.1", 0, None, 7, 1, LinkStats())
    key = generate_key()
    signed = Link("127.0.0.1", 0, None, 8, 1, LinkStats(), signing=LinkSigning(key))
    gcs, mav = _gcs()
    stranger, smav = _gcs()
    try:
        with BootBeacon([plain, signed], said.append) as beacon:
            time.sleep(0.2)  # nobody has spoken: no one to send to
            assert beacon.beats >= 2 and plain.peer is None
            t0 = time.monotonic()
            gcs.sendto(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav), plain.address)
            stranger.sendto(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(smav), signed.address)
            got = _heartbeats(gcs, mav, t0 + 2.3)
            assert not _heartbeats(stranger, smav, time.monotonic() + 0.1)  # unsigned: not its station
        assert got and got[0][0] - t0 < 0.2  # answered at once, not at the next beat
        assert 2 <= len(got) <= 4  # then at 1 Hz
        assert all(m.system_status == mavlink.MAV_STATE_BOOT and m.base_mode == 0 and m.get_srcSystem() == 7
                   for _, m in got)
        assert plain.peer == gcs.getsockname() and signed.peer is None
        assert len(said) == 1 and "compiling" in said[0]
        # After the block the loop owns the sockets: the beacon reads nothing more.
        gcs.sendto(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav), plain.address)
        time.sleep(0.1)
        assert plain.read(4)
    finally:
        for s in (gcs, stranger):
            s.close()
        plain.close()
        signed.close()


def test_a_quick_warm_up_says_nothing() -> None:
    said: list[str] = []
    link = Link("127.0.0.1", 0, None, 7, 1, LinkStats())
    try:
        with BootBeacon([link], said.append):
            time.sleep(0.1)
        assert said == []
    finally:
        link.close()


@pytest.mark.slow
def test_a_fresh_install_plant_heartbeats_before_its_kernels_are_compiled(tmp_path) -> None:
    """The real `sitl-plant` with an empty numba cache (a fresh install): answered within 5 s."""
    import subprocess
    import sys

    from tests.plant_wire_helpers import ROOT
    from tests.sitl_helpers import free_udp_ports

    port = free_udp_ports(1)[0]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    proc = subprocess.Popen([sys.executable, "-m", "sitl_plant.cli", "--listen", f"127.0.0.1:{port}"], cwd=ROOT,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    gcs, mav = _gcs()
    try:
        t0 = time.monotonic()
        first = None
        while first is None and time.monotonic() < t0 + 10.0:
            gcs.sendto(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav), ("127.0.0.1", port))
            got = _heartbeats(gcs, mav, time.monotonic() + 0.2)
            first = got[0][1] if got else None
        assert first is not None and time.monotonic() - t0 < 5.0
        assert first.system_status == mavlink.MAV_STATE_BOOT
        assert proc.stderr is not None
        ready, _, _ = select.select([proc.stderr], [], [], 10.0)  # it says so 1 s into the compilation
        line = proc.stderr.readline() if ready else ""
        assert "compiling the numba kernels" in line, line
    finally:
        gcs.close()
        proc.kill()
        proc.communicate(timeout=10)


class _FakeVehicles:
    """One UDP socket per system id, answering the station with HEARTBEATs: MAV_STATE_BOOT until
    `up_after_s` after the first datagram (a station that compiles its kernels first, on a cold
    cache, still finds them booting), then MAV_STATE_STANDBY."""

    def __init__(self, sysids: list[int], up_after_s: float) -> None:
        import threading

        self.socks = {}
        for sysid in sysids:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.settimeout(0.02)
            self.socks[sysid] = s
        self.up_after_s = up_after_s
        self.up_at = math.inf
        """When they are up (monotonic s): `up_after_s` after the first datagram reached one."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def addresses(self) -> dict[int, tuple[str, int]]:
        return {sysid: s.getsockname() for sysid, s in self.socks.items()}

    def _run(self) -> None:
        mavs = {sysid: mavlink.MAVLink(None, sysid, 1) for sysid in self.socks}
        while not self._stop.is_set():
            for sysid, s in self.socks.items():
                try:
                    _, addr = s.recvfrom(65535)
                except TimeoutError:
                    continue
                if self.up_at == math.inf:
                    self.up_at = time.monotonic() + self.up_after_s
                state = mavlink.MAV_STATE_STANDBY if time.monotonic() >= self.up_at else mavlink.MAV_STATE_BOOT
                s.sendto(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, state, 3).pack(mavs[sysid]), addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for s in self.socks.values():
            s.close()


def test_the_station_waits_for_booting_vehicles_and_says_so() -> None:
    import pytest

    from gcs_formation.scenario.parse import load_scenario
    from gcs_formation.station.flight import Station
    from gcs_formation.station.links import StationError

    s = load_scenario("paper")
    sysids = [v.sysid for v in s.vehicles]
    fakes = _FakeVehicles(sysids, up_after_s=1.5)
    said: list[str] = []
    station = Station(s, fakes.addresses, log=said.append)
    try:
        station.connect(10.0)
        assert time.monotonic() >= fakes.up_at  # not on the first, booting, heartbeat
        assert sorted(t for t in said if "booting" in t) == [f"system id {i} is booting: waiting for it"
                                                             for i in sysids]  # once each, in any order
    finally:
        station.close()
        fakes.close()
    fakes = _FakeVehicles(sysids, up_after_s=60.0)
    station = Station(s, fakes.addresses)
    try:
        with pytest.raises(StationError, match=r"waiting for heartbeats: no answer from system id 1, 2, 3 within 1 s: "
                                               r"system id 1, 2, 3 still booting"):
            station.connect(1.0)
    finally:
        station.close()
        fakes.close()
