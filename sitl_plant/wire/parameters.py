"""The parameter protocol of one vehicle: PARAM_REQUEST_LIST (every parameter, a burst), PARAM_REQUEST_READ
(by index or name) and PARAM_SET, answered with a PARAM_VALUE of the value in force (a refused set:
the old value, and a STATUSTEXT of why)."""

from __future__ import annotations

from typing import Any, Protocol

from mavlink_dialect import mavlink
from sitl_plant.autopilot.params import PARAM_INDEX, PARAMS
from sitl_plant.autopilot.status import SEV_WARNING
from sitl_plant.autopilot.vehicle import Autopilot
from sitl_plant.wire.reports import LinkStats
from sitl_plant.wire.values import Message


class Face(Protocol):
    """What the parameter protocol needs of the vehicle's link (`VehicleEndpoint`)."""

    ap: Autopilot
    stats: LinkStats

    def send(self, msgs: list[Message]) -> None: ...

    def statustext(self, severity: int, text: str) -> None: ...

    def report(self, kind: str, severity: int, text: str, now: float) -> None: ...

    def flush_events(self, now: float) -> None: ...


def param_name(raw: Any) -> str:
    """A param_id as text (bytes or str, NUL padding dropped)."""
    return (raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)).rstrip("\x00")


class ParamServer:
    """The parameter handler of one vehicle."""

    def __init__(self, face: Face) -> None:
        self.f = face

    def value(self, index: int) -> Message:
        d = PARAMS[index]
        return mavlink.MAVLink_param_value_message(d.name.encode(), self.f.ap.get_param(d.name),
                                                   mavlink.MAV_PARAM_TYPE_REAL32, len(PARAMS), index)

    def request_list(self, m: Message, now: float) -> None:
        # One datagram per few params keeps each well under any MTU; a burst is what GCSs expect.
        for k in range(0, len(PARAMS), 8):
            self.f.send([self.value(i) for i in range(k, min(k + 8, len(PARAMS)))])

    def request_read(self, m: Message, now: float) -> None:
        if m.param_index >= 0:
            if m.param_index < len(PARAMS):
                self.f.send([self.value(m.param_index)])
            else:
                self.f.report("param", SEV_WARNING, f"no parameter #{m.param_index}", now)
            return
        name = param_name(m.param_id)
        if name in PARAM_INDEX:
            self.f.send([self.value(PARAM_INDEX[name])])
        else:
            self.f.report("param", SEV_WARNING, f"unknown parameter {name[:16]}", now)

    def set(self, m: Message, now: float) -> None:
        f = self.f
        name = param_name(m.param_id)
        if name not in PARAM_INDEX:
            f.report("param", SEV_WARNING, f"unknown parameter {name[:16]}", now)
            return
        refusal = f.ap.set_param(name, float(m.param_value))
        if refusal:
            if refusal.bad_value:
                f.stats.bad_values += 1
            else:
                f.stats.refused_commands += 1
            f.statustext(SEV_WARNING, refusal.reason)
        f.send([self.value(PARAM_INDEX[name])])
        f.flush_events(now)
