"""Commands (COMMAND_LONG and COMMAND_INT) and SET_MODE: each answered with a COMMAND_ACK whose result
says what happened (accepted, denied, unsupported, failed, temporarily rejected).
"""

from __future__ import annotations

import math
from typing import Protocol

from mavlink_dialect import mavlink
from mavlink_dialect.frames import euler_ned_to_enu, geodetic_to_ned, ned_to_enu
from sitl_plant.autopilot.modes import KNOWN_UNSUPPORTED, FlightMode, decode_custom_mode, mode_of
from sitl_plant.autopilot.status import SEV_WARNING
from sitl_plant.autopilot.vehicle import Autopilot
from sitl_plant.config import GpsConfig
from sitl_plant.wire import services
from sitl_plant.wire.reports import LinkStats
from sitl_plant.wire.values import Message

RESET_DUPLICATE_S = 5.0
"""A retransmitted SIM_RESET this soon after one was executed is acknowledged, not executed again."""

ACCEPTED, DENIED, UNSUPPORTED, FAILED = (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED,
                                         mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_FAILED)
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED


class Face(Protocol):
    """What the commands need of the vehicle's link (`VehicleEndpoint`)."""

    ap: Autopilot
    sysid: int
    stats: LinkStats
    gps: GpsConfig
    streams: services.Streams
    housekeeping_s: float

    def send(self, msgs: list[Message]) -> None: ...

    def statustext(self, severity: int, text: str) -> None: ...

    def report(self, kind: str, severity: int, text: str, now: float) -> None: ...

    def reset(self, seed: int | None) -> None: ...


class Orders:
    """The command handler of one vehicle."""

    def __init__(self, face: Face) -> None:
        self.f = face
        self._last_reset_wall = -math.inf

    def ack(self, m: Message, command: int, result: int, heartbeat: bool = False) -> None:
        """COMMAND_ACK to the sender; with `heartbeat`, the new state at once in the same datagram."""
        from sitl_plant.wire import status

        ack = mavlink.MAVLink_command_ack_message(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if heartbeat:
            self.f.ap.arming_changed = False
        self.f.send([ack, status.heartbeat(self.f.ap)] if heartbeat else [ack])

    def _deny(self, m: Message, cmd: int, why: str, result: int = DENIED) -> None:
        self.f.stats.refused_commands += 1
        self.f.statustext(SEV_WARNING, why)
        self.ack(m, cmd, result)

    def set_mode_message(self, m: Message, now: float) -> None:
        """SET_MODE (deprecated, still sent by MAVProxy and dronekit): as DO_SET_MODE."""
        self._set_mode(m, mavlink.MAVLINK_MSG_ID_SET_MODE, m.base_mode, *decode_custom_mode(m.custom_mode), now)

    def _set_mode(self, m: Message, cmd: int, base: float, main: float, sub: float, now: float) -> None:
        if not all(math.isfinite(v) for v in (base, main, sub)):
            self._bad(m, cmd, now)
            return
        ib, im, isub = int(base), int(main), int(sub)
        if not ib & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._deny(m, cmd, "mode: only custom (PX4) modes", UNSUPPORTED)
            return
        mode = mode_of(im, isub)
        if mode is None:
            known = (im, isub if im == 4 else 0) in KNOWN_UNSUPPORTED
            self._deny(m, cmd, f"mode {im}.{isub} {'not flown here' if known else 'unknown'}", UNSUPPORTED)
            return
        why = self.f.ap.set_mode(mode, now)
        if why:
            self._deny(m, cmd, f"mode {mode.value} denied: {why}",
                       DENIED if why == "EMERGENCY" else TEMPORARILY_REJECTED)
            return
        self.ack(m, cmd, ACCEPTED, heartbeat=True)

    def command(self, m: Message, now: float) -> None:
        """COMMAND_LONG or COMMAND_INT (x, y: degE7 in the latter)."""
        f, ap = self.f, self.f.ap
        cmd = m.command
        is_int = m.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_INT
        p1, p2, p3, p4 = (float(v) for v in (m.param1, m.param2, m.param3, m.param4))
        if is_int:
            lat, lon, alt = m.x * 1e-7, m.y * 1e-7, float(m.z)
            frame = m.frame
        else:
            lat, lon, alt, frame = float(m.param5), float(m.param6), float(m.param7), mavlink.MAV_FRAME_GLOBAL
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 == 1.0:
                why = ap.arm(now)
                if why:
                    self._deny(m, cmd, f"arming refused: {why}")
                else:
                    self.ack(m, cmd, ACCEPTED, heartbeat=True)
            elif p1 == 0.0:
                airborne = ap.armed and not ap.on_ground()
                ap.disarm("in flight" if airborne else "")
                self.ack(m, cmd, ACCEPTED, heartbeat=True)
            else:
                self._bad(m, cmd, now)
        elif cmd == mavlink.MAV_CMD_SKEIN_SIM_RESET:
            if p1 == -1.0 or (math.isfinite(p1) and p1 == int(p1) and 0 <= p1 <= 2**24):
                self.ack(m, cmd, ACCEPTED)
                # A retransmission (confirmation > 0) of a reset done moments ago only lost its ACK:
                # resetting again would undo what the ground did since (arming).
                if not (getattr(m, "confirmation", 0) > 0 and now - self._last_reset_wall < RESET_DUPLICATE_S):
                    self._last_reset_wall = now
                    f.reset(None if p1 == -1.0 else int(p1))
            else:
                self._bad(m, cmd, now)
        elif cmd == mavlink.MAV_CMD_SKEIN_FAILSAFE_CLEAR:
            why = ap.clear_failsafe(now)
            if why:
                f.statustext(SEV_WARNING, f"failsafe clear refused: {why}")
            self.ack(m, cmd, DENIED if why else ACCEPTED)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            self._set_mode(m, cmd, p1, p2, p3, now)
        elif cmd in (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                     mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_CMD_MISSION_START):
            self._flight(m, cmd, p1, p4, lat, lon, alt, frame, now)
        elif cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            if not (math.isfinite(p1) and 0 <= p1 < len(ap.nav.mission)):
                self._deny(m, cmd, f"no mission item {p1:g}")
            else:
                ap.nav.set_current(int(p1))
                self.ack(m, cmd, ACCEPTED)
        elif cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if math.isfinite(p2) and 0.5 <= p2 <= 8.0:
                ap.set_param("MPC_XY_CRUISE", p2)
                self.ack(m, cmd, ACCEPTED)
            else:
                self._bad(m, cmd, now)
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.ack(m, cmd, ACCEPTED)
            f.send([services.build(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, ap, f.gps, f.sysid)])
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            self._request_message(m, cmd, p1)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._interval(m, cmd, p1, p2, now)
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not math.isfinite(p1):
                self._bad(m, cmd, now)
                return
            self.ack(m, cmd, ACCEPTED)
            f.send([mavlink.MAVLink_message_interval_message(int(p1), f.streams.current_us(int(p1),
                                                                                          f.housekeeping_s))])
        else:
            self.ack(m, cmd, UNSUPPORTED)

    def _request_message(self, m: Message, cmd: int, p1: float) -> None:
        f = self.f
        from sitl_plant.wire import status

        if not math.isfinite(p1):
            self._bad(m, cmd, 0.0)
            return
        mid = int(p1)
        if mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            msg = status.sys_status(f.ap, f.stats, 0)
        elif mid == mavlink.MAVLINK_MSG_ID_SKEIN_LINK_STATS:
            msg = status.link_stats(f.ap, f.stats)
        else:
            msg = services.build(mid, f.ap, f.gps, f.sysid)
        if msg is None:
            known = mid == mavlink.MAVLINK_MSG_ID_HOME_POSITION
            self.ack(m, cmd, DENIED if known else UNSUPPORTED)  # no home yet / not a message we have
            return
        self.ack(m, cmd, ACCEPTED)
        f.send([msg])

    def _interval(self, m: Message, cmd: int, p1: float, p2: float, now: float) -> None:
        f = self.f
        if not (math.isfinite(p1) and math.isfinite(p2)) or p2 < -1:
            self._bad(m, cmd, now)
            return
        mid = int(p1)
        if mid in services.FRAME_MESSAGES:
            self._deny(m, cmd, f"message {mid}: rate fixed by the telemetry period")
            return
        if mid not in services.HOUSEKEEPING and mid not in f.streams.defaults and \
                services.build(mid, f.ap, f.gps, f.sysid) is None:
            self.ack(m, cmd, UNSUPPORTED)
            return
        f.streams.set(mid, p2, now, f.housekeeping_s)
        self.ack(m, cmd, ACCEPTED)

    def _flight(self, m: Message, cmd: int, p1: float, p4: float, lat: float, lon: float, alt: float,
                frame: int, now: float) -> None:
        ap = self.f.ap
        x = ap.plant.state[ap.i]
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            why = ap.set_mode(FlightMode.LAND, now)
        elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            why = ap.set_mode(FlightMode.RTL, now)
        elif cmd == mavlink.MAV_CMD_MISSION_START:
            why = ap.set_mode(FlightMode.MISSION, now)
            if not why and math.isfinite(p1) and 0 < p1 < len(ap.nav.mission):
                ap.nav.set_current(int(p1))
        elif not ap.armed:
            self._deny(m, cmd, "disarmed: arm first", TEMPORARILY_REJECTED)
            return
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            z = math.nan
            if math.isfinite(alt):
                z = float(geodetic_to_ned(ap.nav.origin.lat_deg, ap.nav.origin.lon_deg, alt, ap.nav.origin)[2])
                z = -z
                home_z = ap.nav.home_enu_m[2] if ap.nav.home_enu_m is not None else 0.0
                if z <= home_z:  # below home: a height over home, as ArduPilot and MAVProxy's `takeoff N` mean it
                    z = home_z + alt if alt > 0 else math.nan
            ap.nav.takeoff_z_m = z if math.isfinite(z) else None
            why = ap.set_mode(FlightMode.TAKEOFF, now)
        else:  # DO_REPOSITION: to (lat, lon, alt), NaN or 0/0 = here; yaw p4 (deg, NaN: keep)
            if frame not in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT,
                             mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                self._deny(m, cmd, f"reposition: frame {frame} not supported", UNSUPPORTED)
                return
            if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
                lat, lon = ap.nav.origin.lat_deg, ap.nav.origin.lon_deg
                here_xy = True
            else:
                here_xy = False
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                self._bad(m, cmd, now)
                return
            rel = frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            home_alt = ap.nav.origin.alt_amsl_m + (ap.nav.home_enu_m[2] if ap.nav.home_enu_m else 0.0)
            a = alt + home_alt if rel else alt
            pos = ned_to_enu(geodetic_to_ned(lat, lon, a if math.isfinite(a) else ap.nav.origin.alt_amsl_m,
                                             ap.nav.origin))
            goal = (math.nan if here_xy else float(pos[0]), math.nan if here_xy else float(pos[1]),
                    float(pos[2]) if math.isfinite(alt) else math.nan)
            yaw = None if not math.isfinite(p4) else float(euler_ned_to_enu([0.0, 0.0, math.radians(p4)])[2])
            ap.nav.goto(goal, yaw, x)
            ap.update_board()
            why = None
        if why:
            self._deny(m, cmd, f"command {cmd} denied: {why}", DENIED if why == "EMERGENCY" else TEMPORARILY_REJECTED)
        else:
            self.ack(m, cmd, ACCEPTED, heartbeat=True)

    def _bad(self, m: Message, cmd: int, now: float) -> None:
        self.f.stats.bad_values += 1
        self.f.report("bad_value:command", SEV_WARNING, f"command {cmd}: bad parameters", now)
        self.ack(m, cmd, DENIED)
