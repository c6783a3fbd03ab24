"""The wind service: broadcasts each vehicle's wind model of a scenario on ``skein/<run>/wind/<sysid>``.

    python -m gcs_formation.wind_service --scenario paper --run-id demo [--zenoh-listen tcp/127.0.0.1:7447]

Models (WindParams, the scenario's seed, from_t_s) are re-published at a low rate (2 Hz) so that a
plant that starts or reconnects late still gets them; receivers ignore the repeats. A liveliness
token (``skein/<run>/alive/wind/<zid>``) tells plants whether the service is up. By default it
listens on tcp/127.0.0.1:7447 and plants connect there.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Sequence

import zenoh

from gcs_formation.bus.keys import StationKeys
from gcs_formation.scenario.model import Scenario, ScenarioError
from gcs_formation.scenario.parse import add_formation_arguments, load_with_formation
from sitl_plant.bus.envelope import BusError
from sitl_plant.bus.session import add_zenoh_arguments, config_from_args, open_session
from sitl_plant.bus.wind import WIND_ENDPOINT, WindModel, encode_wind
from sitl_plant.common.lifecycle import watch_parent


def scenario_wind_models(scenario: Scenario, from_t_s: float = 0.0) -> list[WindModel]:
    """One model per vehicle: its scenario wind and the scenario's seed (the noise is keyed by
    (seed, system id), as in the in-process path)."""
    return [WindModel(v.sysid, scenario.seed, from_t_s, v.wind) for v in scenario.vehicles]


def run_wind_service(scenario: Scenario | None, run_id: str, zenoh_cfg: zenoh.Config | None,
                     stop_event: threading.Event, *, rate_hz: float = 2.0, models: Sequence[WindModel] | None = None,
                     session: zenoh.Session | None = None, ready: threading.Event | None = None,
                     log: Callable[[str], None] | None = None) -> int:
    """Publish until stop_event is set; returns the number of rounds sent.

    `models` replaces the scenario's (e.g. a schedule: several models per vehicle, each with its
    from_t_s; all are repeated every round). Give `session` to share one, else `zenoh_cfg` opens one.
    """
    if models is None:
        if scenario is None:
            raise ValueError("give a scenario or the models to publish")
        models = scenario_wind_models(scenario)
    if not rate_hz > 0.0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    keys = StationKeys(run_id)
    payloads = [(m.sysid, encode_wind(m)) for m in models]
    own = session is None
    if session is None:
        if zenoh_cfg is None:
            raise ValueError("give a Zenoh config or a session")
        session = open_session(zenoh_cfg)
    try:
        pubs = {s: session.declare_publisher(keys.wind(s)) for s in sorted({s for s, _ in payloads})}
        token = session.liveliness().declare_token(keys.alive("wind", str(session.info.zid())))
        if log is not None:
            log(f"wind service: run {run_id!r}, system ids {', '.join(map(str, pubs))}, {rate_hz:g} Hz")
        rounds = 0
        try:
            while not stop_event.is_set():
                for sysid, data in payloads:
                    pubs[sysid].put(data)
                rounds += 1
                if ready is not None:
                    ready.set()
                stop_event.wait(1.0 / rate_hz)
        finally:
            token.undeclare()
            for pub in pubs.values():
                pub.undeclare()
        return rounds
    finally:
        if own:
            session.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The service's options (also those of `gcs-formation wind`)."""
    p.add_argument("--scenario", default="paper", help="built-in name or TOML path (default paper)")
    p.add_argument("--rate-hz", type=float, default=2.0, help="re-publication rate (default 2)")
    p.add_argument("--from-t", type=float, default=0.0, help="simulated time from which the models apply")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="exit when the process that started this one dies (for supervisors such as `run`)")
    add_formation_arguments(p)
    add_zenoh_arguments(p)


PARENT_GRACE_S = 2.0
"""`--exit-with-parent`: the service stops on the supervisor's SIGTERM; this is the backstop."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gcs-formation wind", description="Broadcast a scenario's wind models.")
    add_arguments(p)
    return p


def serve(args: argparse.Namespace) -> int:
    """Run the service from parsed options until SIGTERM or SIGINT; the exit code."""
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    if args.exit_with_parent:
        watch_parent(PARENT_GRACE_S)
    try:
        scenario = load_with_formation(args)
        if not args.from_t >= 0.0:
            raise ScenarioError(f"--from-t: must be >= 0, got {args.from_t}")
        from gcs_formation.bus.security import ground_acl

        cfg = config_from_args(args, listen=[WIND_ENDPOINT], role="wind", acl=ground_acl, prog="gcs-formation wind")
        run_wind_service(scenario, args.run_id, cfg, stop, rate_hz=args.rate_hz,
                         models=scenario_wind_models(scenario, args.from_t),
                         log=lambda s: print(s, file=sys.stderr, flush=True))
    except (ScenarioError, ValueError) as exc:
        print(f"gcs-formation wind: {exc}", file=sys.stderr)
        return 2
    except BusError as exc:
        print(f"gcs-formation wind: {exc}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    return serve(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
