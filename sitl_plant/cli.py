"""`sitl-plant`: run one plant process (one or more simulated quadrotors behind MAVLink/UDP).

    sitl-plant --listen 127.0.0.1:14560                 one nominal vehicle, sysid 1, real time
    sitl-plant --lockstep --listen 127.0.0.1:14560 --vehicle sysid=2,port=14561,x=0.5,y=0.5
    sitl-plant --config fleet.toml                      see sitl_plant/config.py for the schema
    sitl-plant --listen 127.0.0.1:14560 --signing-key-file vehicle1.key     MAVLink 2 signing on

Command-line values override the file's top-level keys; --listen/--vehicle vehicles are added to
the file's. --signing-key-file is the key of every vehicle that does not name its own
(`signing_key_file` in its [[vehicle]] table or --vehicle spec). Bad configuration: one line on
stderr naming the key, exit code 2. Keys are never printed: a key id (a hash) names them.
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import sys
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any, NoReturn

from mavlink_dialect.signing import key_file_warning, key_id
from sitl_plant.bus.session import add_zenoh_arguments, zenoh_requested
from sitl_plant.common.lifecycle import close_within, watch_parent
from sitl_plant.common.priority import PriorityError, run_at_priority
from sitl_plant.config import (
    MAX_LOSS_RATE,
    ConfigError,
    PlantConfig,
    config_from_dict,
    load_toml,
    parse_address,
    parse_vehicle_spec,
    signing_key_from,
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not usage + message
        self.exit(2, f"{self.prog}: error: {message}\n")


def _parser() -> _Parser:
    p = _Parser(prog="sitl-plant", description="Quadrotor SITL plant speaking MAVLink 2 over UDP.")
    p.add_argument("--config", metavar="FILE.toml", help="TOML configuration (schema in sitl_plant/config.py)")
    p.add_argument("--listen", metavar="HOST:PORT",
                   help="UDP address of a vehicle (default 127.0.0.1:14560 when no vehicle is configured; "
                        "port 0 = any free port)")
    p.add_argument("--sysid", type=int, metavar="N", help="system id of the --listen vehicle (default 1)")
    p.add_argument("--out", metavar="HOST:PORT", help="the --listen vehicle also pushes to this address")
    p.add_argument("--init", metavar="X,Y,Z[,YAW]", help="--listen vehicle's initial ENU position (m), yaw (rad)")
    p.add_argument("--mass-factor", type=float, metavar="F", help="--listen vehicle: true mass / nominal (paper: 1.05)")
    p.add_argument("--inertia-factor", type=float, metavar="F", help="--listen vehicle: true inertia / nominal")
    p.add_argument("--wind-speed", type=float, metavar="M_S", help="--listen vehicle: paper wind V_w0, m/s")
    p.add_argument("--wind-dir", type=float, metavar="RAD", help="--listen vehicle: paper wind beta0, rad (ENU)")
    p.add_argument("--command-timeout", type=float, metavar="S",
                   help="--listen vehicle: failsafe timeout, s (default 0.5)")
    p.add_argument("--vehicle", action="append", default=[], metavar="KEY=VAL,...",
                   help="another vehicle, e.g. sysid=2,port=14561,x=1,y=0.5,yaw=0,mass_factor=1.05,"
                        "wind_speed=5,wind_dir=5.5,out=HOST:PORT (repeatable)")
    p.add_argument("--lockstep", action="store_true", default=None,
                   help="advance only when every vehicle has answered its frame (see sitl_plant.server)")
    p.add_argument("--seed", type=int, metavar="N", help="wind noise seed")
    p.add_argument("--physics-dt", type=float, metavar="S", help="RK4 step, s (default 0.001)")
    p.add_argument("--control-period", type=float, metavar="S", help="control/telemetry period, s (default 0.002)")
    p.add_argument("--telemetry-rate", type=float, metavar="HZ",
                   help="real-time telemetry rate, Hz (default: every control period)")
    p.add_argument("--origin", metavar="LAT,LON,ALT",
                   help="geodetic origin of local (0,0,0): degrees, degrees, m AMSL (default PX4 SITL's home)")
    p.add_argument("--bind", metavar="HOST", help="default host of the vehicles (default 127.0.0.1)")
    p.add_argument("--signing-key-file", metavar="PATH",
                   help="MAVLink 2 signing: the key (64 hex characters; make one with python -m "
                        "mavlink_dialect.signing keygen PATH) of every vehicle without its own; telemetry is "
                        "signed, unsigned/wrongly signed/replayed frames are refused")
    p.add_argument("--loss-rate", type=float, metavar="P",
                   help=f"fault injection for tests: drop each datagram received and sent with probability P "
                        f"(0..{MAX_LOSS_RATE:g}, default 0)")
    p.add_argument("--loss-seed", type=int, metavar="N", help="seed of --loss-rate's generators (default 0)")
    p.add_argument("--rt-priority", type=int, metavar="N",
                   help="real time: run the control loop under SCHED_FIFO at priority N (1..99; root or CAP_SYS_NICE)")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="exit when the process that started this one dies (for supervisors such as `run`)")
    add_zenoh_arguments(p)  # with any endpoint given, the vehicles fly the wind broadcast of --run-id
    return p


def build_config(args: argparse.Namespace) -> PlantConfig:
    d: dict[str, Any] = load_toml(args.config) if args.config else {}
    if not isinstance(d.get("vehicle", []), list):
        raise ConfigError("vehicle: expected [[vehicle]] tables")
    vehicles: list[Any] = list(d.get("vehicle", []))
    labels = [f"vehicle[{i}]" for i in range(len(vehicles))]
    base_dirs: list[Path | None] = [Path(args.config).parent if args.config else None] * len(vehicles)
    # Checked first, so that a bad key file is named by the option that gave it.
    default_key = signing_key_from(args.signing_key_file, "--signing-key-file") if args.signing_key_file else None
    if args.loss_rate is not None and not 0.0 <= args.loss_rate <= MAX_LOSS_RATE:
        raise ConfigError(f"--loss-rate: must be in 0..{MAX_LOSS_RATE:g}, got {args.loss_rate}")
    if args.loss_seed is not None and not 0 <= args.loss_seed < 2**32:
        raise ConfigError(f"--loss-seed: must be in 0..{2**32 - 1}, got {args.loss_seed}")
    for key, value in (("lockstep", args.lockstep), ("seed", args.seed), ("physics_dt_s", args.physics_dt),
                       ("control_period_s", args.control_period), ("bind", args.bind),
                       ("loss_rate", args.loss_rate), ("loss_seed", args.loss_seed), ("origin", args.origin),
                       ("rt_priority", args.rt_priority)):
        if value is not None:
            d[key] = value
    if args.telemetry_rate is not None:
        if not args.telemetry_rate > 0:
            raise ConfigError(f"--telemetry-rate: must be > 0, got {args.telemetry_rate}")
        d["telemetry_period_s"] = 1.0 / args.telemetry_rate
        # 1/rate rarely is an exact multiple in floating point: snap to the control period grid.
        cp = d.get("control_period_s", 0.002)
        if isinstance(cp, int | float) and cp > 0:
            d["telemetry_period_s"] = max(1, round(d["telemetry_period_s"] / cp)) * cp
    per_listen = {"--sysid": args.sysid, "--out": args.out, "--init": args.init,
                  "--mass-factor": args.mass_factor, "--inertia-factor": args.inertia_factor,
                  "--wind-speed": args.wind_speed, "--wind-dir": args.wind_dir,
                  "--command-timeout": args.command_timeout}
    if args.listen is not None or not (vehicles or args.vehicle):
        table: dict[str, Any] = {}
        if args.listen is not None:
            table["host"], table["port"] = parse_address(args.listen, "--listen")
        if args.sysid is not None:
            table["sysid"] = args.sysid
        if args.out is not None:
            parse_address(args.out, "--out")
            table["out"] = args.out
        if args.init is not None:
            try:
                vals = [float(v) for v in args.init.split(",")]
            except ValueError:
                raise ConfigError(f"--init: expected X,Y,Z[,YAW] numbers, got {args.init!r}") from None
            if len(vals) not in (3, 4):
                raise ConfigError(f"--init: expected X,Y,Z[,YAW], got {args.init!r}")
            table["initial"] = {"pos_enu_m": vals[:3], "yaw_rad": vals[3] if len(vals) == 4 else 0.0}
        if args.mass_factor is not None:
            table["mass_factor"] = args.mass_factor
        if args.inertia_factor is not None:
            table["inertia_factor"] = args.inertia_factor
        if args.wind_speed is not None or args.wind_dir is not None:
            table["wind"] = {"speed_mps": args.wind_speed or 0.0, "direction_rad": args.wind_dir or 0.0}
        if args.command_timeout is not None:
            table["command_timeout_s"] = args.command_timeout
        vehicles.append(table)
        labels.append("--listen")
        base_dirs.append(None)
    else:
        given = [k for k, v in per_listen.items() if v is not None]
        if given:
            raise ConfigError(f"{given[0]}: applies to the --listen vehicle; give --listen too")
    for n, spec in enumerate(args.vehicle, start=1):
        key = f"--vehicle #{n}"
        table = parse_vehicle_spec(spec, key)
        for required in ("sysid", "port"):
            if required not in table:
                raise ConfigError(f"{key}.{required}: required")
        vehicles.append(table)
        labels.append(key)
        base_dirs.append(None)
    d["vehicle"] = vehicles
    cfg = config_from_dict(d, labels, base_dirs)
    if default_key is not None:
        key, path = default_key
        cfg = replace(cfg, vehicles=tuple(v if v.signing_key is not None else
                                          replace(v, signing_key=key, signing_key_file=path) for v in cfg.vehicles))
    return cfg


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        cfg = build_config(args)
    except ConfigError as exc:
        print(f"sitl-plant: error: {exc}", file=sys.stderr)
        return 2
    from sitl_plant.wire.server import Server  # after validation: importing compiles/loads numba kernels

    for path in sorted({v.signing_key_file for v in cfg.vehicles if v.signing_key_file}):
        warning = key_file_warning(path)
        if warning:
            print(f"sitl-plant: warning: {warning}", file=sys.stderr, flush=True)

    wind = None
    if zenoh_requested(args):
        from sitl_plant.bus.envelope import BusError
        from sitl_plant.bus.session import config_from_args
        from sitl_plant.bus.wind import plant_acl
        from sitl_plant.bus.wind_source import ZenohWind

        try:
            zcfg = config_from_args(args, role="plant", acl=plant_acl, prog="sitl-plant")
            wind = ZenohWind.open(zcfg, args.run_id, [v.sysid for v in cfg.vehicles],
                                  report=lambda msg: print(f"sitl-plant: {msg}", file=sys.stderr, flush=True))
        except (BusError, ValueError) as exc:
            print(f"sitl-plant: error: {exc}", file=sys.stderr)
            return 2
    try:
        server = Server(cfg, broadcast_wind=wind, report=lambda msg: print(f"sitl-plant: {msg}", file=sys.stderr,
                                                                           flush=True))
    except OSError as exc:
        print(f"sitl-plant: error: {exc.strerror or exc}", file=sys.stderr)
        if wind is not None:
            wind.close()
        return 2
    stop = threading.Event()
    if args.exit_with_parent:
        watch_parent(PARENT_GRACE_S)

    def _stop(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    mode = "lockstep" if cfg.lockstep else "real time"
    for ep in server.endpoints:
        host, port = ep.address
        out = f", out {ep.cfg.out[0]}:{ep.cfg.out[1]}" if ep.cfg.out else ""
        key = ep.cfg.signing_key
        signed = f", signed (key id {key_id(key)})" if key is not None else ""
        print(f"sitl-plant: vehicle sysid {ep.sysid} on udp {host}:{port}{out}{signed}", flush=True)
    loss = (f", dropping {cfg.loss_rate * 100:g}% of datagrams each way (seed {cfg.loss_seed})"
            if cfg.loss_rate > 0 else "")
    print(f"sitl-plant: running ({mode}, control period {cfg.control_period_s:g} s{loss})", flush=True)
    # Everything made so far (modules, kernels, configuration) lives as long as the process: out of
    # the collector's sight, a full collection no longer walks it (a pause of milliseconds, which the
    # loop would pay in whatever period it fell).
    gc.freeze()
    try:
        if cfg.rt_priority:
            try:
                print(f"sitl-plant: {run_at_priority(cfg.rt_priority)}", flush=True)
            except PriorityError as exc:
                print(f"sitl-plant: error: {exc}", file=sys.stderr)
                return 2
        server.run(stop)
    finally:
        server.close()
        if wind is not None and not close_within(wind.close, CLOSE_TIMEOUT_S):
            # A Zenoh session whose peers died can hang in close: a stopped plant must still exit.
            print("sitl-plant: stopped (Zenoh session did not close)", file=sys.stderr, flush=True)
            os._exit(0)
    print("sitl-plant: stopped", flush=True)
    return 0


CLOSE_TIMEOUT_S = 2.0
PARENT_GRACE_S = 2.0


if __name__ == "__main__":
    sys.exit(main())
