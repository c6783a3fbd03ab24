"""The MAVLink face of one vehicle: dispatch of what arrives, the lockstep gate, the setpoints, and the
telemetry and status it sends (commands: `orders`, parameters: `parameters`, missions: `missions`)."""

from __future__ import annotations

import math
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any

from mavlink_dialect import mavlink
from mavlink_dialect.frames import (
    frd_to_flu,
)
from mavlink_dialect.signing import LinkSigning
from sitl_plant.autopilot.status import SEV_CRITICAL, SEV_NOTICE, SEV_WARNING, CommandResult
from sitl_plant.autopilot.vehicle import Autopilot
from sitl_plant.config import GpsConfig, VehicleConfig
from sitl_plant.wire import services, status
from sitl_plant.wire.commands import TTT_ID, FastCommand
from sitl_plant.wire.link import Link, answerable
from sitl_plant.wire.missions import MissionServer
from sitl_plant.wire.orders import Orders
from sitl_plant.wire.parameters import ParamServer
from sitl_plant.wire.reports import LinkStats, LossInjector, RefusalReport, ReportLimiter
from sitl_plant.wire.setpoints import attitude_setpoint, position_target, sticks
from sitl_plant.wire.telemetry import FleetFrames
from sitl_plant.wire.values import Address, Message, Payload


class VehicleEndpoint:
    """The MAVLink face of one vehicle: dispatches what arrives, sends telemetry and status.

    Lockstep state (set by the server): `frame_us` is the time of the frame awaiting this vehicle's
    command, `prev_frame_us` the one before, `has_command` whether the command has arrived."""

    def __init__(self, cfg: VehicleConfig, autopilot: Autopilot, lockstep: bool,
                 on_reset: Callable[[int | None], None], loss_rate: float = 0.0, loss_seed: int = 0,
                 gps: GpsConfig | None = None, many: bool = False, housekeeping_s: float = 1.0) -> None:
        self.cfg = cfg
        self.gps = gps or GpsConfig()
        self.housekeeping_s = housekeeping_s
        self.streams = services.Streams(services.stream_defaults(many), time.monotonic())
        self.orders = Orders(self)
        self.parameters = ParamServer(self)
        self.missions = MissionServer(autopilot)
        self.ap = autopilot
        self.sysid, self.compid = cfg.sysid, cfg.compid
        self.stats = LinkStats()
        self.signing = LinkSigning(cfg.signing_key) if cfg.signing_key is not None else None
        loss = LossInjector(loss_rate, loss_seed, cfg.sysid) if loss_rate > 0 else None
        self.link = Link(cfg.host, cfg.port, cfg.out, cfg.sysid, cfg.compid, self.stats, self.signing, loss)
        self.lockstep = lockstep
        self.on_reset = on_reset
        self.limiter = ReportLimiter()
        self.refusals = RefusalReport()
        self._traced: set[str] = set()
        self._frames: FleetFrames | None = None
        self._row = 0
        self._last_reset_wall = -math.inf
        self.frame_us: int | None = None
        self.prev_frame_us: int | None = None
        self.has_command = False
        self.last_frame_wall = -math.inf
        self._last_dup_resend = -math.inf
        self.router: dict[int, VehicleEndpoint] | None = None
        """Unsigned vehicles of the process by system id (`Server`, when this link is unsigned): a
        message received here and targeted at one of them is handled by it (`routed`)."""
        self._routed: list[VehicleEndpoint] = []
        """Vehicles that handled messages received here since the last `finish_poll`."""
        self._routed_in = False
        self._routed_peer = False
        self._handlers: dict[int, Callable[[Message, float], None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: lambda m, now: None,
            mavlink.MAVLINK_MSG_ID_THRUST_TORQUE_TARGET: self._on_wrench,
            mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_attitude,
            mavlink.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self.parameters.request_list,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self.parameters.request_read,
            mavlink.MAVLINK_MSG_ID_PARAM_SET: self.parameters.set,
            mavlink.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            mavlink.MAVLINK_MSG_ID_COMMAND_INT: self._on_command,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_position,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_position,
            mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL: self._on_manual,
            mavlink.MAVLINK_MSG_ID_PING: self._on_reply(services.ping_reply),
            mavlink.MAVLINK_MSG_ID_TIMESYNC: self._on_reply(services.timesync_reply),
            mavlink.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: self._on_reply(services.ftp_refusal),
            mavlink.MAVLINK_MSG_ID_MISSION_ACK: lambda m, now: None,
        }
        for mid in (mavlink.MAVLINK_MSG_ID_MISSION_COUNT, mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT,
                    mavlink.MAVLINK_MSG_ID_MISSION_ITEM, mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
                    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT, mavlink.MAVLINK_MSG_ID_MISSION_REQUEST,
                    mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL, mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT):
            self._handlers[mid] = self._on_mission

    @property
    def address(self) -> Address:
        return self.link.address

    @property
    def frame(self) -> list[Payload]:
        """The last telemetry frame sent (what a re-send sends again), empty before the first."""
        return self._frames.payloads(self._row) if self._frames is not None else []

    def fileno(self) -> int:
        return self.link.sock.fileno()

    def close(self) -> None:
        self.link.close()

    # --- receiving -------------------------------------------------------------------------------

    def poll(self, now: float, max_datagrams: int = 64) -> None:
        new_peer = False
        for addr, data in self.link.receive(max_datagrams):
            new_peer |= self.datagram(addr, data, now)
        self.finish_poll(now, new_peer)

    def datagram(self, addr: Address, data: bytes, now: float, fast: list[FastCommand] | None = None) -> bool:
        """Handle one received datagram; True if its sender is the new reply address. `fast`: its
        messages already decoded by `decode_commands` (unsigned link, nothing but good commands)."""
        link = self.link
        if fast is not None:
            new_peer = addr != link.peer
            if new_peer:
                link.peer = addr
            self._deliver(addr, fast, now, VehicleEndpoint.handle_fast)
            return new_peer
        msgs, refused = link.decode(data)
        for verdict, m in refused:
            self.refusals.add(verdict, m)
        if not msgs:
            return False
        new_peer = addr != link.peer and answerable(msgs)
        if new_peer:
            link.peer = addr
        self._deliver(addr, msgs, now, VehicleEndpoint.handle)
        return new_peer

    def _deliver(self, addr: Address, msgs: list[Any], now: float,
                 handle: Callable[[VehicleEndpoint, Any, float], None]) -> None:
        """Each message to the vehicle of the process it targets (routing), else to this one."""
        router = self.router
        for m in msgs:
            target = getattr(m, "target_system", 0)
            ep = self if router is None or target == self.sysid else router.get(target, self).routed(self, addr)
            handle(ep, m, now)

    def routed(self, via: VehicleEndpoint, addr: Address) -> VehicleEndpoint:
        """This vehicle is about to handle a message that arrived on `via`'s port from `addr`: it learns
        `addr` as its reply address, as a datagram on its own port would teach it, and `via`'s
        `finish_poll` finishes this vehicle's too. Returns self."""
        if via is self:
            return self
        if self.link.peer != addr:
            self.link.peer = addr
            self._routed_peer = True
        if not self._routed_in:
            self._routed_in = True
            via._routed.append(self)
        return self

    def finish_poll(self, now: float, new_peer: bool) -> None:
        """After a poll's datagrams: refusal report, a frame for a new ground station, events."""
        if not new_peer and self.poll_is_quiet():
            return  # nothing below has work (the test the array path of `wire.bulk` relies on too)
        if self.refusals.pending:
            text = self.refusals.text(now)
            if text:
                self.statustext(SEV_WARNING, text)
        if new_peer and self.lockstep and self._frames is not None and not self.has_command:
            self.resend_frame(now)  # a new ground station should not wait for the keep-alive
        self.flush_events(now)
        if self._routed:
            routed, self._routed = self._routed, []
            for ep in routed:
                learnt, ep._routed_peer, ep._routed_in = ep._routed_peer, False, False
                ep.finish_poll(now, learnt)

    def poll_is_quiet(self) -> bool:
        """`finish_poll(now, False)` would do nothing: no refusal to report, no event, arming change or
        mission progress to send, no vehicle routed through this one waiting for its own."""
        ap, nav = self.ap, self.ap.nav
        return not (self.refusals.pending or ap.events or ap.news or ap.arming_changed or nav.reached
                    or nav.current_changed or self._routed)

    def handle(self, msg: Message, now: float) -> None:
        if isinstance(msg, mavlink.MAVLink_bad_data):  # not produced by Link, but cheap to be sure
            self.stats.bad_frames += 1
            return
        self.stats.rx_frames += 1
        handler = self._handlers.get(msg.get_msgId())
        if handler is None:
            self.stats.unknown_messages += 1
            return
        self._checked(msg, now, handler)

    def handle_fast(self, c: FastCommand, now: float) -> None:
        """`handle` for a command decoded by `decode_commands`: the same counting, target check, lockstep
        gate and validation, without a pymavlink message."""
        self.stats.rx_frames += 1
        self._checked(c, now, self._on_fast_wrench if c.msgid == TTT_ID else self._on_attitude)

    def _checked(self, m: Any, now: float, handler: Callable[[Any, float], None]) -> None:
        """`handler(m, now)` for a message targeted at this vehicle (or at all); a message for another
        system is counted and reported, and a handler's exception counted, shown once, survived."""
        target = getattr(m, "target_system", 0)
        if target not in (0, self.sysid):
            self.stats.wrong_target += 1
            self._report("target", SEV_WARNING, f"ignored {m.get_type()} for system {target}", now)
            return
        try:
            handler(m, now)
        except Exception as exc:  # a bug must not let one frame stop the vehicle: counted, shown, survived
            self.stats.internal_errors += 1
            kind = m.get_type()
            if kind not in self._traced:
                self._traced.add(kind)
                traceback.print_exc(file=sys.stderr)
            self._report(f"internal:{kind}", SEV_CRITICAL, f"internal error on {kind}: {type(exc).__name__}", now)

    def _report(self, kind: str, severity: int, text: str, now: float) -> None:
        r = self.limiter.report(kind, severity, text, now)
        if r is not None:
            self.statustext(*r)

    def _count(self, result: CommandResult, why: str, what: str, now: float) -> None:
        if result is CommandResult.BAD_VALUE:
            self.stats.bad_values += 1
            self._report(f"bad_value:{what}", SEV_WARNING, f"{what} rejected: {why}", now)
        elif result is CommandResult.REFUSED:
            self.stats.refused_commands += 1
            self._report(f"refused:{what}", SEV_WARNING, f"{what} refused: {why}", now)
        elif result is CommandResult.SATURATED:
            self.stats.saturated_commands += 1
            self._report(f"saturated:{what}", SEV_NOTICE, f"{what} saturated: {why}", now)

    def _lockstep_gate(self, stamp: int, scale: int, now: float) -> bool:
        """Lockstep: is a command stamped `stamp` (in units of `scale` us) this frame's? A stamp of the
        previous frame means the ground missed the frame: send it again."""
        if self.frame_us is not None and stamp == self.frame_us // scale:
            self.has_command = True
            return True
        if self.prev_frame_us is not None and stamp == self.prev_frame_us // scale:
            if now - self._last_dup_resend >= 0.002:  # a flood of duplicates is not a flood of frames
                self._last_dup_resend = now
                self.resend_frame(now)
            return False
        self.stats.stale_commands += 1
        self.stats.refused_commands += 1
        self._report("stale", SEV_WARNING, f"stale command t={stamp * scale}us, frame {self.frame_us}us", now)
        return False

    def _on_wrench(self, m: Message, now: float) -> None:
        if self.lockstep and not self._lockstep_gate(m.time_usec, 1, now):
            return
        torque = m.torque
        result, why = self.ap.command_wrench(float(m.thrust), frd_to_flu(torque), now)
        self._count(result, why, "wrench", now)

    def _on_fast_wrench(self, c: FastCommand, now: float) -> None:
        """`_on_wrench` with the torque already in FLU (`decode_commands` converts the batch at once)."""
        if self.lockstep and not self._lockstep_gate(c.time_usec, 1, now):
            return
        result, why = self.ap.command_wrench(c.thrust, c.torque_flu, now, c.premixed)
        self._count(result, why, "wrench", now)

    def _on_attitude(self, m: Message, now: float) -> None:
        if self.lockstep and not self._lockstep_gate(m.time_boot_ms, 1000, now):
            return
        sp = attitude_setpoint(m, self.ap)
        if isinstance(sp, str):
            self._count(CommandResult.BAD_VALUE, sp, "attitude", now)
            return
        result, why = self.ap.command_attitude(sp, now)
        self._count(result, why, "attitude", now)

    def _on_command(self, m: Message, now: float) -> None:
        self.orders.command(m, now)
        self.flush_events(now)

    def _on_set_mode(self, m: Message, now: float) -> None:
        self.orders.set_mode_message(m, now)
        self.flush_events(now)

    def _on_mission(self, m: Message, now: float) -> None:
        out = self.missions.handle(m, now)
        if self.missions.problem:
            self.statustext(SEV_WARNING, f"mission refused: {self.missions.problem}")
            self.missions.problem = None
        if out:
            self.link.send(out)

    def _on_position(self, m: Message, now: float) -> None:
        ap = self.ap
        home_z = ap.nav.home_enu_m[2] if ap.nav.home_enu_m is not None else 0.0
        target = position_target(m, ap.nav.origin, home_z)
        if isinstance(target, str):
            self._count(CommandResult.BAD_VALUE, target, "position", now)
            return
        result, why = ap.command_position(target, now)
        self._count(result, why, "position", now)

    def _on_manual(self, m: Message, now: float) -> None:
        self.ap.nav.sticks = sticks(m)

    def _on_reply(self, build: Callable[[Message], Message | None]) -> Callable[[Message, float], None]:
        def handler(m: Message, now: float) -> None:
            r = build(m)
            if r is not None:
                self.link.send([r])
        return handler

    # --- the Face of `orders` ---------------------------------------------------------------------

    def send(self, msgs: list[Message]) -> None:
        self.link.send([m for m in msgs if m is not None])

    def report(self, kind: str, severity: int, text: str, now: float) -> None:
        self._report(kind, severity, text, now)

    def reset(self, seed: int | None) -> None:
        self.on_reset(seed)

    # --- sending ---------------------------------------------------------------------------------

    def statustext(self, severity: int, text: str) -> None:
        data = text.encode("ascii", errors="replace")[:50]
        self.link.send([mavlink.MAVLink_statustext_message(severity, data, 0, 0)])

    def flush_events(self, now: float) -> None:
        """STATUSTEXT of the autopilot's events; a HEARTBEAT at once on an arming change (a failsafe
        disarm too); MISSION_ITEM_REACHED and MISSION_CURRENT as the mission progresses."""
        ap = self.ap
        while ap.events:
            self.statustext(*ap.events.pop(0))
        out = []
        if ap.arming_changed:
            ap.arming_changed = False
            out.append(status.heartbeat(ap))
        nav = ap.nav
        if nav.reached:
            out += [mavlink.MAVLink_mission_item_reached_message(s) for s in nav.reached]
            nav.reached.clear()
        if nav.current_changed:
            nav.current_changed = False
            out.append(status.mission_current(ap))
        ap.news = False
        if out:
            self.link.send(out)

    def send_streams(self, now: float) -> None:
        """The streamed messages due now (SET_MESSAGE_INTERVAL), in one datagram."""
        out = [services.build(mid, self.ap, self.gps, self.sysid) for mid in self.streams.due(now)]
        out = [m for m in out if m is not None]
        if out:
            self.link.send(out)

    def new_frame(self, frames: FleetFrames, row: int, now: float) -> None:
        """A new telemetry frame, row `row` of `frames` (lockstep: the one that now awaits this vehicle's
        command). The caller sends it: `send_frame`, or packed with the fleet's (`Server`)."""
        if self.lockstep:
            self.prev_frame_us = self.frame_us
            self.frame_us = frames.t_us
            self.has_command = False
        self._frames, self._row = frames, row
        self.last_frame_wall = now

    def send_frame(self, frames: FleetFrames, row: int, now: float) -> None:
        """`new_frame`, sent on its own (pymavlink-compatible packing, signed when signing is on)."""
        self.new_frame(frames, row, now)
        self.link.send_payloads(self.frame)

    def resend_frame(self, now: float) -> None:
        self.last_frame_wall = now
        self.link.send_payloads(self.frame)

    def keepalive(self, now: float, period_s: float) -> None:
        if self._frames is not None and not self.has_command and now - self.last_frame_wall >= period_s:
            self.resend_frame(now)

    def send_heartbeat(self) -> None:
        if mavlink.MAVLINK_MSG_ID_HEARTBEAT not in self.streams.taken_over:
            self.link.send([status.heartbeat(self.ap)])

    def send_status(self, now: float, load_permille: int) -> None:
        for r in self.limiter.flush(now):
            self.statustext(*r)
        text = self.refusals.text(now)
        if text:
            self.statustext(SEV_WARNING, text)
        taken = self.streams.taken_over
        out = [] if mavlink.MAVLINK_MSG_ID_SYS_STATUS in taken else [status.sys_status(self.ap, self.stats,
                                                                                       load_permille)]
        if mavlink.MAVLINK_MSG_ID_SKEIN_LINK_STATS not in taken:
            out.append(status.link_stats(self.ap, self.stats))
        self.link.send(out)

    def send_hud(self) -> None:
        if mavlink.MAVLINK_MSG_ID_VFR_HUD not in self.streams.taken_over:
            self.link.send([status.vfr_hud(self.ap)])

    def notify(self, severity: int, text: str) -> None:
        """A process-level event (reset, overload) for this vehicle's ground station."""
        self.statustext(severity, text)
