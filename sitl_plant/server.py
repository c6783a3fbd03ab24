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
"""

from __future__ import annotations

import selectors
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from sitl_plant.autopilot import SEV_WARNING, Fleet
from sitl_plant.config import PlantConfig
from sitl_plant.link import VehicleEndpoint, frame_payloads
from sitl_plant.plant import Plant
from sitl_plant.wind import NoWind, PaperWind, WindParams

if TYPE_CHECKING:
    from sitl_plant.zenoh_wind import ZenohWind

BROADCAST_WAIT_S = 5.0
"""Lockstep: how long a reset waits for the wind broadcast's models before flying the fallback."""

_MAX_BATCH = 50
"""Real time: at most this many control periods per loop turn, so input is read between batches."""
_MAX_LAG_S = 1.0
"""Real time: beyond this lag the plant gives up catching up (overload) and re-anchors its clock."""
_MAX_WAIT_S = 0.05
"""Upper bound of any wait, so a stop request is seen promptly."""


class Server:
    """Hosts the plant and its vehicles' endpoints; `run` until `stop` is set. Also the vehicles'
    shared `Environment` (wind source and seed)."""

    def __init__(self, cfg: PlantConfig, broadcast_wind: ZenohWind | None = None) -> None:
        self.cfg = cfg
        self._seed = cfg.seed
        self.broadcast_wind = broadcast_wind
        """The Zenoh wind broadcast: when given, the vehicles fly it; the configured wind is its fallback."""
        self.plant = Plant([v.params for v in cfg.vehicles], [v.initial for v in cfg.vehicles],
                           physics_dt_s=cfg.physics_dt_s)
        self.fleet = Fleet(self.plant, cfg.vehicles, self, cfg.control_period_s)
        self.autopilots = self.fleet.autopilots
        self._rebuild_wind()
        self.endpoints: list[VehicleEndpoint] = []
        for v, ap in zip(cfg.vehicles, self.autopilots, strict=True):
            try:
                self.endpoints.append(VehicleEndpoint(v, ap, cfg.lockstep, self.request_reset, cfg.loss_rate,
                                                     cfg.loss_seed))
            except OSError as exc:
                self.close()
                raise OSError(exc.errno, f"vehicle sysid {v.sysid}: cannot bind udp {v.host}:{v.port}: "
                                         f"{exc.strerror or exc}") from None
        self._reset_request: tuple[bool, int | None] = (False, None)
        self._selector = selectors.DefaultSelector()
        for ep in self.endpoints:
            self._selector.register(ep.fileno(), selectors.EVENT_READ, ep)
        self.periods = 0
        """Control periods since the last reset."""
        self._warm_up()

    def _warm_up(self) -> None:
        """Run every compiled kernel once on a scratch plant: the first call loads or compiles it
        (up to seconds without numba's cache), which must not happen inside the real-time loop."""
        scratch = Plant([self.plant.params[0]], physics_dt_s=self.cfg.physics_dt_s)
        scratch.wind = PaperWind([WindParams(speed_mps=1.0)])
        fleet = Fleet(scratch, self.cfg.vehicles[:1], self, self.cfg.control_period_s)
        ap = fleet.autopilots[0]
        ap.arm(0.0)
        ap.command_wrench(scratch.params[0].hover_thrust_n * 1.5, np.array([0.01, 0.0, 0.0]), 0.0)
        fleet.control(1e9, realtime=True)  # failsafe: attitude controller, allocation
        scratch.step(2)
        fleet.after_step()
        frame_payloads(scratch, fleet.autopilots)

    # --- Environment ------------------------------------------------------------------------------

    @property
    def seed(self) -> int:
        return self._seed

    def set_seed(self, seed: int) -> None:
        self._seed = seed
        self._rebuild_wind()

    def wind_changed(self) -> None:
        self._rebuild_wind()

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
        self.plant.reset()
        for ap in self.autopilots:
            ap.reset()
        self._rebuild_wind()
        if self.broadcast_wind is not None and self.cfg.lockstep:
            # Lockstep must fly the broadcast model from t = 0, not whatever arrives mid-run.
            self.broadcast_wind.wait_for_models(BROADCAST_WAIT_S)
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
        t_us, frames = frame_payloads(self.plant, self.autopilots)
        for ep, frame in zip(self.endpoints, frames, strict=True):
            ep.send_frame(t_us, frame, now)
            if ep.ap.events:
                ep.flush_events(now)

    def _poll(self, timeout: float) -> None:
        ready = self._selector.select(max(timeout, 0.0))
        now = time.monotonic()
        for key, _ in ready:
            key.data.poll(now)

    # --- the loop -----------------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        if self.cfg.lockstep:
            self._run_lockstep(stop)
        else:
            self._run_realtime(stop)

    def _run_realtime(self, stop: threading.Event) -> None:
        cp = self.cfg.control_period_s
        per_tel = self.cfg.controls_per_telemetry
        house = _Housekeeping(self)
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
        house = _Housekeeping(self)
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
        end = now + self.cfg.lockstep_spin_s
        eps = self.endpoints
        while True:
            for ep in eps:
                if not ep.has_command:
                    ep.poll(now)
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


class _Housekeeping:
    """Wall-clock periodic messages: HEARTBEAT, SYS_STATUS + SKEIN_LINK_STATS (+ rate-limited
    STATUSTEXT summaries), VFR_HUD. Load = share of wall time not spent waiting, per mille."""

    def __init__(self, server: Server) -> None:
        self.s = server
        now = time.monotonic()
        self.next_hb = self.next_status = self.next_hud = now
        self._cpu0, self._wall0 = time.thread_time(), now

    @staticmethod
    def _due(t_next: float, period: float, now: float) -> float | None:
        if now < t_next:
            return None
        nxt = t_next + period
        return nxt if nxt > now else now + period  # after a stall: resume the rate, no burst

    def tick(self, now: float) -> None:
        cfg = self.s.cfg
        nxt = self._due(self.next_hb, cfg.heartbeat_period_s, now)
        if nxt is not None:
            self.next_hb = nxt
            for ep in self.s.endpoints:
                ep.send_heartbeat()
        nxt = self._due(self.next_status, cfg.status_period_s, now)
        if nxt is not None:
            self.next_status = nxt
            cpu = time.thread_time()
            load = round(1000 * (cpu - self._cpu0) / max(now - self._wall0, 1e-9))
            self._cpu0, self._wall0 = cpu, now
            for ep in self.s.endpoints:
                ep.send_status(now, load)
        if cfg.hud_period_s > 0:
            nxt = self._due(self.next_hud, cfg.hud_period_s, now)
            if nxt is not None:
                self.next_hud = nxt
                for ep in self.s.endpoints:
                    ep.send_hud()


def run_in_thread(server: Server) -> tuple[threading.Thread, threading.Event]:
    """Start `server.run` in a daemon thread; set the event and join the thread to stop it."""
    stop = threading.Event()
    th = threading.Thread(target=server.run, args=(stop,), name="sitl-plant", daemon=True)
    th.start()
    return th, stop

