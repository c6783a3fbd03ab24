"""The standard services of a vehicle's link: message streams (SET_MESSAGE_INTERVAL), PING, TIMESYNC,
and the prompt refusal of file transfer (MAVLink FTP is not implemented: every request gets a NAK
at once, so that no client waits for it).
"""

from __future__ import annotations

import math
import struct
import time

from mavlink_dialect import mavlink
from sitl_plant.autopilot.vehicle import Autopilot
from sitl_plant.config import GpsConfig
from sitl_plant.wire import status
from sitl_plant.wire.values import Message

FRAME_MESSAGES = frozenset({mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                            mavlink.MAVLINK_MSG_ID_SKEIN_GROUND_TRUTH})
"""Sent in every telemetry frame: their rate is the telemetry period's (the lockstep handshake needs them)."""
HOUSEKEEPING = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_SYS_STATUS,
                          mavlink.MAVLINK_MSG_ID_SKEIN_LINK_STATS, mavlink.MAVLINK_MSG_ID_VFR_HUD})
"""Sent by the plant's housekeeping (spread over its period); a client's interval takes them over."""


def stream_defaults(many: bool) -> dict[int, float]:
    """Default intervals (s) of the streamed messages; slower in a process of many vehicles."""
    k = 5.0 if many else 1.0
    return {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2 * k, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2 * k,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.5 * k, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0 * k,
            mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 0.5 * k, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0 * k,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: 2.0 * k, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 5.0 * k}


def build(msgid: int, ap: Autopilot, gps: GpsConfig, sysid: int) -> Message | None:
    """One message of the vehicle's current state by id (None: not available now, or not ours)."""
    if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
        return status.heartbeat(ap)
    if msgid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        return status.global_position_int(ap)
    if msgid == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
        return status.gps_raw_int(ap, gps)
    if msgid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        return status.extended_sys_state(ap)
    if msgid == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
        return status.battery_status(ap)
    if msgid == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
        return status.servo_output_raw(ap)
    if msgid == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
        return status.mission_current(ap)
    if msgid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
        return status.home_position(ap)
    if msgid == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
        return status.gps_global_origin(ap)
    if msgid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        return status.autopilot_version(sysid)
    if msgid == mavlink.MAVLINK_MSG_ID_VFR_HUD:
        return status.vfr_hud(ap)
    return None


class Streams:
    """Per-message intervals (wall clock) of one vehicle: defaults, changed by SET_MESSAGE_INTERVAL."""

    def __init__(self, defaults: dict[int, float], now: float) -> None:
        self.defaults = dict(defaults)
        self.interval_s: dict[int, float] = dict(defaults)
        self.next_s = {m: now + 0.01 * k for k, m in enumerate(defaults)}
        self.soonest = min(self.next_s.values(), default=math.inf)
        self.taken_over: set[int] = set()
        """Housekeeping messages whose interval a client set: sent from here, not by housekeeping."""

    def set(self, msgid: int, interval_us: float, now: float, housekeeping_s: float) -> None:
        """SET_MESSAGE_INTERVAL: -1 stops, 0 restores the default, else the interval in us."""
        if interval_us == 0:
            if msgid in self.defaults:
                self.interval_s[msgid] = self.defaults[msgid]
                self.next_s[msgid] = now  # stopped (-1) before: its next time was never
            else:
                self.interval_s.pop(msgid, None)
                self.next_s.pop(msgid, None)
            self.taken_over.discard(msgid)
        else:
            self.interval_s[msgid] = math.inf if interval_us < 0 else interval_us * 1e-6
            if msgid in HOUSEKEEPING:
                self.taken_over.add(msgid)
            self.next_s[msgid] = now
        self.soonest = min(self.next_s.values(), default=math.inf)

    def current_us(self, msgid: int, housekeeping_s: float) -> int:
        """GET_MESSAGE_INTERVAL's answer: interval in us, -1 when not sent."""
        if msgid in self.interval_s:
            v = self.interval_s[msgid]
            return -1 if math.isinf(v) else round(v * 1e6)
        return round(housekeeping_s * 1e6) if msgid in HOUSEKEEPING else -1

    def due(self, now: float) -> list[int]:
        if now < self.soonest:
            return []
        out = []
        for m, t in self.next_s.items():
            if t <= now:
                iv = self.interval_s.get(m, math.inf)
                self.next_s[m] = t + iv * (math.floor((now - t) / iv) + 1) if math.isfinite(iv) else math.inf
                out.append(m)
        self.soonest = min(self.next_s.values(), default=math.inf)
        return [m for m in out if math.isfinite(self.interval_s.get(m, math.inf))]


def ping_reply(m: Message) -> Message | None:
    """PING: a request (target 0) is answered with the same time and sequence, to its sender."""
    if m.target_system != 0:
        return None
    return mavlink.MAVLink_ping_message(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent())


def timesync_reply(m: Message) -> Message | None:
    """TIMESYNC: a request (tc1 0) is answered with our time (ns) in tc1 and theirs echoed in ts1."""
    if m.tc1 != 0:
        return None
    return mavlink.MAVLink_timesync_message(time.monotonic_ns(), m.ts1)


FTP_HEADER = struct.Struct("<HBBBBBBI")
FTP_NAK, FTP_ERR_UNKNOWN_COMMAND = 129, 7


def ftp_refusal(m: Message) -> Message:
    """FILE_TRANSFER_PROTOCOL: NAK 'unknown command' for the request, at once (FTP is not implemented;
    AUTOPILOT_VERSION does not claim it either)."""
    raw = bytes(m.payload)
    seq, session, opcode = FTP_HEADER.unpack(raw[:FTP_HEADER.size])[:3]
    body = FTP_HEADER.pack((seq + 1) & 0xFFFF, session, FTP_NAK, 1, opcode, 0, 0, 0) + bytes([FTP_ERR_UNKNOWN_COMMAND])
    return mavlink.MAVLink_file_transfer_protocol_message(0, m.get_srcSystem(), m.get_srcComponent(),
                                                          list(body.ljust(251, b"\x00")))
