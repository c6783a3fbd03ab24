"""The plant process's wall-clock periodic messages (HEARTBEAT, SYS_STATUS + SKEIN_LINK_STATS, VFR_HUD,
the streams of SET_MESSAGE_INTERVAL), each spread over its period so a many-vehicle process sends a
few datagrams at a time."""

from __future__ import annotations

import time
from typing import Protocol

import numpy as np

from sitl_plant.config import PlantConfig
from sitl_plant.wire.endpoint import VehicleEndpoint


class Host(Protocol):
    """What housekeeping needs of the plant process (`Server`)."""

    cfg: PlantConfig
    endpoints: list[VehicleEndpoint]


SLOTS = 10
"""Wall-clock messages of a many-vehicle process go out in this many groups per period (vehicle k
in group k * slots // n, all of them at the start): a few datagrams at a time, not n at once."""


class Rota:
    """When each vehicle is due one periodic message: vehicle k every `period`, in its group's phase.
    A vehicle late by more than a period is sent once and resumes its phase (no burst)."""

    def __init__(self, n: int, period: float, now: float) -> None:
        slots = min(n, SLOTS)
        self.period = period
        self.next = now - period * ((np.arange(n) * slots) // n) / slots  # all due now, then spread
        self.soonest = float(self.next.min())

    def due(self, now: float) -> list[int]:
        if now < self.soonest:
            return []
        idx = np.flatnonzero(self.next <= now)
        self.next[idx] += self.period * (np.floor((now - self.next[idx]) / self.period) + 1.0)
        self.soonest = float(self.next.min())
        return idx.tolist()  # type: ignore[no-any-return]


class Housekeeping:
    """Wall-clock periodic messages: HEARTBEAT, SYS_STATUS + SKEIN_LINK_STATS (+ rate-limited
    STATUSTEXT summaries), VFR_HUD, each spread over its period (`Rota`). Load = share of wall
    time not spent waiting, per mille, measured every status period."""

    def __init__(self, server: Host) -> None:
        self.s = server
        cfg = server.cfg
        now = time.monotonic()
        n = len(server.endpoints)
        self.hb = Rota(n, cfg.heartbeat_period_s, now)
        self.status = Rota(n, cfg.status_period_s, now)
        hud = cfg.hud_period
        self.hud = Rota(n, hud, now) if hud > 0 else None
        self.next_load = now
        self.load = 0
        self.streams_soonest = now
        self._cpu0, self._wall0 = time.thread_time(), now

    def tick(self, now: float) -> None:
        eps = self.s.endpoints
        for i in self.hb.due(now):
            eps[i].send_heartbeat()
        if now >= self.next_load:
            nxt = self.next_load + self.s.cfg.status_period_s
            self.next_load = nxt if nxt > now else now + self.s.cfg.status_period_s
            cpu = time.thread_time()
            self.load = round(1000 * (cpu - self._cpu0) / max(now - self._wall0, 1e-9))
            self._cpu0, self._wall0 = cpu, now
        for i in self.status.due(now):
            eps[i].send_status(now, self.load)
        if now >= self.streams_soonest:
            for ep in eps:
                if now >= ep.streams.soonest:
                    ep.send_streams(now)
            self.streams_soonest = min(ep.streams.soonest for ep in eps)
        if self.hud is not None:
            for i in self.hud.due(now):
                eps[i].send_hud()
