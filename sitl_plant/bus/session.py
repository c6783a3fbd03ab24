"""Zenoh sessions with explicit endpoints only: no multicast scouting, no gossip, loopback by default."""

from __future__ import annotations

import argparse
import json
import re

import zenoh

from sitl_plant.bus.envelope import BusConfigError, BusError
from sitl_plant.bus.keys import DEFAULT_RUN_ID


def zenoh_config(listen: list[str] | None = None, connect: list[str] | None = None, router: str | None = None,
                 mode: str = "peer") -> zenoh.Config:
    """A Zenoh configuration with explicit endpoints only.

    - peer (default): listens on `listen` and connects to `connect`, nothing else. Zenoh's own
      peer default would listen on every interface (tcp/[::]:0), so an empty list is written out.
    - `router="tcp/HOST:PORT"`: client mode through that router (zenohd, or `mode="router"` here),
      for runs across machines; `listen` must then be empty.
    - `mode="router"`: this process routes for clients connected to it (a hub).
    Multicast scouting and gossip are always off: processes meet only at the endpoints named.
    """
    listen, connect = list(listen or []), list(connect or [])
    for ep in [*listen, *connect, *([router] if router else [])]:
        if not isinstance(ep, str) or not re.match(r"^(tcp|udp|quic|tls|unixsock-stream)/.+", ep):
            raise BusConfigError(f"zenoh endpoint must look like tcp/HOST:PORT, got {ep!r}")
    if router is not None:
        if listen:
            raise BusConfigError("a client of a router does not listen: give --zenoh-router or --zenoh-listen")
        mode, connect = "client", [router, *connect]
    if mode not in ("peer", "client", "router"):
        raise BusConfigError(f"zenoh mode must be peer, client or router, got {mode!r}")
    cfg = {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect,
                    # Reconnect within about a second when a peer comes back (defaults back off to 4 s).
                    "retry": {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}},
    }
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


def zenoh_requested(args: argparse.Namespace) -> bool:
    """Whether any endpoint option was given (for processes where the bus is optional, e.g. the plant)."""
    return bool(args.zenoh_listen or args.zenoh_connect or args.zenoh_router)


def config_from_args(args: argparse.Namespace, listen: list[str] | None = None, connect: list[str] | None = None,
                     mode: str = "peer") -> zenoh.Config:
    """`listen`/`connect`: the defaults of this process's role, used when no Zenoh option is given."""
    if zenoh_requested(args):
        return zenoh_config(args.zenoh_listen, args.zenoh_connect, args.zenoh_router,
                            mode="peer" if args.zenoh_router else mode)
    return zenoh_config(listen, connect, mode=mode)
