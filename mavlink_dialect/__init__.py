"""Skein MAVLink dialect: the generated bindings (``mavlink``), the XML they come from, frame conversions.

``mavlink`` is imported lazily so that ``python -m mavlink_dialect.generate`` still works when the generated
module is missing or stale.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pymavlink import mavutil

    from mavlink_dialect.generated import skein as mavlink

__all__ = ["DIALECT_XML", "mavlink", "mavlink_connection"]

DIALECT_XML: Path = Path(__file__).resolve().parent / "skein.xml"


def __getattr__(name: str) -> Any:
    if name == "mavlink":
        return importlib.import_module("mavlink_dialect.generated.skein")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def mavlink_connection(
    device: str, source_system: int, source_component: int = 0, **kw: Any
) -> mavutil.mavfile:
    """``pymavlink.mavutil.mavlink_connection`` speaking the Skein dialect, MAVLink 2 only.

    ``set_dialect``/``dialect=`` can only import modules inside ``pymavlink.dialects`` and rebind the
    process-wide ``mavutil.mavlink``, so instead the connection is opened as usual and its parser/encoder
    ``conn.mav`` is replaced by one from our module. That touches only this connection.
    ``mavutil.mavlink`` (whatever dialect mavutil chose, ``all`` by default) is still used by mavutil's own
    helpers that read it directly: enum-name lookups (``mode_string_v10`` etc.), the constants in its
    convenience senders (all from common.xml, identical in every dialect) and replay of ``.tlog`` files via
    mmap (``mavmmaplog``), which then will not decode Skein messages.
    """
    from pymavlink import mavutil

    if "dialect" in kw:
        raise TypeError("mavlink_dialect.mavlink_connection always uses the Skein dialect; drop dialect=")
    mav_module = importlib.import_module("mavlink_dialect.generated.skein")
    conn = mavutil.mavlink_connection(
        device, source_system=source_system, source_component=source_component, **kw
    )
    if not isinstance(conn, mavutil.mavfile):  # DataFlash/CSV logs carry no MAVLink frames
        raise ValueError(f"{device!r} is not a MAVLink link or telemetry log")
    conn.mav = mav_module.MAVLink(
        conn,
        srcSystem=source_system,
        srcComponent=source_component,
        use_native=kw.get("use_native", mavutil.default_native),
    )
    conn.mav.robust_parsing = conn.robust_parsing
    # Without this, the first MAVLink 2 byte makes mavutil "upgrade" the link: it sets MAVLINK20 in
    # os.environ, re-runs set_dialect() and replaces conn.mav with a parser of the global dialect.
    conn.WIRE_PROTOCOL_VERSION = mav_module.WIRE_PROTOCOL_VERSION
    conn.first_byte = False
    return conn
