"""Reading a log whole, for tests that look for what must never be in it (key material)."""

from __future__ import annotations

import json
from pathlib import Path


def all_log_bytes(path: Path) -> bytes:
    """Every message and metadata record of an MCAP file, decompressed."""
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        out += [msg.data for _, _, msg in reader.iter_messages()]
        out += [json.dumps(m.metadata).encode() for m in reader.iter_metadata()]
    return b"\n".join(out)
