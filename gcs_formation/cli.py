"""`gcs-formation`: the operator's command line.

    gcs-formation simulate --scenario paper [--no-estimation] [--frame full|yaw] [--json]
    gcs-formation fly --scenario paper [--lockstep] [--vehicle SYSID=HOST:PORT ...] [--json]

Errors are one line on stderr and a non-zero exit (2: bad input, 1: the flight failed), never a
traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from gcs_formation.scenario import Scenario, ScenarioError, _parse_address, load_scenario


def _load(args: argparse.Namespace) -> Scenario:
    scenario = load_scenario(args.scenario)
    if args.frame:
        scenario = scenario.with_frame(args.frame)
    for v in scenario.vehicles:
        for warning in v.gains.hosm_violations():
            print(f"gcs-formation: warning: system id {v.sysid}: {warning}", file=sys.stderr)
    return scenario


def _print_summary(summary: dict, as_json: bool) -> None:
    from gcs_formation.metrics import format_summary

    if as_json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary))


def cmd_simulate(args: argparse.Namespace) -> int:
    from gcs_formation.metrics import summarize
    from gcs_formation.simulate import simulate

    scenario = _load(args)
    rec, wall = simulate(scenario, estimation=not args.no_estimation, duration_s=args.duration)
    _print_summary(summarize(rec, scenario.name, wall, scenario.metrics_from_s), args.json)
    return 0


def cmd_fly(args: argparse.Namespace) -> int:
    from gcs_formation.control.formation_controller import FormationController
    from gcs_formation.metrics import summarize
    from gcs_formation.station import Station

    scenario = _load(args)
    addresses: dict[int, tuple[str, int]] = {}
    for v in scenario.vehicles:
        if v.address is not None:
            addresses[v.sysid] = _parse_address(v.address, f"vehicles sysid {v.sysid} address")
    for item in args.vehicle or []:
        sysid_s, _, addr = item.partition("=")
        if not sysid_s.isdigit() or not addr:
            raise ScenarioError(f"--vehicle {item!r}: expected SYSID=HOST:PORT")
        addresses[int(sysid_s)] = _parse_address(addr, f"--vehicle {item}")
    missing = [v.sysid for v in scenario.vehicles if v.sysid not in addresses]
    if missing:
        raise ScenarioError(f"no address for system id {', '.join(map(str, missing))} "
                            "(give vehicles.address in the scenario or --vehicle SYSID=HOST:PORT)")

    def log(msg: str) -> None:
        if not args.json:
            print(msg, file=sys.stderr)

    station = Station(scenario, addresses, log=log)
    try:
        station.connect(args.connect_timeout)
        station.configure()
        station.arm(True)
        log("armed: flying " + ("in lockstep" if args.lockstep else "in real time"))
        ctrl = FormationController(scenario, estimation=not args.no_estimation)
        wall0 = time.perf_counter()
        duration = scenario.duration_s if args.duration is None else args.duration
        rec = station.fly(ctrl, lockstep=args.lockstep, duration_s=duration)
        wall = time.perf_counter() - wall0
    finally:
        station.close()
    _print_summary(summarize(rec, scenario.name, wall, scenario.metrics_from_s), args.json)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gcs-formation", description="Skein ground station: leader-follower "
                                 "formation flight of quadrotors (backstepping + HOSM estimators).")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--scenario", default="paper", help="built-in name (paper, paper-yaw, swarm21) or a TOML path")
        p.add_argument("--no-estimation", action="store_true", help="fly without the HOSM estimators")
        p.add_argument("--frame", choices=("full", "yaw"), help="override the scenario's formation frame")
        p.add_argument("--duration", type=float, help="override the scenario's duration (s)")
        p.add_argument("--json", action="store_true", help="print one JSON summary object on stdout")

    p = sub.add_parser("simulate", help="plant and controller in one process, as fast as possible")
    common(p)
    p.set_defaults(func=cmd_simulate)
    p = sub.add_parser("fly", help="fly running sitl-plant vehicles over MAVLink/UDP")
    common(p)
    p.add_argument("--lockstep", action="store_true", help="advance the plants one control period per command")
    p.add_argument("--vehicle", action="append", metavar="SYSID=HOST:PORT", help="a vehicle's address")
    p.add_argument("--connect-timeout", type=float, default=5.0, help="seconds to wait for heartbeats")
    p.set_defaults(func=cmd_fly)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.duration is not None and not args.duration > 0:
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
    except Exception as exc:
        from gcs_formation.station import StationError

        kind = "error" if isinstance(exc, StationError) else f"internal error ({type(exc).__name__})"
        print(f"gcs-formation: {kind}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
