"""The plant process: one `Plant` with N vehicles, one MAVLink endpoint (UDP port, system id) each,
one simulated clock, run in real time or in lockstep.

Real time
---------
Physics is paced by `time.monotonic`: sim time = k * control_period, k the number of control periods
whose wall-clock deadline (anchor + k * control_period) has passed; missed periods are stepped in
catch-up batches, so sim time does not drift from the wall clock. The latest command is held. Each
control period: onboard controllers (attitude setpoint, failsafe), control_period / physics_dt RK4
steps, state checks; every telemetry_period the frame (below) is sent. A vehicle armed but without a
valid command for its command_timeout (wall) enters failsafe (autopilot.py).

Lockstep handshake
------------------
1. At every control-period boundary (sim time t, starting at t = 0) the plant sends each vehicle's
   *frame* to that vehicle's ground station, in one UDP datagram, in this order:
   ATTITUDE, LOCAL_POSITION_NED, SKEIN_GROUND_TRUTH. SKEIN_GROUND_TRUTH marks the frame's end; its
   time_usec = round(t * 1e6) is the *frame time* (ATTITUDE/LOCAL_POSITION_NED carry
   time_boot_ms = frame time // 1000).
2. The plant then waits. A THRUST_TORQUE_TARGET whose time_usec equals the vehicle's current frame
   time is that vehicle's command for the period (the last one received before the step wins). It
   counts for the handshake even when its wrench is refused (vehicle disarmed, NaN, negative thrust:
   refused/counted, the previous wrench held). A SET_ATTITUDE_TARGET whose time_boot_ms equals
   frame time // 1000 counts the same way (the onboard attitude controller then flies it).
3. When every vehicle of the process has its command for the current frame, the plant applies them,
   advances one control period (control_period / physics_dt RK4 steps; sim time t + control_period)
   and sends the next frames (step 1).
4. A command whose time_usec equals the *previous* frame's time is a duplicate (the ground missed
   the current frame): the plant re-sends the current frame. Any other time_usec is stale: ignored,
   counted (SKEIN_LINK_STATS.refused_commands, STATUSTEXT).
5. While waiting, the plant re-sends the current frame every keepalive_s (0.2 s) of wall time to
   each vehicle still missing its command (keep-alive and loss recovery), and at once to a ground
   station whose address it has just learnt. HEARTBEAT, SYS_STATUS, SKEIN_LINK_STATS and VFR_HUD
   keep their wall-clock rates and may arrive between frames; there is no wall-clock failsafe.
6. MAV_CMD_SKEIN_SIM_RESET: COMMAND_ACK first, then every vehicle of the process back to its initial
   state, disarmed, sim time 0, wind reseeded; the frames of t = 0 follow (no previous frame).
Two lockstep runs with the same configuration, seed and commands produce bit-identical frames, also
through the loss option (`loss_rate`): a lost frame or command costs one keep-alive (step 5), and a
repeated command is a duplicate (step 4). With signing on, only a correctly signed command counts.

One station socket for many vehicles (both modes; unsigned links only): the frames of the vehicles
whose destinations (reply address, and `out` if any) are the same go out as ONE datagram, in vehicle
order, from the first of those vehicles' socket (its loss injector: a lost datagram loses all of
them; split only past 60,000 bytes); each frame keeps its vehicle's system id and own sequence
numbers, and its bytes. Keep-alive and new-peer re-sends stay per vehicle, from its own socket. A
datagram received on any unsigned vehicle's port may carry messages for the others: a message whose
target_system is another unsigned vehicle of the process is handled by that vehicle as if it had
arrived on its own port (same checks, counters, lockstep gate; it learns the sender as its reply
address and answers from its own socket). No target, target 0, or a system id not among them (a
signed vehicle's included): handled and counted by the receiving vehicle, as before. Signed vehicles
neither batch nor route: each takes only what arrives on its own port.
"""

from __future__ import annotations

import selectors
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from sitl_plant.autopilot.fleet import Fleet
from sitl_plant.autopilot.status import SEV_WARNING
from sitl_plant.common.spin import SpinBudget
from sitl_plant.config import PlantConfig
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.sensors import Sensors
from sitl_plant.physics.wind import NoWind, PaperWind
from sitl_plant.wire.boot import BootBeacon
from sitl_plant.wire.bulk import apply_ordinary
from sitl_plant.wire.commands import CommandBatch, FastCommand, decode_commands
from sitl_plant.wire.endpoint import VehicleEndpoint
from sitl_plant.wire.housekeeping import Housekeeping
from sitl_plant.wire.link import send_batched, send_run
from sitl_plant.wire.telemetry import fleet_frames
from sitl_plant.wire.warmup import warm_up

if TYPE_CHECKING:
    from sitl_plant.bus.wind_source import ZenohWind

BROADCAST_WAIT_S = 5.0
"""Lockstep: how long a reset waits for the wind broadcast's models before flying the fallback."""

_MAX_BATCH = 50
"""Real time: at most this many control periods per loop turn, so input is read between batches."""
_MAX_LAG_S = 1.0
"""Real time: beyond this lag the plant gives up catching up (overload) and re-anchors its clock."""
_MAX_WAIT_S = 0.05
"""Upper bound of any wait, so a stop request is seen promptly."""
_BATCH_DATAGRAMS = 4
"""Datagrams read per endpoint into one batch; an endpoint with more waiting (a flood) then gets its
own bounded poll (`VehicleEndpoint.poll`: count and wall-time budget)."""
_BATCH_MIN = 4
"""From this many datagrams on unsigned links, a batch's commands are decoded together
(`link.decode_commands`, one compiled scan); fewer are cheaper through pymavlink one by one."""
_BATCH_MIN_BYTES = 80
"""The same from this many bytes (2 THRUST_TORQUE_TARGETs): one datagram holding the commands of
several vehicles (routing) is worth the compiled scan too (`benchmarks/bench_commands.py`: per
datagram 33 against 43 us at 2 wrenches, 37 against 56 at 3; about even at 1)."""


class Server:
    """Hosts the plant and its vehicles' endpoints; `run` until `stop` is set. Also the vehicles'
    shared `Environment` (wind source and seed)."""

    def __init__(self, cfg: PlantConfig, broadcast_wind: ZenohWind | None = None,
                 report: Callable[[str], None] | None = None) -> None:
        """`report`: one line for the operator (a compilation that takes a while)."""
        self.cfg = cfg
        self._seed = cfg.seed
        self.broadcast_wind = broadcast_wind
        """The Zenoh wind broadcast: when given, the vehicles fly it; the configured wind is its fallback."""
        self.plant = Plant([v.params for v in cfg.vehicles], [v.initial for v in cfg.vehicles],
                           physics_dt_s=cfg.physics_dt_s)
        self.fleet = Fleet(self.plant, cfg.vehicles, self, cfg.control_period_s, origin=cfg.origin)
        self.autopilots = self.fleet.autopilots
        self._rebuild_wind()
        self._rebuild_sensors()
        self.endpoints: list[VehicleEndpoint] = []
        for v, ap in zip(cfg.vehicles, self.autopilots, strict=True):
            try:
                self.endpoints.append(VehicleEndpoint(v, ap, cfg.lockstep, self.request_reset, cfg.loss_rate,
                                                     cfg.loss_seed, cfg.gps, len(cfg.vehicles) > 10,
                                                     cfg.status_period_s))
            except OSError as exc:
                self.close()
                raise OSError(exc.errno, f"vehicle sysid {v.sysid}: cannot bind udp {v.host}:{v.port}: "
                                         f"{exc.strerror or exc}") from None
        # Command routing: a message received on an unsigned vehicle's port and targeted at another
        # unsigned vehicle of the process is that vehicle's (`VehicleEndpoint.routed`). Signed links
        # keep their own port: no message reaches one, nor leaves one, by another vehicle's key.
        router = {ep.sysid: ep for ep in self.endpoints if ep.link.signing is None}
        self._routing = len(router) > 1
        self._index_of = np.full(256, -1, np.int64)
        """System id -> index of an unsigned vehicle (-1: none), for the owner of a routed wrench."""
        if self._routing:
            for ep in router.values():
                ep.router = router
                self._index_of[ep.sysid] = ep.ap.i
        self._owner_of = [np.array([ep.ap.i], np.int64) for ep in self.endpoints]
        """Per vehicle index, the `decode_commands` owner of a batch of one datagram received by it."""
        self._seq = np.zeros(len(self.endpoints), np.uint8)
        self._links = [ep.link for ep in self.endpoints]
        self._all_unsigned = all(lk.signing is None for lk in self._links)
        self._sysids = np.array([ep.sysid for ep in self.endpoints], np.uint8)
        self._compids = np.array([ep.compid for ep in self.endpoints], np.uint8)
        self._reset_request: tuple[bool, int | None] = (False, None)
        self._selector = selectors.DefaultSelector()
        for ep in self.endpoints:
            self._selector.register(ep.fileno(), selectors.EVENT_READ, ep)
        self.periods = 0
        """Control periods since the last reset."""
        self.spin = SpinBudget(cfg.lockstep_spin_s)
        """Lockstep: how long to poll for the commands before sleeping (none on a busy machine)."""
        self._codec_traced = False
        with BootBeacon([ep.link for ep in self.endpoints], report):  # heartbeats while the kernels compile
            warm_up(self.plant.params[0], self.cfg, self)

    # --- Environment ------------------------------------------------------------------------------

    @property
    def seed(self) -> int:
        return self._seed

    def set_seed(self, seed: int) -> None:
        self._seed = seed
        self._rebuild_wind()
        self._rebuild_sensors()

    def wind_changed(self) -> None:
        self._rebuild_wind()

    def sensors_changed(self) -> None:
        self._rebuild_sensors()

    def _rebuild_sensors(self) -> None:
        """The vehicles' sensors (SIM_SNS_*), seeded as the in-process path seeds them (the run's seed,
        the system id), one sample per control period: the telemetry is what they measure."""
        self.plant.sensors = Sensors([ap.sensors for ap in self.autopilots], self._seed,
                                     [v.sysid for v in self.cfg.vehicles], self.cfg.control_period_s)

    def _rebuild_wind(self) -> None:
        winds = [ap.wind for ap in self.autopilots]
        calm = all(w.speed_mps == 0.0 and w.noise_mps == 0.0 and w.vertical_mps == 0.0 for w in winds)
        # The noise is a pure function of (seed, system id, time bin): rebuilding changes nothing else,
        # and a vehicle meets the same gusts whichever process (or the in-process path) hosts it.
        configured = NoWind() if calm else PaperWind(winds, self._seed, [v.sysid for v in self.cfg.vehicles])
        if self.broadcast_wind is None:
            self.plant.wind = configured
        else:
            self.broadcast_wind.set_fallback(configured)
            self.plant.wind = self.broadcast_wind

    # --- control ----------------------------------------------------------------------------------

    def request_reset(self, seed: int | None) -> None:
        """Done after the current batch of messages, so the COMMAND_ACK goes out first."""
        self._reset_request = (True, seed)

    def _do_reset(self, now: float) -> None:
        _, seed = self._reset_request
        self._reset_request = (False, None)
        if seed is not None:
            self._seed = seed
        self._rebuild_sensors()
        self.plant.reset()
        for ap in self.autopilots:
            ap.reset()
        self._rebuild_wind()
        # Lockstep must fly the broadcast model from t = 0, not whatever arrives mid-run.
        if (self.broadcast_wind is not None and self.cfg.lockstep
                and not self.broadcast_wind.wait_for_models(BROADCAST_WAIT_S)):
            missing = self.broadcast_wind.missing()
            # Not silent: this run's flight is not the scenario's (no wind service, or one that failed).
            print(f"sitl-plant: warning: no wind broadcast for system ids {missing} after "
                  f"{BROADCAST_WAIT_S:g} s: they fly the configured wind", file=sys.stderr, flush=True)
            for ep in self.endpoints:
                if ep.sysid in missing:
                    ep.notify(SEV_WARNING, "no wind broadcast: flying the configured wind")
        self.plant.wind_now = self.plant.wind.wind_enu(0.0, self.plant.state[:, 0:3])
        self.periods = 0
        for ep in self.endpoints:
            ep.prev_frame_us = ep.frame_us = None
            ep.notify(SEV_WARNING, f"simulation reset, seed {self._seed}")

    def _control_period(self, now: float, realtime: bool) -> None:
        self.fleet.control(now, realtime)
        self.plant.step(self.cfg.steps_per_control)
        self.fleet.after_step()
        self.periods += 1

    def _send_frames(self, now: float) -> None:
        """Every vehicle's frame: packed for all unsigned links in one call (fastcodec, the links'
        own sequence numbers), signed links each through `Link.pack` with signing. The frames of
        unsigned links with the same destinations go out as one datagram (`link.send_batched`)."""
        eps = self.endpoints
        frames = fleet_frames(self.plant)
        seq = self._seq
        links = self._links
        for i, link in enumerate(links):
            seq[i] = link.tx.seq
        buf, offsets = frames.pack(seq, self._sysids, self._compids)
        view = memoryview(buf)
        bounds = offsets.tolist()
        after = seq.tolist()
        first = links[0]
        peer, out = first.peer, first.out
        if self._all_unsigned and peer is not None and all(lk.peer == peer and lk.out == out for lk in links):
            # The common case, a station on one socket: the groups below are one, every frame in order.
            for i, ep in enumerate(eps):
                ep.new_frame(frames, i, now)
                links[i].tx.seq = after[i]
            send_run(links, buf, bounds, first.destinations())
            self._flush_events(now)
            return
        groups = {}
        for i, ep in enumerate(eps):
            ep.new_frame(frames, i, now)
            link = ep.link
            if link.signing is not None:
                link.send_payloads(ep.frame)
            elif link.peer is not None or link.out is not None:  # else nothing is sent, no seq is used
                link.tx.seq = after[i]
                groups.setdefault(tuple(link.destinations()), []).append((link, view[bounds[i]:bounds[i + 1]]))
        send_batched(groups)
        self._flush_events(now)

    def _flush_events(self, now: float) -> None:
        """Each vehicle's events (STATUSTEXT), after its frame."""
        for ep in self.endpoints:
            ap = ep.ap
            if ap.events or ap.news:
                ep.flush_events(now)

    def _poll(self, timeout: float) -> None:
        ready = self._selector.select(max(timeout, 0.0))
        if ready:
            self._receive([key.data for key, _ in ready], time.monotonic())

    def _receive(self, eps: list[VehicleEndpoint], now: float) -> None:
        """Read what waits on these endpoints, decode it as one batch, handle it per endpoint in
        arrival order (the same handling as `VehicleEndpoint.poll`)."""
        batch: list[tuple[VehicleEndpoint, list[tuple[tuple[str, int], bytes]]]] = []
        flooded = []
        unsigned: list[bytes] = []
        size = 0
        for ep in eps:
            got = ep.link.read(_BATCH_DATAGRAMS)
            if got:
                batch.append((ep, got))
                if len(got) == _BATCH_DATAGRAMS:
                    flooded.append(ep)
                if ep.link.signing is None:
                    for _, data in got:
                        unsigned.append(data)
                        size += len(data)
        if not batch:
            return
        fast = None
        if len(unsigned) >= _BATCH_MIN or size >= _BATCH_MIN_BYTES:
            try:
                cmds = self._decode(batch, unsigned)
                if len(unsigned) == sum(len(got) for _, got in batch) and apply_ordinary(
                        self.endpoints, self.fleet, [ep for ep, got in batch for _ in got],
                        [addr for _, got in batch for addr, _ in got], cmds, self.cfg.lockstep, now):
                    for ep in flooded:
                        ep.poll(now)
                    return
                fast = self._premixed(cmds)
            except Exception:  # a codec bug must not stop the plant: the slow path decodes everything
                if not self._codec_traced:
                    self._codec_traced = True
                    traceback.print_exc(file=sys.stderr)
        k = 0
        for ep, got in batch:
            new_peer = False
            unsigned_link = ep.link.signing is None
            for addr, data in got:
                cmds = None
                if unsigned_link:
                    if fast is not None:
                        cmds = fast[k]
                    k += 1
                new_peer |= ep.datagram(addr, data, now, cmds)
            ep.finish_poll(now, new_peer)
        for ep in flooded:
            ep.poll(now)

    def _decode(self, batch: list[tuple[VehicleEndpoint, list[tuple[tuple[str, int], bytes]]]],
                unsigned: list[bytes]) -> CommandBatch:
        """`decode_commands` of the unsigned links' datagrams, each wrench for the vehicle it is routed
        to: its target when that is an unsigned vehicle of the process, else the receiving vehicle."""
        if len(batch) == 1 and len(unsigned) == 1:  # the lockstep period: one datagram, on one link
            owner = self._owner_of[batch[0][0].ap.i]
        else:
            owner = np.array([ep.ap.i for ep, got in batch if ep.link.signing is None for _ in got], np.int64)
        return decode_commands(unsigned, owner, self._index_of if self._routing else None)

    def _premixed(self, cmds: CommandBatch) -> list[list[FastCommand] | None]:
        """The batch's commands per datagram, the wrenches mixed for all at once (`Fleet.premix`)."""
        if cmds.wrenches:
            for c, pre in zip(cmds.wrenches, self.fleet.premix(cmds.vehicle, cmds.thrust, cmds.torque_flu),
                              strict=True):
                c.premixed = pre
        return cmds.per_datagram

    # --- the loop -----------------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        if self.cfg.lockstep:
            self._run_lockstep(stop)
        else:
            self._run_realtime(stop)

    def _run_realtime(self, stop: threading.Event) -> None:
        cp = self.cfg.control_period_s
        per_tel = self.cfg.controls_per_telemetry
        house = Housekeeping(self)
        anchor = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            deadline = anchor + (self.periods + 1) * cp
            self._poll(min(deadline - now, _MAX_WAIT_S))
            now = time.monotonic()
            if self._reset_request[0]:
                self._do_reset(now)
                anchor = now
                self._send_frames(now)
            due = int((now - anchor) / cp) - self.periods
            if due * cp > _MAX_LAG_S:
                anchor = now - self.periods * cp
                for ep in self.endpoints:
                    ep.notify(SEV_WARNING, f"overload: sim time {due * cp:.1f} s behind, skipped")
                due = 0
            telemetry = False
            for _ in range(min(due, _MAX_BATCH)):
                self._control_period(now, realtime=True)
                telemetry |= self.periods % per_tel == 0
            if telemetry:  # after a catch-up batch only the newest frame is worth sending
                self._send_frames(now)
            house.tick(now)

    def _run_lockstep(self, stop: threading.Event) -> None:
        house = Housekeeping(self)
        keep = self.cfg.keepalive_s
        self._send_frames(time.monotonic())
        while not stop.is_set():
            now = time.monotonic()
            if all(ep.has_command for ep in self.endpoints):
                self._control_period(now, realtime=False)
                self._send_frames(now)
                timeout = _MAX_WAIT_S
            else:
                for ep in self.endpoints:
                    ep.keepalive(now, keep)
                oldest = min(ep.last_frame_wall for ep in self.endpoints if not ep.has_command)
                timeout = min(oldest + keep - now, _MAX_WAIT_S)
            house.tick(now)
            if not self._spin(now):
                self._poll(timeout)
            if self._reset_request[0]:
                now = time.monotonic()
                self._do_reset(now)
                self._send_frames(now)

    def _spin(self, now: float) -> bool:
        """Lockstep: poll without sleeping for up to spin_s, so an answer that comes quickly is read
        at once (a sleeping process wakes up tens of microseconds later, with cold caches). True if
        every vehicle then has its command."""
        end = now + self.spin.spin_s()
        eps = self.endpoints
        select = self._selector.select
        routing = self._routing
        while True:
            # One epoll call finds what has arrived (not a failing recvfrom per waiting vehicle). With
            # routing, any port may carry a waiting vehicle's command.
            ready = [key.data for key, _ in select(0) if routing or not key.data.has_command]
            if ready:
                self._receive(ready, now)
            if self._reset_request[0] or all(ep.has_command for ep in eps):
                return True
            now = time.monotonic()
            if now >= end:
                return False

    def close(self) -> None:
        for ep in self.endpoints:
            ep.close()
        sel = getattr(self, "_selector", None)
        if sel is not None:
            sel.close()

    def __enter__(self) -> Server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_in_thread(server: Server) -> tuple[threading.Thread, threading.Event]:
    """Start `server.run` in a daemon thread; set the event and join the thread to stop it."""
    stop = threading.Event()
    th = threading.Thread(target=server.run, args=(stop,), name="sitl-plant", daemon=True)
    th.start()
    return th, stop

