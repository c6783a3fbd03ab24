"""Subcommands of the one-command SITL run and of the operator's bus: `run`, `wind`, `router`,
`trajectory publish`, `formation set`, `status`, `land`, `hold`, `resume`.

    gcs-formation run --scenario paper [--no-estimation] [--lockstep|--realtime] [--log FILE | --no-log]
                      [--json] [--vehicles-per-plant N] [--run-id RUN] [--zenoh-router tcp/HOST:PORT]
                      [--sign | --signing-key-file SYSID=PATH ...]
    gcs-formation wind --scenario paper [--run-id RUN] [--zenoh-listen EP | --zenoh-router EP]
    gcs-formation router [--listen tcp/127.0.0.1:7446]
    gcs-formation status [--once | --count N] [--json]
    gcs-formation land [--wait] | hold | resume
    gcs-formation trajectory publish FILE [--time-base sim|applied] [--broadcast]
    gcs-formation formation set FILE [--time-base sim|applied] [--broadcast]

The operator commands connect to tcp/127.0.0.1:7448 (where a station listens by default) unless
given --zenoh-connect or --zenoh-router, and talk to run id `default` unless given --run-id.
Exit codes: 0 done, 1 refused by the station or failed, 2 bad input, 3 no station answered.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as _dt
import json
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from gcs_formation.cli.common import print_summary, scenario_from_args
from sitl_plant.bus.session import add_zenoh_arguments

NO_ANSWER = 3


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _on_sigterm_interrupt() -> None:
    """SIGTERM unwinds like Ctrl-C (so that clean-up code runs), and Ctrl-C is Ctrl-C even in a process
    that inherited SIGINT ignored (Python then keeps ignoring it: two CI runs' `run` under a test worker
    never stopped on its SIGINT)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, _raise_interrupt)


def _operator_config(args: argparse.Namespace) -> Any:
    from gcs_formation.bus.keys import STATION_ENDPOINT
    from gcs_formation.bus.security import ground_acl
    from sitl_plant.bus.session import config_from_args

    return config_from_args(args, connect=[STATION_ENDPOINT], role="operator", acl=ground_acl,
                            prog="gcs-formation")


def _err(cmd: str, msg: str) -> None:
    print(f"gcs-formation {cmd}: {msg}", file=sys.stderr)


# --- run ---------------------------------------------------------------------------------------------


def cmd_run(args: argparse.Namespace) -> int:
    from sitl_plant.bus.keys import check_run_id
    from sitl_plant.bus.session import zenoh_config

    scenario = scenario_from_args(args)  # validated here, once: the children load the same file
    check_run_id(args.run_id)
    if args.zenoh_router is not None:
        zenoh_config(router=args.zenoh_router)  # bad endpoints are bad input, before anything starts
    if args.zenoh_listen is not None:
        zenoh_config(listen=[args.zenoh_listen])
    if args.gcs_shards != 1:
        from gcs_formation.station.shard import shard_scenario

        shard_scenario(scenario, 0, args.gcs_shards)  # ScenarioError (one line) if it cannot be split
    if args.rt_priority is not None:
        from sitl_plant.common.priority import MAX_PRIORITY, MIN_PRIORITY

        if not args.realtime:
            _err("run", "error: --rt-priority: for real-time runs only (--realtime; lockstep keeps no deadline)")
            return 2
        if not MIN_PRIORITY <= args.rt_priority < MAX_PRIORITY:
            _err("run", f"error: --rt-priority: must be {MIN_PRIORITY}..{MAX_PRIORITY - 1} (the station gets one "
                        f"more), got {args.rt_priority}")
            return 2
    if args.vehicles_per_plant is not None and args.vehicles_per_plant < 1:
        _err("run", f"error: --vehicles-per-plant must be >= 1, got {args.vehicles_per_plant}")
        return 2
    signing = _run_signing_keys(args, scenario)
    with contextlib.ExitStack() as stack:
        _on_sigterm_interrupt()  # from here on a SIGTERM unwinds, and fresh keys are deleted
        if args.secure:  # a temporary authority, deleted when the run is over (error, Ctrl-C, SIGTERM too)
            from gcs_formation.bus.security import temporary_authority

            args.bus_certs = stack.enter_context(temporary_authority())
        elif args.bus_certs is not None:
            from sitl_plant.bus.tls import load_tls

            for role in ("station", "plant", "wind"):
                load_tls(args.bus_certs, role)  # bad input before anything starts
            args.bus_certs = Path(args.bus_certs).resolve()
        if args.sign or args.secure:
            from gcs_formation.run.launcher import fresh_keys

            keys = stack.enter_context(fresh_keys([v.sysid for v in scenario.vehicles]))  # deleted at the end
            return _run(args, scenario, keys, fresh=True)
        return _run(args, scenario, signing, fresh=False)


def _run_signing_keys(args: argparse.Namespace, scenario: Any) -> dict[int, Path]:
    """`run --signing-key-file SYSID=PATH ...`: a valid key file for every vehicle (or no option at all).
    Bad input raises KeyFileError or ScenarioError: one line, never the key."""
    from gcs_formation.scenario.model import ScenarioError
    from mavlink_dialect.signing import parse_key_spec

    keys: dict[int, Path] = {}
    for spec in args.signing_key_file or []:
        sysid, _ = parse_key_spec(spec, "--signing-key-file")  # the key is checked, then forgotten
        if sysid not in {v.sysid for v in scenario.vehicles}:
            raise ScenarioError(f"--signing-key-file: system id {sysid} is not a vehicle of the scenario")
        if sysid in keys:
            raise ScenarioError(f"--signing-key-file: system id {sysid} given twice")
        path = Path(spec.partition("=")[2]).resolve()
        if "," in str(path):
            raise ScenarioError(f"--signing-key-file: {path}: a key file's path must not contain ','")
        keys[sysid] = path
    missing = [v.sysid for v in scenario.vehicles if keys and v.sysid not in keys]
    if missing:
        raise ScenarioError(f"--signing-key-file: no key for system id {', '.join(map(str, missing))} "
                            "(give one per vehicle, or use --sign)")
    return keys


def _run(args: argparse.Namespace, scenario: Any, signing: dict[int, Path], fresh: bool) -> int:
    """The rest of `run`, once its input is valid (and the keys, if any, are on disk)."""
    from gcs_formation.run.launcher import default_log_path, plan_run, run
    from gcs_formation.run.progress import ProgressBar
    from gcs_formation.run.supervisor import LaunchError
    from gcs_formation.scenario.parse import formation_arguments
    from mavlink_dialect.signing import key_id, load_key

    log = None if args.no_log else (args.log or default_log_path(scenario))
    if log is not None:
        Path(log).parent.mkdir(parents=True, exist_ok=True)
    lockstep = not args.realtime
    plan = plan_run(args.scenario, scenario, lockstep=lockstep, estimation=not args.no_estimation, log=log,
                    frame=args.frame, command=args.command_level, duration_s=args.duration,
                    vehicles_per_plant=args.vehicles_per_plant or 1,
                    router=args.zenoh_router, station_listen=args.zenoh_listen, run_id=args.run_id,
                    scenario_options=formation_arguments(args), gcs_shards=args.gcs_shards, signing_keys=signing,
                    bus_certs=args.bus_certs, rt_priority=args.rt_priority)
    duration = scenario.duration_s if args.duration is None else args.duration
    bar = None if args.json else ProgressBar(duration, scenario.metrics_from_s)

    def started(children: list[Any]) -> None:
        if args.json:
            return
        procs = ", ".join(f"{c.name} [pid {c.pid}]" for c in children)
        mode = "lockstep" if lockstep else "real time"
        print(f"run {plan.run_id!r} ({scenario.name}, {mode}): {procs}", file=sys.stderr)
        where = (f"--zenoh-router {plan.router}" if plan.router else
                 "" if plan.station_endpoint in ("tcp/127.0.0.1:7448", "tls/127.0.0.1:7448")
                 else f"--zenoh-connect {plan.station_endpoint}")
        rid = "" if plan.run_id == "default" else f" --run-id {plan.run_id}"
        if args.bus_certs is not None:
            rid += f" --bus-certs {args.bus_certs}"
        print(f"operator bus: gcs-formation status|hold|resume|land {where}{rid}".rstrip(), file=sys.stderr)
        if signing:  # key ids only: a key is never shown
            ids = ", ".join(f"system id {sysid} key id {key_id(load_key(path))}" for sysid, path in signing.items())
            how = "fresh keys, deleted at the end of the run" if fresh else "from --signing-key-file"
            print(f"signed links (MAVLink 2): {ids} ({how})", file=sys.stderr)

    _on_sigterm_interrupt()
    try:
        summary = run(plan, progress=bar, timeout_s=args.timeout, on_started=started)
    except LaunchError as exc:
        if bar is not None:
            bar.close()
        _err("run", f"error: {exc}; every process it started is stopped")
        return 1
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        _err("run", "interrupted; every process it started is stopped")
        return 130
    if bar is not None:
        bar.close()
    print_summary(summary, args.json)
    if log is not None and not args.json:
        print(f"log: {log}  (gcs-formation review {log})", file=sys.stderr)
    return 0


# --- wind service --------------------------------------------------------------------------


def cmd_wind(args: argparse.Namespace) -> int:
    from gcs_formation.bus.wind_service import serve

    return serve(args)


# --- operator commands ---------------------------------------------------------------------------------


def _send(args: argparse.Namespace, command: str, update: Any = None) -> int:
    from gcs_formation.bus.operator import send_command
    from sitl_plant.bus.envelope import BusTimeoutError

    try:
        reply = send_command(args.run_id, command, update, timeout_s=args.timeout, config=_operator_config(args))
    except BusTimeoutError as exc:
        _err(command, f"no answer: {exc}")
        return NO_ANSWER
    if not reply.ok:
        _err(command, f"refused: {reply.reason}")
        return 1
    print(f"{command}: ok{': ' + reply.reason if reply.reason else ''}")
    return 0


def cmd_command(args: argparse.Namespace) -> int:
    if args.op != "land" or not args.wait:
        return _send(args, args.op)
    from gcs_formation.bus.operator import send_command, watch_status
    from sitl_plant.bus.envelope import BusTimeoutError
    from sitl_plant.bus.session import open_session

    session = open_session(_operator_config(args))
    try:
        # Watch first, so that the station's last status (landed) cannot pass before we listen.
        statuses = watch_status(args.run_id, session=session, idle_timeout_s=args.timeout)
        try:
            first = next(statuses)
            reply = send_command(args.run_id, "land", timeout_s=args.timeout, session=session)
        except BusTimeoutError as exc:
            _err("land", f"no answer: {exc}")
            return NO_ANSWER
        if not reply.ok:
            _err("land", f"refused: {reply.reason}")
            return 1
        print(f"land: ok{': ' + reply.reason if reply.reason else ''}", flush=True)
        try:
            status = first
            while status["state"] != "landed":
                status = next(statuses)
        except (BusTimeoutError, StopIteration):
            _err("land", f"the station stopped publishing its status in state {status['state']!r}")
            return 1
        armed = [v["sysid"] for v in status["vehicles"] if v["armed"]]
        if armed:
            _err("land", f"landed, but system id {', '.join(map(str, armed))} still armed")
            return 1
        print(f"landed at t = {status['t_s']:.3f} s: every vehicle disarmed")
        statuses.close()
        return 0
    finally:
        session.close()


def cmd_update(args: argparse.Namespace) -> int:
    from gcs_formation.bus.operator import publish_offsets, publish_trajectory
    from gcs_formation.bus.payloads import load_offsets, load_trajectory
    from sitl_plant.bus.envelope import BusTimeoutError

    is_traj = args.command == "trajectory"
    update = load_trajectory(args.file) if is_traj else load_offsets(args.file)
    if args.time_base is not None:
        update = dataclasses.replace(update, time_base=args.time_base)
    if not args.broadcast:
        return _send(args, update.KIND, update)
    publish = publish_trajectory if is_traj else publish_offsets
    try:
        publish(update, args.run_id, timeout_s=args.timeout, config=_operator_config(args))
    except BusTimeoutError as exc:
        _err(f"{args.command} {args.action}", f"no answer: {exc}")
        return NO_ANSWER
    print(f"{update.KIND}: broadcast (unacknowledged)")
    return 0


def format_status(s: dict[str, Any], run_id: str) -> str:
    """A human table of one `skein.status` payload."""
    wall = s.get("wall_time_s")
    when = _dt.datetime.fromtimestamp(wall).strftime("%H:%M:%S") if isinstance(wall, int | float) else "-"
    lines = [f"run {run_id}  t = {s['t_s']:.3f} s  state {s['state']}  (at {when})",
             f"{'sysid':>5} {'role':<8} {'link':<4} {'armed':<5} {'mode':<9} {'x (m)':>8} {'y (m)':>8} {'z (m)':>8} "
             f"{'formation error (cm)':>21}"]
    for v in s["vehicles"]:
        err = v["formation_error_m"]
        x, y, z = v["pos_enu_m"]
        lines.append(f"{v['sysid']:>5} {v.get('role', '-'):<8} {'ok' if v['link_ok'] else 'LOST':<4} "
                     f"{'yes' if v['armed'] else 'no':<5} {v['mode']:<9} {x:8.3f} {y:8.3f} {z:8.3f} "
                     f"{'-' if err is None else f'{100 * err:.2f}':>21}")
    return "\n".join(lines)


def cmd_status(args: argparse.Namespace) -> int:
    from gcs_formation.bus.operator import watch_status
    from sitl_plant.bus.envelope import BusTimeoutError

    count = 1 if args.once else args.count
    live = count is None and sys.stdout.isatty() and not args.json
    last: dict[str, Any] | None = None
    try:
        for s in watch_status(args.run_id, count=count, idle_timeout_s=args.timeout, config=_operator_config(args),
                              report=lambda msg: _err("status", msg)):
            last = s
            if args.json:
                print(json.dumps(s), flush=True)
            else:
                text = format_status(s, args.run_id)
                print(("\x1b[H\x1b[J" + text) if live else text + "\n", flush=True)
    except BusTimeoutError as exc:
        if last is None:
            _err("status", f"no answer: {exc}")
            return NO_ANSWER
        # A station that has landed and exited stops publishing: that is the normal end of a watch.
        if last["state"] == "landed":
            return 0
        _err("status", f"the station went silent in state {last['state']!r}: {exc}")
        return 1
    return 0


# --- the parser ----------------------------------------------------------------------------------------


def add_commands(sub: argparse._SubParsersAction, common: Callable[[argparse.ArgumentParser], None]) -> None:
    """Register this module's subcommands on the `gcs-formation` parser."""
    p = sub.add_parser("run", help="the whole SITL run in one command: plants, wind service, ground station",
                       description="Start one plant process per vehicle (or N per process), the wind service and "
                                   "the ground station on loopback, fly the scenario, log it, print the summary, "
                                   "and stop every process it started (also on Ctrl-C or when one fails).")
    common(p)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true", help="advance the plants one control period per command "
                                                               "(the default)")
    mode.add_argument("--realtime", action="store_true", help="fly in real time instead")
    p.add_argument("--no-log", action="store_true",
                   help="write no log (default: --log FILE, or runs/<scenario>-<time>.mcap)")
    p.add_argument("--rt-priority", type=int, metavar="N",
                   help="with --realtime: the plants' control loops under SCHED_FIFO at priority N, the station's "
                        "at N + 1 (root or CAP_SYS_NICE; docs/reliability.md)")
    p.add_argument("--vehicles-per-plant", type=int, metavar="N", help="vehicles hosted by each plant process "
                                                                       "(default 1: one process per vehicle)")
    p.add_argument("--timeout", type=float, metavar="S", help="stop the run if it lasts longer than S (wall)")
    sign = p.add_mutually_exclusive_group()
    sign.add_argument("--sign", action="store_true",
                      help="MAVLink 2 signing on every link, with a fresh key per vehicle (in a private temporary "
                           "directory, deleted at the end)")
    sign.add_argument("--signing-key-file", action="append", metavar="SYSID=PATH",
                      help="MAVLink 2 signing with this vehicle's key file (repeatable: one per vehicle)")
    sign.add_argument("--secure", action="store_true",
                      help="a secure bus (a temporary authority and a certificate per role: TLS, mutual "
                           "authentication, access control by role) and MAVLink 2 signing with fresh keys; all "
                           "deleted at the end")
    p.add_argument("--gcs-shards", type=int, default=1, metavar="N",
                   help="N ground-station processes, each flying its share of the followers (shard 0 the leader "
                        "too, shared with the others over Zenoh); default 1")
    g = p.add_argument_group("Zenoh bus (embedded by default: peers on loopback, explicit endpoints)")
    g.add_argument("--run-id", default="default", help="the run's key prefix skein/RUN/ (default: default)")
    g.add_argument("--zenoh-router", metavar="tcp/HOST:PORT", help="every process a client of this router instead")
    g.add_argument("--bus-certs", metavar="DIR", help="a secure bus with these certificates (gcs-formation keys DIR)")
    g.add_argument("--zenoh-listen", metavar="tcp/HOST:PORT",
                   help="where the station listens for operators (default tcp/127.0.0.1:7448 if free, else a free "
                        "port)")
    p.set_defaults(func=cmd_run)

    from gcs_formation.bus.wind_service import add_arguments as wind_arguments

    p = sub.add_parser("wind", help="broadcast the scenario's wind models over Zenoh (the wind service)")
    wind_arguments(p)
    p.set_defaults(func=cmd_wind)

    def bus_options(p: argparse.ArgumentParser, timeout: float = 5.0) -> None:
        add_zenoh_arguments(p)
        p.add_argument("--timeout", type=float, default=timeout, metavar="S",
                       help=f"seconds to wait for the station (default {timeout:g})")

    p = sub.add_parser("status", help="the running station's status: a live table")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--once", action="store_true", help="print one status and exit")
    group.add_argument("--count", type=int, metavar="N", help="print N statuses and exit")
    p.add_argument("--json", action="store_true", help="one JSON object (skein.status) per line")
    bus_options(p)
    p.set_defaults(func=cmd_status)

    for op, text in (("land", "land every vehicle, disarm, and end the flight"),
                     ("hold", "hold: the leader's reference and the offsets freeze where they are now"),
                     ("resume", "resume after a hold: the references continue, shifted by the hold's length")):
        p = sub.add_parser(op, help=text)
        if op == "land":
            p.add_argument("--wait", action="store_true", help="then wait until every vehicle has landed and is "
                                                               "disarmed")
        bus_options(p)
        p.set_defaults(func=cmd_command, op=op)

    for command, action, what, key in (("trajectory", "publish", "a new leader trajectory", "[trajectory] table"),
                                       ("formation", "set", "new follower offsets", "[[followers]] tables")):
        p = sub.add_parser(command, help=f"send {what} to the running station")
        acts = p.add_subparsers(dest="action", required=True)
        q = acts.add_parser(action, help=f"send {what} from a TOML file ({key}, or a whole scenario)")
        q.add_argument("file", metavar="FILE.toml")
        q.add_argument("--time-base", choices=("sim", "applied"),
                       help="override the file's: times on the simulated clock (sim), or from when it is applied")
        q.add_argument("--broadcast", action="store_true",
                       help="put it on the broadcast key, unacknowledged (default: a command the station answers)")
        bus_options(q)
        q.set_defaults(func=cmd_update)
