"""The bus's JSON envelope and its errors: every payload is one UTF-8 JSON object
``{"schema": "skein.<kind>", "version": 1, ...fields}``.

A payload that fails validation raises `PayloadError`, naming the field at fault; receivers refuse
it, report it (`Reporter`, rate-limited), and keep their last good value. NaN and infinities are
refused on both ends."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Collection
from typing import Any

from sitl_plant.common.validate import Checks

VERSION = 1
"""The payload version this code reads and writes. Another version is refused, never guessed at."""

MAX_PAYLOAD_BYTES = 1 << 20
"""Larger payloads are refused before parsing: nothing legitimate on the bus comes near this."""


class PayloadError(ValueError):
    """A payload that cannot be accepted, with the field at fault."""


class BusError(RuntimeError):
    """The bus cannot do what was asked (bad run id, no peer answered, ...)."""


class BusConfigError(BusError, ValueError):
    """Bad bus settings (run id, endpoint, mode): bad input, not a failure of the bus."""


class BusTimeoutError(BusError):
    """Nobody answered within the time allowed."""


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


CHECK = Checks(PayloadError)
"""The project's validators, raising PayloadError naming the field."""


def check_keys(obj: Any, path: str, required: Collection[str], optional: Collection[str] = ()) -> dict[str, Any]:
    return CHECK.keys(obj, path, required=required, optional=optional)


def vector3(v: Any, path: str) -> list[float]:
    return list(CHECK.vector(v, 3, path))


number, integer, boolean, string = CHECK.number, CHECK.integer, CHECK.flag, CHECK.string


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
