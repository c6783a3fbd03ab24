"""`gcs-formation`: the operator's command line.

    gcs-formation simulate --scenario paper [--no-estimation] [--controller NAME] [--frame full|yaw] [--json]
                           [--command wrench|attitude|rates] [--log FILE.mcap]
    gcs-formation fly --scenario paper [--lockstep] [--vehicle SYSID=HOST:PORT ...] [--json] [--log FILE.mcap]
                      [--signing-key-file SYSID=PATH ...]
                      [--bus] [--run-id RUN] [--zenoh-listen EP] [--zenoh-connect EP] [--zenoh-router EP]
    gcs-formation review FILE.mcap [FILE2.mcap ...] [--json] [--plots DIR] [--csv DIR]

Errors are one line on stderr and a non-zero exit (2: bad input, 1: the flight failed), never a
traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

from gcs_formation import interrupts
from gcs_formation.cli.common import print_summary, scenario_from_args
from gcs_formation.control.registry import DEFAULT_CONTROLLER, resolve_controller
from gcs_formation.control.setpoints import COMMANDS
from gcs_formation.scenario.model import CHECK as SCENARIO_CHECK
from gcs_formation.scenario.model import Scenario, ScenarioError
from gcs_formation.scenario.parse import add_formation_arguments
from sitl_plant.bus.session import add_zenoh_arguments


def _open_log(args: argparse.Namespace, scenario: Scenario, command: str,
              writer: Callable[..., Any] | None = None) -> contextlib.AbstractContextManager[Any]:
    """The run's MCAP log (`--log`), or nothing; leaving it on an error still closes the file properly.
    `writer`: what writes it (`log.writer.open_log`'s; default: in this process)."""
    if not args.log:
        return contextlib.nullcontext()
    from gcs_formation.log.writer import open_log

    spec = resolve_controller(scenario.controller, not args.no_estimation)
    if scenario.controller != DEFAULT_CONTROLLER:
        command = f"{command} --controller {spec.name}"
    if scenario.command != "wrench":
        command = f"{command} --command {scenario.command}"
    if getattr(args, "external_leader", None):  # in the log: the leader was flown by someone else
        command = f"{command} --external-leader {args.external_leader}"
    return open_log(args.log, scenario, spec.estimates, command, duration_s=args.duration, writer=writer)


def cmd_simulate(args: argparse.Namespace) -> int:
    from gcs_formation.log.metrics import summarize
    from gcs_formation.simulate import simulate

    scenario = scenario_from_args(args)
    # Ctrl-C does not cut a log write short (which would lose its chunk).
    with interrupts.installed(signal.SIGINT), _open_log(args, scenario, "simulate") as sink:
        rec, wall = simulate(scenario, estimation=not args.no_estimation, duration_s=args.duration, sink=sink)
        summary = summarize(rec, scenario.name, wall, scenario.metrics_from_s)
        if sink is not None:
            sink.finish(wall, summary)
    print_summary(summary, args.json)
    return 0


PARENT_GRACE_S = 3.0
"""`fly --exit-with-parent`: time to close the log after the supervisor died (its SIGTERM comes at once)."""


def cmd_fly(args: argparse.Namespace) -> int:
    from gcs_formation.formation_controller import FormationController
    from gcs_formation.log.metrics import Summary, summarize
    from gcs_formation.log.offload import LogProcess
    from gcs_formation.station.flight import Station
    from sitl_plant.common.lifecycle import watch_parent
    from sitl_plant.common.priority import PriorityError, check_priority, run_at_priority

    scenario = scenario_from_args(args)
    if args.shards != 1 or args.shard != 0:
        from gcs_formation.station.shard import shard_scenario

        scenario = shard_scenario(scenario, args.shard, args.shards)
    addresses: dict[int, tuple[str, int]] = {}
    for v in scenario.vehicles:
        if v.address is not None:
            addresses[v.sysid] = SCENARIO_CHECK.address(v.address, f"vehicles sysid {v.sysid} address")
    for item in args.vehicle or []:
        sysid_s, _, addr = item.partition("=")
        if not sysid_s.isdigit() or not addr:
            raise ScenarioError(f"--vehicle {item!r}: expected SYSID=HOST:PORT")
        addresses[int(sysid_s)] = SCENARIO_CHECK.address(addr, f"--vehicle {item}")
    external = None
    if args.external_leader is not None:
        if args.lockstep or args.shards != 1:
            raise ScenarioError("--external-leader: flies in real time with one station (not with --lockstep "
                                "or --shards)")
        external = SCENARIO_CHECK.address(args.external_leader, "--external-leader")
    missing = [v.sysid for v in scenario.vehicles if v.sysid not in addresses
               and not ((args.shard > 0 or external is not None) and v.role == "leader")]  # not flown here
    if missing:
        raise ScenarioError(f"no address for system id {', '.join(map(str, missing))} "
                            "(give vehicles.address in the scenario or --vehicle SYSID=HOST:PORT)")
    keys: dict[int, bytes] = {}
    for spec in args.signing_key_file or []:
        from mavlink_dialect.signing import parse_key_spec

        sysid, key = parse_key_spec(spec, "--signing-key-file")  # KeyFileError: one line, no key in it
        if sysid not in addresses:
            raise ScenarioError(f"--signing-key-file: system id {sysid} is not a vehicle of the scenario")
        keys[sysid] = key

    def log(msg: str) -> None:
        if not args.json:
            print(msg, file=sys.stderr)

    def progress(p: dict) -> None:  # for `run`: one JSON object per line on stderr
        print(json.dumps(p), file=sys.stderr, flush=True)

    if args.rt_priority is not None:
        check_priority(args.rt_priority)
        if args.lockstep:
            raise PriorityError("--rt-priority: for real-time flights only (lockstep keeps no deadline, and spins)")
    if args.exit_with_parent:
        watch_parent(PARENT_GRACE_S)
    # SIGTERM (`run` stopping its children) unwinds like Ctrl-C, so the log is closed, not cut; neither
    # cuts a log write short (which would lose its chunk). The log closes before the Zenoh sessions,
    # whose close can hang when their peers died too.
    with interrupts.installed(signal.SIGINT, signal.SIGTERM), contextlib.ExitStack() as stack:
        shard = _open_shard(args, scenario, stack)
        ops = _open_operations(args, scenario, stack) if args.shard == 0 else None
        if args.shards > 1 and args.shard == 0:
            shard["leader_pub"] = _leader_publisher(ops, args, stack)
        # Off the control loop: the log's JSON and compression, in a process of its own.
        sink = stack.enter_context(_open_log(args, scenario, "fly", writer=LogProcess))
        spin = {} if args.lockstep_spin is None else {"spin_s": args.lockstep_spin}
        station = Station(scenario, addresses, log=log, sink=sink, ops=ops, signing_keys=keys, **spin, **shard,
                          external_leader=external)
        stack.callback(station.close)
        if ops is not None:
            log(f"operator bus: run id {args.run_id!r}")
        for sysid, key in keys.items():  # in the log: which key, by its id, never the key
            from mavlink_dialect.signing import key_id

            station.note(f"signed link to system id {sysid} (key id {key_id(key)})", echo=False)
        # The controller first: once armed, a real-time vehicle's failsafe counts 0.5 s to the first command.
        ctrl = FormationController(scenario, estimation=not args.no_estimation)
        station.connect(args.connect_timeout)
        station.configure(max(5.0, args.connect_timeout))  # a loaded or far plant may answer slowly
        station.wait_for_leader()
        if "leader_pub" in shard:  # shard 0 of several: a state put before a shard listens never reaches it
            from gcs_formation.station.links import REMOTE_START_S

            station.state = "waiting for the shards"
            shard["leader_pub"].wait_for_shards(args.shards - 1, REMOTE_START_S)
        station.arm(True)
        log("armed: flying " + ("in lockstep" if args.lockstep else "in real time"))
        wall0 = time.perf_counter()
        duration = scenario.duration_s if args.duration is None else args.duration
        folded = Summary(scenario.metrics_from_s)  # a long flight's record is folded into it as it goes
        if args.rt_priority is not None:  # the flight's loop alone: what it started so far keeps its policy
            station.note(run_at_priority(args.rt_priority))
        rec = station.fly(ctrl, lockstep=args.lockstep, duration_s=duration,
                          progress=progress if args.progress else None, summary=folded)
        wall = time.perf_counter() - wall0
        summary = summarize(rec, scenario.name, wall, scenario.metrics_from_s, earlier=folded)
        if sink is not None:
            sink.finish(wall, summary)
    print_summary(summary, args.json)
    return 0


def _open_shard(args: argparse.Namespace, scenario: Scenario, stack: contextlib.ExitStack) -> dict[str, Any]:
    """`fly --shard I --shards N` (N > 1), for I > 0: the leader's state from shard 0 over Zenoh."""
    if args.shards == 1 or args.shard == 0:
        return {}
    from gcs_formation.bus.security import ground_acl
    from gcs_formation.station.shard import LeaderFeed
    from sitl_plant.bus.session import config_from_args, open_session

    session = open_session(config_from_args(args, role="station", acl=ground_acl, prog="gcs-formation fly"))
    stack.callback(session.close)
    feed = LeaderFeed(session, args.run_id, report=lambda s: print(f"gcs-formation: {s}", file=sys.stderr),
                      shard=args.shard)
    stack.callback(feed.close)
    return {"leader_feed": feed}


def _leader_publisher(ops: Any, args: argparse.Namespace, stack: contextlib.ExitStack) -> Any:
    """Shard 0 of several: the leader's state to the others, on the operator bus's session."""
    from gcs_formation.station.shard import LeaderPublisher

    if ops is None:
        raise ScenarioError("--shards: shard 0 needs the Zenoh bus (--bus or a --zenoh-* option)")
    pub = LeaderPublisher(ops.bus.session, args.run_id)
    stack.callback(pub.close)
    return pub


def _open_operations(args: argparse.Namespace, scenario: Scenario, stack: contextlib.ExitStack) -> Any:
    """The station's operator bus (`--bus` or any --zenoh-* endpoint), or None. It listens on
    tcp/127.0.0.1:7448 unless told otherwise, and watches the scenario's wind broadcast (for the log)."""
    from sitl_plant.bus.session import zenoh_requested

    if not (args.bus or zenoh_requested(args)):
        return None
    from gcs_formation.bus.keys import STATION_ENDPOINT
    from gcs_formation.bus.security import ground_acl
    from gcs_formation.station.ops import Operations
    from sitl_plant.bus.session import config_from_args

    ops = Operations.open(config_from_args(args, listen=[STATION_ENDPOINT], role="station", acl=ground_acl,
                                           prog="gcs-formation fly"), args.run_id,
                          wind_sysids=[v.sysid for v in scenario.vehicles])
    stack.callback(ops.close)
    return ops


def cmd_review(args: argparse.Namespace) -> int:
    from gcs_formation.log.review import review

    return review(args.logs, as_json=args.json, plots=args.plots, csv=args.csv, out=print,
                  warn=lambda msg: print(f"gcs-formation: warning: {msg}", file=sys.stderr))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gcs-formation", description="Skein ground station: leader-follower "
                                 "formation flight of quadrotors (backstepping + HOSM estimators).")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--scenario", default="paper", help="built-in name (paper, paper-yaw, swarm21) or a TOML path")
        p.add_argument("--no-estimation", action="store_true", help="fly without the HOSM estimators")
        p.add_argument("--frame", choices=("full", "yaw"), help="override the scenario's formation frame")
        p.add_argument("--command", dest="command_level", metavar="|".join(COMMANDS),
                       help="what the ground sends: the wrench (default), or an attitude or body-rate target "
                            "(SET_ATTITUDE_TARGET) that the vehicle's own inner loop flies")
        p.add_argument("--duration", type=float, help="override the scenario's duration (s)")
        p.add_argument("--json", action="store_true", help="print one JSON summary object on stdout")
        p.add_argument("--log", metavar="FILE.mcap", help="write the run, as it goes, into an MCAP log")
        add_formation_arguments(p)

    p = sub.add_parser("simulate", help="plant and controller in one process, as fast as possible")
    common(p)
    p.set_defaults(func=cmd_simulate)
    p = sub.add_parser("fly", help="fly running sitl-plant vehicles over MAVLink/UDP")
    common(p)
    p.add_argument("--lockstep", action="store_true", help="advance the plants one control period per command")
    p.add_argument("--vehicle", action="append", metavar="SYSID=HOST:PORT", help="a vehicle's address")
    p.add_argument("--connect-timeout", type=float, default=5.0, help="seconds to wait for heartbeats")
    p.add_argument("--signing-key-file", action="append", metavar="SYSID=PATH",
                   help="MAVLink 2 signing key of a vehicle (repeatable): sign to it, take only its signed telemetry")
    p.add_argument("--bus", action="store_true",
                   help="open the operator bus (Zenoh: status, commands, trajectory and offsets updates) on its "
                        "default endpoint; implied by any --zenoh-* option")
    p.add_argument("--progress", action="store_true", help="print progress as JSON lines on stderr (for `run`)")
    p.add_argument("--shards", type=int, default=1, metavar="N",
                   help="fly as one of N ground-station shards (the followers split round robin; see shard.py)")
    p.add_argument("--shard", type=int, default=0, metavar="I",
                   help="with --shards: this shard's index; 0 flies the leader and publishes its state over Zenoh")
    p.add_argument("--external-leader", metavar="HOST:PORT",
                   help="the leader is flown by someone else: fly only the followers, taking the leader's state "
                        "from its telemetry pushed to this address (e.g. sitl-plant --out, MAVProxy --out)")
    p.add_argument("--rt-priority", type=int, metavar="N",
                   help="real time: fly the control loop under SCHED_FIFO at priority N (1..99; root or CAP_SYS_NICE)")
    p.add_argument("--lockstep-spin", type=float, metavar="S",
                   help="lockstep: poll without blocking this long before sleeping (default 0.0005 s)")
    p.add_argument("--exit-with-parent", action="store_true",
                   help=f"exit at the latest {PARENT_GRACE_S:g} s after the process that started this one dies "
                        "(for supervisors such as `run`)")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_fly)
    p = sub.add_parser("review", help="summary, the paper's figures and CSV time series from MCAP logs")
    p.add_argument("logs", nargs="+", metavar="FILE.mcap", help="one log, or several to compare (overlaid)")
    p.add_argument("--json", action="store_true", help="print the JSON summary (a list of them for several logs)")
    p.add_argument("--plots", metavar="DIR", help="write the paper's figures (Figs. 3-9) as PNG into DIR")
    p.add_argument("--csv", metavar="DIR", help="write each vehicle's time series as CSV into DIR")
    p.set_defaults(func=cmd_review)
    # The run, bus and operator commands, and the studies, register their own subcommands.
    from gcs_formation.cli import bus as cli_bus
    from gcs_formation.cli import ops as cli_ops
    from gcs_formation.cli import study as cli_study

    cli_ops.add_commands(sub, common)
    cli_bus.add_commands(sub, common)
    cli_study.add_commands(sub, common)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "duration", None) is not None and not args.duration > 0:
        print("gcs-formation: error: --duration must be > 0", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"gcs-formation: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gcs-formation: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `... | head`: the reader has gone, which is no error of ours
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (the interpreter's final flush must not fail)
        return 0
    except Exception as exc:
        from gcs_formation.log.schemas import LogError
        from gcs_formation.station.links import StationError
        from mavlink_dialect.signing import KeyFileError
        from sitl_plant.bus.envelope import BusConfigError, BusError
        from sitl_plant.common.priority import PriorityError

        # A log that cannot be read or written, bad bus settings, a bad signing key file, a refused priority.
        if isinstance(exc, LogError | BusConfigError | KeyFileError | PriorityError):
            print(f"gcs-formation: error: {exc}", file=sys.stderr)
            return 2

        kind = "error" if isinstance(exc, StationError | BusError) else f"internal error ({type(exc).__name__})"
        print(f"gcs-formation: {kind}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
