"""`gcs-formation run`: every part of a SITL run as its own process, supervised.

    plants          `sitl-plant`, one process per vehicle (or N vehicles per process), MAVLink on
                    UDP 127.0.0.1:<free port> each; they fly the wind broadcast
    wind service    `gcs-formation wind`: the scenario's wind models over Zenoh
    ground station  `gcs-formation fly` with the operator bus: it flies, logs and prints the summary

Zenoh (embedded, the default): peers with explicit loopback endpoints, no scouting. The wind
service listens on a free TCP port, the plants and the station connect to it; the station listens
for operators on tcp/127.0.0.1:7448 when that port is free (so that `gcs-formation status` works
from another terminal without options), else on a free port. With a router every process is its
client instead and nobody listens.

Signing (`run --sign`, or `--signing-key-file SYSID=PATH` per vehicle): each plant gets its vehicles'
key files and the station all of them, as paths; `--sign` writes fresh keys into a private temporary
directory (`fresh_keys`) that is deleted when the run ends. No key is ever on a command line.

The launcher shows progress from the station's progress lines, relays the station's summary, and
stops every child it started: at the end, on Ctrl-C or SIGTERM, or as soon as one of them fails (it
then raises `LaunchError` naming the child and its last words). On Linux each child also gets
SIGTERM from the kernel if the launcher itself dies (PR_SET_PDEATHSIG), so even a SIGKILLed `run`
leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shutil
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs_formation.bus.keys import STATION_ENDPOINT
from gcs_formation.run.ports import free_port, free_ports, port_free
from gcs_formation.run.supervisor import POLL_S, Child, LaunchError, Supervisor
from gcs_formation.scenario.model import Scenario
from gcs_formation.station.shard import shard_scenario
from mavlink_dialect.signing import write_key_file
from sitl_plant.bus.keys import DEFAULT_RUN_ID


def default_log_path(scenario: Scenario, directory: str | Path = "runs") -> Path:
    """runs/<scenario>-<local time>.mcap (seconds; a suffix if that name is taken)."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    d = Path(directory)
    path = d / f"{scenario.name}-{stamp}.mcap"
    n = 1
    while path.exists():
        n += 1
        path = d / f"{scenario.name}-{stamp}-{n}.mcap"
    return path


@dataclass
class RunPlan:
    """What `run` starts: command lines, so that the plan can be shown, tested and reused."""

    plants: list[Child]
    wind: Child
    station: Child
    addresses: dict[int, tuple[str, int]]
    run_id: str
    station_endpoint: str | None
    """Where operators connect (embedded mode); None with a router."""
    router: str | None
    log: Path | None
    plant_config: str = ""
    """A TOML document given to every plant with --config (written out when the run starts), or ""."""
    shards: list[Child] = field(default_factory=list)
    """`--gcs-shards N`: the ground-station shards 1..N-1 (`station` is shard 0, which flies the leader)."""

    @property
    def children(self) -> list[Child]:
        return [*self.plants, self.wind, self.station, *self.shards]


def plan_run(scenario_arg: str, scenario: Scenario, *, lockstep: bool = True, estimation: bool = True,
             log: str | Path | None = None, frame: str | None = None, duration_s: float | None = None,
             command: str | None = None,
             vehicles_per_plant: int = 1, router: str | None = None, station_listen: str | None = None,
             run_id: str = DEFAULT_RUN_ID, connect_timeout_s: float = 60.0, cores: int | None = None,
             scenario_options: Sequence[str] = (), gcs_shards: int = 1,
             signing_keys: Mapping[int, Path] | None = None, bus_certs: Path | None = None,
             rt_priority: int | None = None) -> RunPlan:
    """Ports, processes and their command lines for one run of `scenario` (`scenario_arg`: the name or
    path the children load it from, with `scenario_options`, e.g. a generated formation; `cores`:
    os.cpu_count() unless given; `gcs_shards`: ground-station processes, each flying its share of the
    followers, shard 0 the leader too; every plant process hosts the vehicles of one shard only;
    `signing_keys`: a key file per vehicle, or none, for MAVLink 2 signing: each plant gets its vehicles'
    and the station all of them, as paths, never as keys; `rt_priority`: real time, the plants' control
    loops under SCHED_FIFO at this priority and the stations' one above, so that a station that wakes
    for its period takes the core from a plant)."""
    if gcs_shards < 1:
        raise ValueError(f"--gcs-shards must be >= 1, got {gcs_shards}")
    if vehicles_per_plant < 1:
        raise ValueError(f"vehicles per plant must be >= 1, got {vehicles_per_plant}")
    keys = {sysid: Path(path).resolve() for sysid, path in (signing_keys or {}).items()}
    if keys and set(keys) != {v.sysid for v in scenario.vehicles}:
        raise ValueError("signing: a key file for every vehicle, or none")
    if any("," in str(path) for path in keys.values()):
        raise ValueError("signing: a key file's path must not contain ',' (a plant's --vehicle option)")
    py = sys.executable
    proto = "tls" if bus_certs is not None else "tcp"
    secure = ["--bus-certs", str(bus_certs)] if bus_certs is not None else []
    if router is not None:
        plant_bus = station_bus = wind_bus = ["--zenoh-router", router, "--run-id", run_id, *secure]
        station_ep = None
    else:
        wind_ep = f"{proto}/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        default_port = int(STATION_ENDPOINT.rsplit(":", 1)[1])
        station_ep = station_listen or (STATION_ENDPOINT.replace("tcp/", f"{proto}/") if port_free(default_port)
                                        else f"{proto}/127.0.0.1:{free_port(socket.SOCK_STREAM)}")
        wind_bus = ["--zenoh-listen", wind_ep, "--run-id", run_id, *secure]
        plant_bus = ["--zenoh-connect", wind_ep, "--run-id", run_id, *secure]
        station_bus = ["--zenoh-listen", station_ep, "--zenoh-connect", wind_ep, "--run-id", run_id, *secure]
    ports = free_ports(len(scenario.vehicles))
    addresses = {v.sysid: ("127.0.0.1", port) for v, port in zip(scenario.vehicles, ports, strict=True)}
    # A plant process resets all its vehicles on any one's SIM_RESET: each shard has its own processes.
    groups = []
    for s in range(gcs_shards):
        ids = [v.sysid for v in shard_scenario(scenario, s, gcs_shards).vehicles if s == 0 or v.role != "leader"]
        groups += [ids[i:i + vehicles_per_plant] for i in range(0, len(ids), vehicles_per_plant)]
    plants = []
    for group in groups:
        args = [py, "-m", "sitl_plant.cli", "--exit-with-parent", "--listen", f"127.0.0.1:{addresses[group[0]][1]}",
                "--sysid", str(group[0]), "--physics-dt", repr(scenario.physics_dt_s),
                "--control-period", repr(scenario.control_period_s), *plant_bus]
        for sysid in group[1:]:
            own_key = f",signing_key_file={keys[sysid]}" if keys else ""
            args += ["--vehicle", f"sysid={sysid},port={addresses[sysid][1]}{own_key}"]
        if keys:
            args += ["--signing-key-file", str(keys[group[0]])]
        if lockstep:
            args.append("--lockstep")
        if rt_priority is not None:
            args += ["--rt-priority", str(rt_priority)]
        ids = ", ".join(map(str, group))
        plants.append(Child(f"plant (system id{'s' if len(group) > 1 else ''} {ids})", args))
    wind = Child("wind service", [py, "-m", "gcs_formation.cli", "wind", "--exit-with-parent", "--scenario",
                                  scenario_arg, *scenario_options, *wind_bus])
    station = [py, "-m", "gcs_formation.cli", "fly", "--exit-with-parent", "--scenario", scenario_arg,
               *scenario_options, "--json", "--progress", "--connect-timeout", repr(connect_timeout_s), *station_bus]
    if lockstep:
        station.append("--lockstep")
    if rt_priority is not None:
        station += ["--rt-priority", str(rt_priority + 1)]
    if not estimation:
        station.append("--no-estimation")
    if frame:
        station += ["--frame", frame]
    if command:
        station += ["--command", command]
    if duration_s is not None:
        station += ["--duration", repr(duration_s)]
    if log is not None:
        station += ["--log", str(log)]
    for sysid, (host, port) in addresses.items():
        station += ["--vehicle", f"{sysid}={host}:{port}"]
    for sysid, path in keys.items():
        station += ["--signing-key-file", f"{sysid}={path}"]
    # Lockstep: polling without blocking saves a wake-up per hop while every process has a core to
    # itself; with more processes than cores the plants' spinning takes the CPU from the work (the paper
    # on 2 cores: 3 plant processes fly 1.5x faster when the plants block and the station alone spins).
    spin_plants = len(plants) + gcs_shards <= (cores or os.cpu_count() or 1)
    shards = []
    if gcs_shards > 1:
        station += ["--shards", str(gcs_shards), "--shard", "0"]
        # Shard 0 listens where operators connect: the other shards take the leader's state from there.
        shard_bus = (["--zenoh-router", router, "--run-id", run_id, *secure] if router is not None else
                     ["--zenoh-connect", station_ep, "--zenoh-connect", wind_ep, "--run-id", run_id, *secure])
        for s in range(1, gcs_shards):
            args = [a for a in station if a != "--progress"]
            args = _replace_bus(args, station_bus, shard_bus)
            args[args.index("--shard") + 1] = str(s)
            if log is not None:
                args[args.index("--log") + 1] = str(shard_log(Path(log), s))
            shards.append(Child(f"ground station shard {s}", args, capture_stdout=True))
    return RunPlan(plants, wind, Child("ground station", station, capture_stdout=True), addresses, run_id,
                   station_ep, router, Path(log) if log is not None else None,
                   plant_config="" if spin_plants or not lockstep else "lockstep_spin_s = 0.0\n", shards=shards)


@contextlib.contextmanager
def fresh_keys(sysids: Sequence[int]) -> Iterator[dict[int, Path]]:
    """A new MAVLink 2 signing key per vehicle for one run: files of mode 0600 in a private directory
    (mode 0700) of the temporary directory, all deleted on leaving (also on an error or Ctrl-C)."""
    directory = Path(tempfile.mkdtemp(prefix="skein-keys-"))  # mkdtemp: mode 0700, only we can list it
    try:
        keys = {}
        for sysid in sysids:
            keys[sysid] = directory / f"sysid{sysid}.key"
            write_key_file(keys[sysid])  # mode 0600
        yield keys
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def shard_log(log: Path, shard: int) -> Path:
    """The log of ground-station shard `shard` > 0 of a run logging to `log`: <stem>-shard<k>.mcap."""
    return log.with_name(f"{log.stem}-shard{shard}{log.suffix}")


def _replace_bus(args: list[str], old: list[str], new: list[str]) -> list[str]:
    i = next(i for i in range(len(args)) if args[i:i + len(old)] == old)
    return [*args[:i], *new, *args[i + len(old):]]


def merge_summaries(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """One summary of a sharded run: shard 0's (the leader and its followers), with every other
    shard's followers added, in system-id order, and the slowest shard's wall time."""
    out = dict(summaries[0])
    vehicles = list(out["vehicles"])
    for other in summaries[1:]:
        vehicles += [v for v in other["vehicles"] if v["role"] != "leader"]
    out["vehicles"] = sorted(vehicles, key=lambda v: (v["role"] != "leader", v["sysid"]))
    out["wall_time_s"] = max(s["wall_time_s"] for s in summaries)
    out["scenario"] = out["scenario"].rsplit("-shard", 1)[0]
    if len(summaries) > 1:
        out["shards"] = [{k: s[k] for k in ("scenario", "sim_time_s", "wall_time_s") if k in s}
                         | ({"realtime": s["realtime"]} if "realtime" in s else {}) for s in summaries]
    return out


def run(plan: RunPlan, progress: Callable[[dict[str, Any]], None] | None = None, timeout_s: float | None = None,
        on_started: Callable[[list[Child]], None] | None = None) -> dict[str, Any]:
    """Start the plan, wait for the station's summary, stop everything. Returns the summary.

    LaunchError when a child fails (named, with its last words) or the run outlasts timeout_s;
    KeyboardInterrupt passes through, after every child is stopped."""
    sup = Supervisor()
    station = plan.station

    def on_line(line: str) -> None:
        if progress is not None and line.startswith("{"):
            with contextlib.suppress(ValueError):
                progress(json.loads(line))

    station.on_line = on_line
    tmp = tempfile.TemporaryDirectory(prefix="skein-run-")
    plant_extra: list[str] = []
    if plan.plant_config:
        config = Path(tmp.name) / "plant.toml"
        config.write_text(plan.plant_config)
        plant_extra = ["--config", str(config)]
    try:
        # The wind service first: lockstep plants wait for its models when the station resets them.
        sup.start(plan.wind)
        for p in plan.plants:
            sup.start(p, plant_extra)
        stations = [station, *plan.shards]
        for st in stations:
            sup.start(st)
        if on_started is not None:
            on_started(sup.children)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            # First the others: a dead plant also makes a station fail soon after.
            bad = next((c for c in sup.children if c not in stations and c.proc is not None
                        and c.proc.poll() is not None), None)
            if bad is not None:
                raise LaunchError(f"{bad.name} {bad.exit_reason()}: {bad.last_words()}")
            failed = next((st for st in stations if st.proc is not None and st.proc.poll() not in (None, 0)), None)
            if failed is not None:
                raise LaunchError(f"{failed.name} {failed.exit_reason()}: {failed.last_words()}")
            if all(st.proc is not None and st.proc.poll() is not None for st in stations):
                break
            if deadline is not None and time.monotonic() > deadline:
                raise LaunchError(f"the run did not finish within {timeout_s:g} s")
            time.sleep(POLL_S)
        summaries = []
        for st in stations:
            for t in st.readers:
                t.join(5.0)
            try:
                summaries.append(json.loads("\n".join(st.stdout_lines)))
            except ValueError:
                raise LaunchError(f"{st.name} printed no summary: {st.last_words()}") from None
        return merge_summaries(summaries)
    finally:
        sup.stop_all()
        tmp.cleanup()
