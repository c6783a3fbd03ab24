"""Stock clients flying real vehicles, each run as its own program (`python -m tests.clients.NAME`)."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any


def print_result(flight: Callable[[dict[str, Any]], None]) -> None:
    """Run `flight(out)` and print `out` as one JSON line, with an "error" key where it stopped."""
    out: dict[str, Any] = {}
    try:
        flight(out)
    except Exception as exc:  # the JSON says where it stopped
        out["error"] = f"{type(exc).__name__}: {exc}"
    print(json.dumps(out))
    sys.stdout.flush()
