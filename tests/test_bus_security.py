"""The secure bus: mutual TLS against the run's authority and Zenoh access control by role.

In-process Zenoh sessions on loopback (each on a free port); one slow test flies `run --secure`."""

from __future__ import annotations

import os
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from gcs_formation.bus.keys import StationKeys
from gcs_formation.bus.security import ROLES, ground_acl, make_authority
from gcs_formation.bus.station import StationBus
from sitl_plant.bus.envelope import BusConfigError, encode
from sitl_plant.bus.session import open_session, zenoh_config
from sitl_plant.bus.tls import load_tls
from sitl_plant.bus.wind import plant_acl
from tests.log_helpers import all_log_bytes

RUN = "sec"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def authorities(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("certs")
    return make_authority(base / "run"), make_authority(base / "other")


def _peer(certs: Path | None, role: str, connect: str) -> zenoh.Session:
    if certs is None:  # no certificate at all: plain TCP to the TLS port, or TLS without a client cert
        return open_session(zenoh_config(connect=[connect.replace("tls/", "tcp/")]))
    return open_session(zenoh_config(connect=[connect], tls=load_tls(certs, role)))


def test_keys_are_private_and_complete(authorities: tuple[Path, Path]) -> None:
    d = authorities[0]
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    names = {p.name for p in d.iterdir()}
    assert names == {"ca.pem", *(f"{r}.pem" for r in ROLES), *(f"{r}.key" for r in ROLES)}
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in d.iterdir())
    with pytest.raises(BusConfigError, match="not an empty directory"):
        make_authority(d)


def test_bad_certificate_directories_are_one_line_errors(tmp_path: Path, authorities: tuple[Path, Path]) -> None:
    with pytest.raises(BusConfigError, match="not a directory"):
        load_tls(tmp_path / "missing", "station")
    d = make_authority(tmp_path / "c")
    os.chmod(d, 0o755)
    with pytest.raises(BusConfigError, match="readable by others"):
        load_tls(d, "station")
    os.chmod(d, 0o700)
    os.chmod(d / "station.key", 0o644)
    with pytest.raises(BusConfigError, match="readable by others"):
        load_tls(d, "station")
    os.chmod(d / "station.key", 0o600)
    (d / "station.pem").write_text("garbage")
    with pytest.raises(BusConfigError, match="not a PEM file"):
        load_tls(d, "station")
    (d / "plant.key").unlink()
    with pytest.raises(BusConfigError, match=r"plant\.key"):
        load_tls(d, "plant")
    with pytest.raises(BusConfigError, match="only tls/"):
        zenoh_config(connect=["tcp/127.0.0.1:1"], tls=load_tls(authorities[0], "station"))


def test_plain_tcp_off_loopback_needs_insecure_bus() -> None:
    with pytest.raises(BusConfigError, match="off loopback"):
        zenoh_config(listen=["tcp/10.0.0.1:7448"])
    with pytest.raises(BusConfigError, match="off loopback"):
        zenoh_config(router="tcp/192.168.1.2:7447")
    zenoh_config(listen=["tcp/10.0.0.1:7448"], insecure_ok=True)
    zenoh_config(listen=["tcp/127.0.0.1:7448"], connect=["tcp/localhost:7447", "tcp/[::1]:7446"])


def test_cli_bad_certificates_exit_2_with_one_line(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "status", "--once", "--bus-certs",
                        str(tmp_path / "none")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert "not a directory" in r.stderr


def _station(certs: Path) -> tuple[StationBus, str, list[str]]:
    ep = f"tls/127.0.0.1:{_port()}"
    reports: list[str] = []
    bus = StationBus.open(zenoh_config(listen=[ep], tls=load_tls(certs, "station"), acl=ground_acl(RUN)), RUN,
                          report=reports.append)
    return bus, ep, reports


def _command(cid: str, command: str = "land") -> bytes:
    return encode("command", {"id": cid, "command": command})


def _drain(bus: StationBus, wait_s: float = 1.0) -> list[object]:
    deadline, got = time.monotonic() + wait_s, []
    while time.monotonic() < deadline:
        got += bus.poll()
        time.sleep(0.05)
    return got


def test_only_the_runs_operators_get_through(authorities: tuple[Path, Path]) -> None:
    run_ca, other_ca = authorities
    keys = StationKeys(RUN)
    bus, ep, reports = _station(run_ca)
    try:
        # Strangers: no certificate, a certificate of another authority. No link, nothing through.
        for certs, role in ((None, "operator"), (other_ca, "operator")):
            s = _peer(certs, role, ep)
            try:
                time.sleep(0.8)
                seen: list[bytes] = []
                sub = s.declare_subscriber(keys.status, lambda smp, seen=seen: seen.append(smp.payload.to_bytes()))
                for i in range(3):
                    s.put(keys.command, _command(f"stranger-{i}"))
                    s.put(keys.trajectory, b"{}")
                bus.publish_status({"t_s": 0.0, "state": "connecting", "vehicles": []})
                assert _drain(bus) == []
                assert seen == []  # nor can it read the status
                assert s.info.peers_zid() == []
                sub.undeclare()
            finally:
                s.close()
        # A plant's certificate of the run: linked (it is the run's), but it cannot land the fleet.
        plant = _peer(run_ca, "plant", ep)
        try:
            time.sleep(0.8)
            for i in range(3):
                plant.put(keys.command, _command(f"plant-{i}"))
                plant.put(keys.offsets, b"{}")
            assert _drain(bus) == []
        finally:
            plant.close()
        refusals = [r for r in reports if "refused" in r and "skein-plant" in r]
        assert len(refusals) == 1, reports  # once, with its certificate's name and address
        assert "127.0.0.1:" in refusals[0]
        # The run's operator gets through, and reads the status.
        op = _peer(run_ca, "operator", ep)
        try:
            time.sleep(0.8)
            op.put(keys.command, _command("op-1", "hold"))
            got = _drain(bus)
            assert [getattr(c, "command", None) for c in got] == ["hold"]
        finally:
            op.close()
    finally:
        bus.close()


def test_plants_take_wind_from_the_wind_service_only(authorities: tuple[Path, Path]) -> None:
    run_ca, _ = authorities
    ep = f"tls/127.0.0.1:{_port()}"
    plant = open_session(zenoh_config(listen=[ep], tls=load_tls(run_ca, "plant"), acl=plant_acl(RUN)))
    got: list[str] = []
    sub = plant.declare_subscriber(f"skein/{RUN}/wind/*", lambda s: got.append(str(s.key_expr)))
    try:
        for role in ("operator", "station", "wind"):
            s = _peer(run_ca, role, ep)
            try:
                time.sleep(0.8)
                s.put(f"skein/{RUN}/wind/1", role.encode())
                time.sleep(0.3)
            finally:
                s.close()
        assert got == [f"skein/{RUN}/wind/1"]  # the wind service's, and no one else's
    finally:
        sub.undeclare()
        plant.close()


@pytest.mark.slow
@pytest.mark.heavy
def test_secure_run_flies_as_simulate_and_shows_no_key(tmp_path: Path) -> None:
    import numpy as np

    from gcs_formation.log.metrics import tracking_errors
    from gcs_formation.log.reader import read_log
    from gcs_formation.scenario.parse import load_scenario
    from gcs_formation.simulate import simulate

    log = tmp_path / "secure.mcap"
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "paper", "--secure",
                        "--duration", "3", "--json", "--log", str(log), "--run-id", f"secure{os.getpid()}",
                        "--zenoh-listen", f"tls/127.0.0.1:{_port()}"],
                       capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    sim, _ = simulate(load_scenario("paper"), True, duration_s=3.0)
    rec = read_log(log).record
    assert len(rec.t_s) == len(sim.t_s)
    diff = tracking_errors(rec) - tracking_errors(sim)
    assert np.sqrt(np.mean(diff**2, axis=0)).max() < 1e-3
    # The temporary authority and the signing keys are gone; no key material anywhere.
    assert not list(tmp_path.glob("skein-bus-*")) and not list(tmp_path.glob("skein-keys-*"))
    blob = (r.stdout + r.stderr).encode() + log.read_bytes() + all_log_bytes(log)
    assert b"PRIVATE KEY" not in blob and b"BEGIN " not in blob
