"""The bus's infrastructure commands: a Zenoh router, and a run's certificates.

    gcs-formation router [--listen tcp/HOST:PORT] [--bus-certs DIR --run-id RUN]
    gcs-formation keys DIR [--host HOST ...]
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable

from sitl_plant.bus.session import add_security_arguments

ROUTER_ENDPOINT = "tcp/127.0.0.1:7446"


def cmd_router(args: argparse.Namespace) -> int:
    """A Zenoh router (this library in router mode): a stand-in for `zenohd`, for runs through a router.
    With certificates it speaks only TLS and enforces the ground's access control on its clients."""
    from gcs_formation.bus.security import ground_acl
    from sitl_plant.bus.keys import check_run_id
    from sitl_plant.bus.session import open_session, tls_from_args, warn_insecure, zenoh_config

    check_run_id(args.run_id)
    tls = tls_from_args(args, "router")
    listen = args.listen or [ROUTER_ENDPOINT.replace("tcp/", "tls/") if tls else ROUTER_ENDPOINT]
    cfg = zenoh_config(listen=listen, mode="router", tls=tls, acl=ground_acl(args.run_id) if tls else None,
                       insecure_ok=args.insecure_bus)
    if tls is None:
        warn_insecure(args, listen, "gcs-formation router")
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    session = open_session(cfg)
    try:
        secure = " (TLS, mutual authentication, access control)" if tls else ""
        print(f"gcs-formation router: routing on {', '.join(listen)}{secure}", file=sys.stderr, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


def cmd_keys(args: argparse.Namespace) -> int:
    from gcs_formation.bus.security import ROLES, make_authority

    d = make_authority(args.dir, hosts=args.host or [])
    print(f"gcs-formation keys: wrote a new authority (ca.pem) and a certificate and key per role "
          f"({', '.join(ROLES)}) into {d.resolve()} (mode 0700, files 0600); give each process "
          f"--bus-certs {d} (or its own --bus-cert/--bus-key and --bus-ca)", file=sys.stderr)
    return 0


def add_commands(sub: argparse._SubParsersAction, common: Callable[[argparse.ArgumentParser], None]) -> None:
    p = sub.add_parser("router", help="a Zenoh router (a stand-in for zenohd); TLS and access control with "
                                      "--bus-certs")
    p.add_argument("--listen", action="append", metavar="tcp/HOST:PORT",
                   help=f"listen here (repeatable; default {ROUTER_ENDPOINT}, tls/ with certificates)")
    p.add_argument("--run-id", default="default", help="the run whose keys its access control guards")
    add_security_arguments(p)
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("keys", help="a run's certificate authority and a certificate per role, for a secure bus")
    p.add_argument("dir", metavar="DIR", help="a new (or empty) directory; made mode 0700, files 0600")
    p.add_argument("--host", action="append", metavar="HOST",
                   help="a name or address the processes are reached at, besides loopback (repeatable)")
    p.set_defaults(func=cmd_keys)
