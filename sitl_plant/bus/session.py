"""Zenoh sessions with explicit endpoints only: no multicast scouting, no gossip, loopback by default."""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from typing import Any

import zenoh

from sitl_plant.bus.envelope import BusConfigError, BusError
from sitl_plant.bus.keys import DEFAULT_RUN_ID
from sitl_plant.bus.tls import BusTls, exposed_endpoints, load_tls

HANDSHAKE_LOOPBACK_MS = 1000
"""Zenoh's transport open/accept timeout when every endpoint is on loopback, ms."""
HANDSHAKE_NETWORK_MS = 3000
"""The same when an endpoint is off loopback (several machines), ms."""
ROUTER_WAIT_MS = 15000
"""A router's client waits this long for its router at start (retrying), then says it cannot connect, ms."""


def zenoh_config(listen: list[str] | None = None, connect: list[str] | None = None, router: str | None = None,
                 mode: str = "peer", tls: BusTls | None = None, acl: dict[str, Any] | None = None,
                 insecure_ok: bool = False) -> zenoh.Config:
    """A Zenoh configuration with explicit endpoints only.

    - peer (default): listens on `listen` and connects to `connect`, nothing else. Zenoh's own
      peer default would listen on every interface (tcp/[::]:0), so an empty list is written out.
    - `router="tcp/HOST:PORT"`: client mode through that router (zenohd, or `mode="router"` here),
      for runs across machines; `listen` must then be empty.
    - `mode="router"`: this process routes for clients connected to it (a hub).
    Multicast scouting and gossip are always off: processes meet only at the endpoints named.

    - `tls`: the process speaks only `tls/`, with mutual authentication against the run's authority,
      and `acl` (Zenoh's `access_control` section, from `tls.access_control`) is enforced.
    - Without `tls`, an endpoint off loopback is refused (BusConfigError) unless `insecure_ok`.
    """
    listen, connect = list(listen or []), list(connect or [])
    for ep in [*listen, *connect, *([router] if router else [])]:
        if not isinstance(ep, str) or not re.match(r"^(tcp|udp|quic|tls|unixsock-stream)/.+", ep):
            raise BusConfigError(f"zenoh endpoint must look like tcp/HOST:PORT, got {ep!r}")
    every = [*listen, *connect, *([router] if router else [])]
    if tls is not None:
        plain = [ep for ep in every if not ep.startswith("tls/")]
        if plain:
            raise BusConfigError(f"a secure bus speaks only tls/ endpoints, got {plain[0]!r}")
    elif exposed_endpoints(every) and not insecure_ok:
        raise BusConfigError(f"{exposed_endpoints(every)[0]} is off loopback and the bus is plain TCP: give "
                             "--bus-certs DIR, or --insecure-bus to accept it")
    connect_cfg: dict[str, Any] = {
        # Reconnect within about a second when a peer comes back (defaults back off to 4 s).
        "retry": {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}}
    if router is not None:
        if listen:
            raise BusConfigError("a client of a router does not listen: give --zenoh-router or --zenoh-listen")
        mode, connect = "client", [router, *connect]
        # A client's default is one try: a process started a moment before its router would exit.
        connect_cfg["timeout_ms"] = ROUTER_WAIT_MS
    connect_cfg["endpoints"] = connect
    # Zenoh's default is 10 s; a handshake on loopback takes milliseconds, across machines (TLS) tens.
    handshake_ms = HANDSHAKE_LOOPBACK_MS if not exposed_endpoints(every) else HANDSHAKE_NETWORK_MS
    if mode not in ("peer", "client", "router"):
        raise BusConfigError(f"zenoh mode must be peer, client or router, got {mode!r}")
    cfg = {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": connect_cfg,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False},
                      # Bounds how long `Session.close` can block (docs/reliability.md, "the close hang"):
                      # close waits for the runtime's tasks, and a reconnect to a peer that accepts TCP
                      # but never answers (one dying, frozen or starved) waits the whole handshake.
                      "unicast": {"open_timeout": handshake_ms, "accept_timeout": handshake_ms}},
    }
    if tls is not None:
        cfg["transport"]["link"] = {"protocols": ["tls"], "tls": tls.zenoh_tls()}  # type: ignore[index]
        if acl is not None:
            cfg["access_control"] = acl
    return zenoh.Config.from_json5(json.dumps(cfg))


def open_session(config: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise BusError(f"cannot open the Zenoh session: {exc}") from None


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    """The bus options every command line shares."""
    g = p.add_argument_group("Zenoh bus (loopback by default; no scouting, explicit endpoints only)")
    g.add_argument("--run-id", default=DEFAULT_RUN_ID,
                   help=f"the run's key prefix skein/RUN/ (default {DEFAULT_RUN_ID})")
    g.add_argument("--zenoh-listen", action="append", metavar="tcp/HOST:PORT", help="listen here (repeatable)")
    g.add_argument("--zenoh-connect", action="append", metavar="tcp/HOST:PORT", help="connect here (repeatable)")
    g.add_argument("--zenoh-router", metavar="tcp/HOST:PORT", help="client mode through this Zenoh router")
    add_security_arguments(g)


def add_security_arguments(g: Any) -> None:
    g.add_argument("--bus-certs", metavar="DIR",
                   help="the run's certificate directory: tls/ only, mutual authentication, access control")
    g.add_argument("--bus-cert", metavar="FILE", help="this process's own certificate (instead of the directory's)")
    g.add_argument("--bus-key", metavar="FILE", help="this process's own private key")
    g.add_argument("--bus-ca", metavar="FILE", help="the run's certificate authority")
    g.add_argument("--insecure-bus", action="store_true",
                   help="accept a plain-TCP bus on endpoints off loopback (anyone who reaches them is in)")


def tls_from_args(args: argparse.Namespace, role: str) -> BusTls | None:
    """The process's TLS identity when any certificate option was given, else None (plain TCP)."""
    opts = [getattr(args, n, None) for n in ("bus_certs", "bus_cert", "bus_key", "bus_ca")]
    if not any(opts):
        return None
    return load_tls(opts[0], role, cert=opts[1], key=opts[2], ca=opts[3])


def warn_insecure(args: argparse.Namespace, endpoints: list[str], prog: str) -> None:
    if getattr(args, "insecure_bus", False) and exposed_endpoints(endpoints):
        print(f"{prog}: warning: plain-TCP bus on {exposed_endpoints(endpoints)[0]}: anyone who reaches it can "
              "read it and land the fleet (--insecure-bus)", file=sys.stderr, flush=True)


def zenoh_requested(args: argparse.Namespace) -> bool:
    """Whether any endpoint option was given (for processes where the bus is optional, e.g. the plant)."""
    return bool(args.zenoh_listen or args.zenoh_connect or args.zenoh_router)


def config_from_args(args: argparse.Namespace, listen: list[str] | None = None, connect: list[str] | None = None,
                     mode: str = "peer", role: str = "plant",
                     acl: Callable[[str], dict[str, Any]] | None = None, prog: str = "skein") -> zenoh.Config:
    """`listen`/`connect`: the defaults of this process's role, used when no Zenoh option is given.
    `role`: which certificate of a --bus-certs directory is this process's; `acl(run_id)`: the access
    control this process enforces on a secure bus."""
    tls = tls_from_args(args, role)
    router = None
    if zenoh_requested(args):
        listen, connect, router = args.zenoh_listen, args.zenoh_connect, args.zenoh_router
        mode = "peer" if router else mode
    elif tls is not None:  # the defaults, as TLS endpoints
        listen = [ep.replace("tcp/", "tls/", 1) for ep in listen or []]
        connect = [ep.replace("tcp/", "tls/", 1) for ep in connect or []]
    cfg = zenoh_config(listen, connect, router, mode=mode, tls=tls,
                       acl=acl(args.run_id) if acl is not None and tls is not None else None,
                       insecure_ok=bool(getattr(args, "insecure_bus", False)))
    if tls is None:
        warn_insecure(args, [*(listen or []), *(connect or []), *([router] if router else [])], prog)
    return cfg
