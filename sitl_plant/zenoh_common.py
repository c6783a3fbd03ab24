"""What the plant and the ground station share on the Zenoh bus: keys, the JSON envelope, the wind
payload, and the session configuration.

It lives in `sitl_plant` because the plant must not import `gcs_formation`; `gcs_formation.bus`
builds on it and re-exports it.

Every payload is one UTF-8 JSON object ``{"schema": "skein.<kind>", "version": 1, ...fields}``.
A payload that fails validation raises `PayloadError`, naming the field at fault; receivers refuse
it, report it, and keep their last good value. NaN and infinities are refused on both ends.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import zenoh

from sitl_plant.wind import WindParams

VERSION = 1
"""The payload version this code reads and writes. Another version is refused, never guessed at."""

MAX_PAYLOAD_BYTES = 1 << 20
"""Larger payloads are refused before parsing: nothing legitimate on the bus comes near this."""

DEFAULT_RUN_ID = "default"
WIND_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the wind service listens by default, and where plants connect by default."""
STATION_ENDPOINT = "tcp/127.0.0.1:7448"
"""Where the ground station listens by default, and where operator commands connect by default."""

_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class PayloadError(ValueError):
    """A payload that cannot be accepted, with the field at fault."""


class BusError(RuntimeError):
    """The bus cannot do what was asked (bad run id, no peer answered, ...)."""


class BusConfigError(BusError, ValueError):
    """Bad bus settings (run id, endpoint, mode): bad input, not a failure of the bus."""


class BusTimeoutError(BusError):
    """Nobody answered within the time allowed."""


# --- keys ----------------------------------------------------------------------------------------


def check_run_id(run_id: str) -> str:
    # One key chunk: no '/', and none of Zenoh's wildcard or verbatim characters ('*', '$', '?', '#').
    if not isinstance(run_id, str) or not _RUN_ID.match(run_id):
        raise BusConfigError(f"run id must be 1-64 characters of A-Z a-z 0-9 _ . -, got {run_id!r}")
    return run_id


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run, all under ``skein/<run>/``."""

    run_id: str

    def __post_init__(self) -> None:
        check_run_id(self.run_id)

    @property
    def prefix(self) -> str:
        return f"skein/{self.run_id}"

    def wind(self, sysid: int) -> str:
        return f"{self.prefix}/wind/{int(sysid)}"

    @property
    def trajectory(self) -> str:
        return f"{self.prefix}/leader/trajectory"

    @property
    def offsets(self) -> str:
        return f"{self.prefix}/formation/offsets"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def command(self) -> str:
        return f"{self.prefix}/command"

    @property
    def reply(self) -> str:
        return f"{self.prefix}/reply"

    def alive(self, role: str, zid: str) -> str:
        """Liveliness token of one service instance (`role` = wind, station)."""
        return f"{self.prefix}/alive/{role}/{zid}"

    def alive_all(self, role: str) -> str:
        return f"{self.prefix}/alive/{role}/*"


# --- the envelope ----------------------------------------------------------------------------------


def _reject_constant(name: str) -> Any:
    raise PayloadError(f"non-finite number {name} (NaN and infinities are refused)")


def envelope(schema_kind: str, body: dict[str, Any]) -> dict[str, Any]:
    return {"schema": f"skein.{schema_kind}", "version": VERSION, **body}


def encode(schema_kind: str, body: dict[str, Any]) -> bytes:
    """The wire form of a payload of schema ``skein.<schema_kind>``; refuses non-finite numbers."""
    try:
        return json.dumps(envelope(schema_kind, body), allow_nan=False, separators=(",", ":")).encode()
    except ValueError as exc:
        raise PayloadError(f"cannot encode skein.{schema_kind}: {exc}") from None


def check_envelope(obj: Any, schema_kind: str) -> dict[str, Any]:
    """An already-parsed object (a whole payload, or one nested in a command) of the expected schema."""
    if not isinstance(obj, dict):
        raise PayloadError(f"payload must be a JSON object, got {type(obj).__name__}")
    want = f"skein.{schema_kind}"
    if obj.get("schema") != want:
        raise PayloadError(f"schema: expected {want!r}, got {obj.get('schema')!r:.80}")
    version = obj.get("version")
    if isinstance(version, bool) or version != VERSION:
        raise PayloadError(f"version: {want} version {version!r:.20} is not supported (this reads {VERSION})")
    return obj


def decode(data: bytes | bytearray | memoryview, schema_kind: str) -> dict[str, Any]:
    """Parse and check the envelope of a payload that should be ``skein.<schema_kind>``, version 1."""
    if len(data) > MAX_PAYLOAD_BYTES:
        raise PayloadError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        obj = json.loads(bytes(data).decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise PayloadError(f"not a JSON payload: {exc}") from None
    return check_envelope(obj, schema_kind)


# --- field checks (shared by every schema) -----------------------------------------------------------


def check_keys(obj: Any, path: str, required: set[str], optional: frozenset[str] | set[str] = frozenset()
               ) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise PayloadError(f"{path}: must be an object, got {obj!r:.80}")
    missing = sorted(required - set(obj))
    if missing:
        raise PayloadError(f"{path}.{missing[0]}: missing")
    unknown = sorted(set(obj) - required - set(optional))
    if unknown:
        raise PayloadError(f"{path}.{unknown[0]}: unknown field")
    return obj


def number(v: Any, path: str, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise PayloadError(f"{path}: must be a finite number, got {v!r:.80}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise PayloadError(f"{path}: must be in [{lo}, {hi}], got {v!r}")
    return float(v)


def integer(v: Any, path: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise PayloadError(f"{path}: must be an integer from {lo} to {hi}, got {v!r:.80}")
    return v


def boolean(v: Any, path: str) -> bool:
    if not isinstance(v, bool):
        raise PayloadError(f"{path}: must be true or false, got {v!r:.80}")
    return v


def string(v: Any, path: str, max_len: int = 256) -> str:
    if not isinstance(v, str) or len(v) > max_len:
        raise PayloadError(f"{path}: must be a string of at most {max_len} characters, got {v!r:.80}")
    return v


def vector3(v: Any, path: str) -> list[float]:
    if not isinstance(v, list) or len(v) != 3:
        raise PayloadError(f"{path}: must be a list of 3 numbers, got {v!r:.80}")
    return [number(x, f"{path}[{i}]") for i, x in enumerate(v)]


# --- the wind payload ------------------------------------------------------------------------------

_WIND_FIELDS = tuple(f.name for f in fields(WindParams))
SEED_MAX = 2**63 - 1


@dataclass(frozen=True)
class WindModel:
    """One vehicle's wind from simulated time `from_t_s` on: the model, not samples, so that what
    the plant flies does not depend on when the broadcast arrives."""

    sysid: int
    seed: int
    from_t_s: float
    params: WindParams


def wind_body(m: WindModel) -> dict[str, Any]:
    return {"sysid": m.sysid, "seed": m.seed, "from_t_s": m.from_t_s,
            "model": {name: getattr(m.params, name) for name in _WIND_FIELDS}}


def encode_wind(m: WindModel) -> bytes:
    return encode("wind", wind_body(m))


def parse_wind(data: bytes | bytearray | memoryview, sysid: int | None = None) -> WindModel:
    """A `skein.wind` payload -> `WindModel`; `sysid`: the one the key names, which must match."""
    obj = check_keys(decode(data, "wind"), "wind", {"schema", "version", "sysid", "seed", "from_t_s", "model"})
    sid = integer(obj["sysid"], "wind.sysid", 1, 255)
    if sysid is not None and sid != sysid:
        raise PayloadError(f"wind.sysid: {sid} published on the key of system id {sysid}")
    model = check_keys(obj["model"], "wind.model", set(_WIND_FIELDS))
    values: dict[str, Any] = {}
    for name in _WIND_FIELDS:
        p = f"wind.model.{name}"
        values[name] = boolean(model[name], p) if name == "constant_direction" else number(model[name], p)
    try:
        params = WindParams(**values)
    except ValueError as exc:
        raise PayloadError(f"wind.model: {exc}") from None
    return WindModel(sysid=sid, seed=integer(obj["seed"], "wind.seed", 0, SEED_MAX),
                     from_t_s=number(obj["from_t_s"], "wind.from_t_s", lo=0.0), params=params)


# --- reporting -------------------------------------------------------------------------------------


class Reporter:
    """Reports bus events, each distinct (topic, text) at most once per `quiet_s`: a publisher repeating
    a bad payload at 2 Hz gives one line per quiet_s, with the count of what was held back."""

    _MEMORY = 256

    def __init__(self, sink: Callable[[str], None] | None, logger: logging.Logger, quiet_s: float = 10.0) -> None:
        self._sink = sink
        self._logger = logger
        self._quiet_s = quiet_s
        self._last: OrderedDict[tuple[str, str], tuple[float, int]] = OrderedDict()
        self._lock = threading.Lock()  # called from Zenoh's callback threads

    def __call__(self, message: str, topic: str | None = None) -> None:
        with self._lock:
            out = self._throttle(message, topic)
        if out is None:
            return
        if self._sink is not None:
            self._sink(out)
        else:
            self._logger.warning("%s", out)

    def _throttle(self, message: str, topic: str | None) -> str | None:
        if topic is None:
            return message
        now = time.monotonic()
        key = (topic, message)
        last = self._last.get(key)
        if last is not None and now - last[0] < self._quiet_s:
            self._last[key] = (last[0], last[1] + 1)
            return None
        self._last[key] = (now, 0)
        self._last.move_to_end(key)
        while len(self._last) > self._MEMORY:
            self._last.popitem(last=False)
        return f"{message} (and {last[1]} more like it)" if last is not None and last[1] else message


# --- the session -----------------------------------------------------------------------------------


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
