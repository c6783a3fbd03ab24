"""Several machines, for real: three network namespaces joined by veth pairs through a bridge, each
standing for a machine with its own address (docs/scale.md, "Over several machines", the same
commands as on real hosts):

- A, 10.201.0.1: the plant process (three vehicles);
- B, 10.201.0.2: the Zenoh router (TLS, access control) and the wind service;
- C, 10.201.0.3: the ground station, and an operator asking for the status.

MAVLink crosses the veths between A and C, the bus goes through the router in B with mutual TLS.
The lockstep flight records the same arrays, bit for bit, as the loopback `run` of the paper
scenario (the reference fingerprint). Every namespace (with its veths) and every process is
removed in every outcome."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from gcs_formation.log.reader import read_log
from gcs_formation.scenario.parse import load_scenario
from tests.reference_runs import DURATION_S, REFERENCE, fingerprint

ROOT = Path(__file__).resolve().parents[1]
SUBNET = "10.201.0"
HOSTS = {"a": f"{SUBNET}.1", "b": f"{SUBNET}.2", "c": f"{SUBNET}.3"}


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def _netns_ok() -> bool:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    name = f"skprobe{os.getpid()}"
    try:
        _ip("netns", "add", name)
        _ip("netns", "del", name)
        return True
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired):
        return False


def _our_namespaces(prefix: str) -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10).stdout
    return [line.split()[0] for line in out.splitlines() if line.startswith(prefix)]


@contextmanager
def machines() -> Iterator[dict[str, str]]:
    """Namespaces a, b and c ({machine: namespace}); b holds the bridge the others' veths meet on."""
    prefix = f"sk{os.getpid()}"
    ns = {m: f"{prefix}{m}" for m in HOSTS}
    try:
        for name in ns.values():
            _ip("netns", "add", name)
            _ip("-n", name, "link", "set", "lo", "up")
        b = ns["b"]
        _ip("-n", b, "link", "add", "br0", "type", "bridge")
        _ip("-n", b, "addr", "add", f"{HOSTS['b']}/24", "dev", "br0")
        _ip("-n", b, "link", "set", "br0", "up")
        for m in ("a", "c"):
            _ip("-n", ns[m], "link", "add", "eth0", "type", "veth", "peer", "name", f"to{m}", "netns", b)
            _ip("-n", ns[m], "addr", "add", f"{HOSTS[m]}/24", "dev", "eth0")
            _ip("-n", ns[m], "link", "set", "eth0", "up")
            _ip("-n", b, "link", "set", f"to{m}", "master", "br0")
            _ip("-n", b, "link", "set", f"to{m}", "up")
        yield ns
    finally:
        for name in ns.values():
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)
        assert _our_namespaces(prefix) == [], "a namespace was left behind"


class Procs:
    """Processes started in namespaces, each stopped (SIGTERM, then SIGKILL) by its pid at the end."""

    def __init__(self) -> None:
        self.procs: list[tuple[str, subprocess.Popen[str]]] = []

    def start(self, name: str, netns: str, args: list[str], out: Path) -> subprocess.Popen[str]:
        f = out.open("w")
        p = subprocess.Popen(["ip", "netns", "exec", netns, sys.executable, *args], cwd=ROOT, stdout=f,
                             stderr=subprocess.STDOUT, text=True)
        f.close()
        self.procs.append((name, p))
        return p

    def stop(self) -> None:
        for _, p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        end = time.monotonic() + 5.0
        for _, p in self.procs:
            try:
                p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


@pytest.mark.slow
@pytest.mark.heavy
def test_paper_lockstep_over_three_machines_records_the_loopback_runs_arrays(tmp_path: Path) -> None:
    if not _netns_ok():
        pytest.skip("needs root and ip netns")
    scenario = load_scenario("paper")
    run_id = f"mm{os.getpid()}"
    certs = tmp_path / "certs"
    r = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "keys", str(certs), "--host", HOSTS["b"]],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    router = f"tls/{HOSTS['b']}:7447"
    bus = ["--zenoh-router", router, "--bus-certs", str(certs), "--run-id", run_id]
    ports = {v.sysid: 14600 + i for i, v in enumerate(scenario.vehicles)}
    ids = sorted(ports)
    log = tmp_path / "flight.mcap"
    procs = Procs()
    with machines() as ns:
        try:
            procs.start("router", ns["b"], ["-m", "gcs_formation.cli", "router", "--listen", router,
                                            "--bus-certs", str(certs), "--run-id", run_id], tmp_path / "router.out")
            procs.start("wind", ns["b"], ["-m", "gcs_formation.cli", "wind", "--scenario", "paper", *bus],
                        tmp_path / "wind.out")
            plant = ["-m", "sitl_plant.cli", "--bind", HOSTS["a"], "--listen", f"{HOSTS['a']}:{ports[ids[0]]}",
                     "--sysid", str(ids[0]), "--physics-dt", repr(scenario.physics_dt_s),
                     "--control-period", repr(scenario.control_period_s), "--lockstep", *bus]
            for sysid in ids[1:]:
                plant += ["--vehicle", f"sysid={sysid},port={ports[sysid]}"]
            procs.start("plant", ns["a"], plant, tmp_path / "plant.out")
            fly = ["-m", "gcs_formation.cli", "fly", "--scenario", "paper", "--lockstep", "--json",
                   "--duration", repr(DURATION_S["paper"]), "--log", str(log), "--connect-timeout", "60", *bus]
            for sysid in ids:
                fly += ["--vehicle", f"{sysid}={HOSTS['a']}:{ports[sysid]}"]
            station = procs.start("station", ns["c"], fly, tmp_path / "station.out")
            status = None
            deadline = time.monotonic() + 240.0
            while station.poll() is None and time.monotonic() < deadline:
                if status is None or status.returncode != 0:
                    status = subprocess.run(["ip", "netns", "exec", ns["c"], sys.executable, "-m",
                                             "gcs_formation.cli", "status", "--once", *bus],
                                            cwd=ROOT, capture_output=True, text=True, timeout=60)
                time.sleep(0.5)
            assert station.poll() == 0, (tmp_path / "station.out").read_text()[-3000:]
        finally:
            procs.stop()
    out = (tmp_path / "station.out").read_text()
    summary = json.loads(out[out.index("{"):])
    assert summary["vehicles"], summary
    assert status is not None and status.returncode == 0, status.stderr
    reference = json.loads(REFERENCE.read_text())["paper"]["lockstep"]
    assert fingerprint(read_log(log).record) == reference
    for text in (out, (tmp_path / "plant.out").read_text(), (tmp_path / "wind.out").read_text()):
        assert "PRIVATE KEY" not in text
