"""Stock clients flying real vehicles, each run as its own program (`python -m tests.clients.NAME`)."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any

HURRY = (("MPC_TKO_SPEED", 3.0), ("MPC_LAND_SPEED", 1.5), ("COM_DISARM_LAND", 0.5))
"""What each client sets through its own parameter interface before it flies, as an operator in a
hurry would: climb and land at the fastest speeds the vehicle allows, auto-disarm half a second after
touch-down (the defaults: 1.5 m/s, 0.7 m/s, 2 s)."""


def print_result(flight: Callable[[dict[str, Any]], None]) -> None:
    """Run `flight(out)` and print `out` as one JSON line, with an "error" key where it stopped."""
    out: dict[str, Any] = {}
    try:
        flight(out)
    except Exception as exc:  # the JSON says where it stopped
        out["error"] = f"{type(exc).__name__}: {exc}"
    print(json.dumps(out))
    sys.stdout.flush()
