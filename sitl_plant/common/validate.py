"""One set of input checks for every file and payload the project reads: scenario files, the plant's
configuration, the bus payloads, command-line values.

A check either returns the value, typed, or raises the caller's own error class with a message that
starts with the path of the key at fault (``vehicles[1].initial.pos_enu_m[2]: must be ...``), so that
a user sees which key to fix. Bound to an error class once per domain:

    CHECK = Checks(ScenarioError)
    mass = CHECK.number(table["mass_kg"], "vehicles[0].params.mass_kg", lo=0.0, strict_lo=True)
"""

from __future__ import annotations

import ipaddress
import math
from collections.abc import Collection, Mapping
from typing import Any


def is_loopback(host: str) -> bool:
    """Whether a host (an address, or `localhost`) is this machine's loopback."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def join(path: str, key: str) -> str:
    """The path of `key` inside the table at `path` (the top level has the empty path)."""
    return f"{path}.{key}" if path else key


class Checks:
    """The checks, each raising `error(f"{path}: {problem}")`."""

    def __init__(self, error: type[Exception]) -> None:
        self.error = error

    def fail(self, path: str, problem: str) -> Exception:
        return self.error(f"{path}: {problem}")

    def table(self, v: Any, path: str) -> dict[str, Any]:
        if not isinstance(v, dict):
            raise self.fail(path, f"must be a table, got {v!r:.80}")
        return v

    def keys(self, v: Any, path: str, *, required: Collection[str] = (), optional: Collection[str] = ()
             ) -> dict[str, Any]:
        """A table with every `required` key and nothing beyond `required` and `optional`."""
        table = self.table(v, path)
        missing = sorted(set(required) - set(table))
        if missing:
            raise self.fail(join(path, missing[0]), "missing")
        allowed = set(required) | set(optional)
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise self.fail(join(path, unknown[0]), f"unknown key (known: {', '.join(sorted(allowed))})")
        return table

    def number(self, v: Any, path: str, lo: float | None = None, hi: float | None = None,
               strict_lo: bool = False) -> float:
        # bool is an int in Python; a `true` where a number belongs is a mistake worth naming.
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(path, f"must be a finite number, got {v!r:.80}")
        if lo is not None and (v <= lo if strict_lo else v < lo):
            raise self.fail(path, f"must be {'>' if strict_lo else '>='} {lo:g}, got {v!r}")
        if hi is not None and v > hi:
            raise self.fail(path, f"must be <= {hi:g}, got {v!r}")
        return float(v)

    def integer(self, v: Any, path: str, lo: int, hi: int) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise self.fail(path, f"must be an integer from {lo} to {hi}, got {v!r:.80}")
        return v

    def flag(self, v: Any, path: str) -> bool:
        if not isinstance(v, bool):
            raise self.fail(path, f"must be true or false, got {v!r:.80}")
        return v

    def string(self, v: Any, path: str, max_len: int = 256) -> str:
        if not isinstance(v, str) or len(v) > max_len:
            raise self.fail(path, f"must be a string of at most {max_len} characters, got {v!r:.80}")
        return v

    def vector(self, v: Any, n: int, path: str) -> tuple[float, ...]:
        if not isinstance(v, list | tuple) or len(v) != n:
            raise self.fail(path, f"must be a list of {n} numbers, got {v!r:.80}")
        return tuple(self.number(x, f"{path}[{i}]") for i, x in enumerate(v))

    def address(self, v: Any, path: str, any_port: bool = False) -> tuple[str, int]:
        """'HOST:PORT' (IPv6 as [::1]:PORT) -> (host, port); `any_port`: 0 allowed (any free port)."""
        if not isinstance(v, str) or ":" not in v:
            raise self.fail(path, f"must be HOST:PORT, got {v!r:.80}")
        host, _, port = v.rpartition(":")
        lo = 0 if any_port else 1
        if not host or not port.isdigit() or not lo <= int(port) <= 65535:
            raise self.fail(path, f"must be HOST:PORT with a port in {lo}..65535, got {v!r:.80}")
        return host.strip("[]"), int(port)

    def fields(self, cls: type, base: Any, v: Any, path: str, names: Mapping[str, Any] | None = None) -> Any:
        """A dataclass instance `base` with a table's keys applied, each type-checked against the field's
        current value (flag, vector of the same length, number) and named on error."""
        from dataclasses import fields, replace

        table = self.table(v, path)
        kinds = names if names is not None else {f.name: f for f in fields(cls)}
        self.keys(table, path, optional=kinds)
        values: dict[str, Any] = {}
        for key, x in table.items():
            current = getattr(base, key)
            p = join(path, key)
            if isinstance(current, bool):
                values[key] = self.flag(x, p)
            elif isinstance(current, tuple):
                values[key] = self.vector(x, len(current), p)
            else:
                values[key] = self.number(x, p)
        try:
            return replace(base, **values)
        except (ValueError, TypeError) as exc:
            raise self.fail(path, str(exc)) from None
