"""The wire's value types and limits, shared by the transport, telemetry and reports."""

from __future__ import annotations

from typing import Any

import numpy as np

Address = tuple[str, int]
Message = Any  # a pymavlink MAVLink_message; the generated module is not typed usefully
Payload = tuple[int, int, bytes]
"""A message ready for the header: (msgid, crc_extra, payload in wire order)."""

U16_MAX, U32_MAX, I16_MAX = 0xFFFF, 0xFFFFFFFF, 0x7FFF
FLT_MAX = float(np.finfo(np.float32).max)


def clamp_f32(v: float) -> float:
    """A finite value as the wire's float32 can carry it (beyond its range: the largest float32)."""
    return min(max(float(v), -FLT_MAX), FLT_MAX)
