"""The mission protocol of one vehicle: upload, download and clear (MISSION_COUNT, MISSION_REQUEST_INT,
MISSION_ITEM_INT, MISSION_ACK; the legacy MISSION_REQUEST / MISSION_ITEM too), per mission type.

Only the plan (mission type 0) is stored; a fence or rally point list is refused with
MAV_MISSION_UNSUPPORTED (an empty one, a clear, is accepted), and downloads of them are empty.
"""

from __future__ import annotations

import math

from mavlink_dialect import mavlink
from sitl_plant.autopilot.mission import MissionItem, item_problem
from sitl_plant.autopilot.modes import FlightMode
from sitl_plant.autopilot.vehicle import Autopilot
from sitl_plant.wire.values import Message

MAX_ITEMS = 500
UPLOAD_TIMEOUT_S = 5.0


def _item_int(m: Message) -> MissionItem:
    """A MISSION_ITEM_INT, or a legacy MISSION_ITEM (float degrees) as one."""
    if m.get_msgId() == mavlink.MAVLINK_MSG_ID_MISSION_ITEM:
        x, y = (round(v * 1e7) if math.isfinite(v) else 0 for v in (m.x, m.y))
        frame = {0: 5, 3: 6}.get(m.frame, m.frame)
    else:
        x, y, frame = m.x, m.y, m.frame
    return MissionItem(m.seq, frame, m.command, m.current, m.autocontinue, float(m.param1), float(m.param2),
                       float(m.param3), float(m.param4), int(x), int(y), float(m.z),
                       getattr(m, "mission_type", 0))


class MissionServer:
    """Transactions with one ground station at a time; `handle` returns the messages to answer with."""

    def __init__(self, ap: Autopilot) -> None:
        self.ap = ap
        self._upload: list[MissionItem] | None = None
        self._count = 0
        self._partner = (0, 0)
        self._last_s = -math.inf
        self.problem: str | None = None
        """Why the last upload was refused (for STATUSTEXT)."""

    def _ack(self, m: Message, result: int, mission_type: int) -> Message:
        return mavlink.MAVLink_mission_ack_message(m.get_srcSystem(), m.get_srcComponent(), result, mission_type)

    def handle(self, m: Message, now: float) -> list[Message]:
        mid = m.get_msgId()
        mtype = getattr(m, "mission_type", 0)
        src = (m.get_srcSystem(), m.get_srcComponent())
        if mid == mavlink.MAVLINK_MSG_ID_MISSION_COUNT:
            if mtype != mavlink.MAV_MISSION_TYPE_MISSION:
                ok = m.count == 0
                return [self._ack(m, mavlink.MAV_MISSION_ACCEPTED if ok else mavlink.MAV_MISSION_UNSUPPORTED, mtype)]
            if m.count > MAX_ITEMS:
                return [self._ack(m, mavlink.MAV_MISSION_NO_SPACE, mtype)]
            if m.count == 0:
                self._install([])
                return [self._ack(m, mavlink.MAV_MISSION_ACCEPTED, mtype)]
            self._upload, self._count, self._partner, self._last_s = [], m.count, src, now
            return [mavlink.MAVLink_mission_request_int_message(*src, 0, mtype)]
        if mid in (mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT, mavlink.MAVLINK_MSG_ID_MISSION_ITEM):
            up = self._upload
            if up is None or src != self._partner or now - self._last_s > UPLOAD_TIMEOUT_S:
                self._upload = None
                return [self._ack(m, mavlink.MAV_MISSION_DENIED, mtype)]  # no upload in progress
            if m.seq != len(up):  # a repeat or one ahead: ask again for the one we need
                return [mavlink.MAVLink_mission_request_int_message(*src, len(up), mtype)]
            item = _item_int(m)
            why = item_problem(item)
            if why:
                self._upload, self.problem = None, why
                return [self._ack(m, mavlink.MAV_MISSION_UNSUPPORTED if "command" in why
                                  else mavlink.MAV_MISSION_UNSUPPORTED_FRAME if "frame" in why
                                  else mavlink.MAV_MISSION_INVALID, mtype)]
            up.append(item)
            self._last_s = now
            if len(up) < self._count:
                return [mavlink.MAVLink_mission_request_int_message(*src, len(up), mtype)]
            self._upload = None
            self._install(up)
            return [self._ack(m, mavlink.MAV_MISSION_ACCEPTED, mtype)]
        if mid == mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            n = len(self.ap.nav.mission) if mtype == mavlink.MAV_MISSION_TYPE_MISSION else 0
            return [mavlink.MAVLink_mission_count_message(*src, n, mtype)]
        if mid in (mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT, mavlink.MAVLINK_MSG_ID_MISSION_REQUEST):
            items = self.ap.nav.mission if mtype == mavlink.MAV_MISSION_TYPE_MISSION else []
            if not 0 <= m.seq < len(items):
                return [self._ack(m, mavlink.MAV_MISSION_INVALID_SEQUENCE, mtype)]
            it = items[m.seq]
            current = int(it.seq == self.ap.nav.current)
            if mid == mavlink.MAVLINK_MSG_ID_MISSION_REQUEST:
                frame = {5: 0, 6: 3}.get(it.frame, it.frame)
                return [mavlink.MAVLink_mission_item_message(*src, it.seq, frame, it.command, current,
                                                             it.autocontinue, it.param1, it.param2, it.param3,
                                                             it.param4, it.x * 1e-7, it.y * 1e-7, it.z, mtype)]
            return [mavlink.MAVLink_mission_item_int_message(*src, it.seq, it.frame, it.command, current,
                                                             it.autocontinue, it.param1, it.param2, it.param3,
                                                             it.param4, it.x, it.y, it.z, mtype)]
        if mid == mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
            if mtype in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
                self._install([])
            return [self._ack(m, mavlink.MAV_MISSION_ACCEPTED, mtype)]
        if mid == mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT:
            if not 0 <= m.seq < len(self.ap.nav.mission):
                return [self._ack(m, mavlink.MAV_MISSION_INVALID_SEQUENCE, 0)]
            self.ap.nav.set_current(m.seq)
            return []
        return []  # MISSION_ACK of a download: nothing to answer

    def _install(self, items: list[MissionItem]) -> None:
        nav = self.ap.nav
        nav.mission = list(items)
        nav.set_current(0)
        if not items and nav.mode is FlightMode.MISSION:
            self.ap.set_mode(FlightMode.LOITER, 0.0)
