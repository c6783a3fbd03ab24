"""What a link counts and reports: its statistics, injected loss, rate-limited reports of refusals."""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from mavlink_dialect import mavlink
from mavlink_dialect.signing import Verdict
from sitl_plant.wire.values import Message


@dataclass
class LinkStats:
    """Receiver counters, cumulative since start. The SKEIN_LINK_STATS fields have its field names;
    stale lockstep commands (also counted as refused), datagrams read and internal errors are local."""

    rx_frames: int = 0
    bad_frames: int = 0
    wrong_target: int = 0
    bad_values: int = 0
    saturated_commands: int = 0
    refused_commands: int = 0
    unknown_messages: int = 0
    unsigned_frames: int = 0
    bad_signatures: int = 0
    replayed_frames: int = 0
    injected_losses: int = 0
    stale_commands: int = 0
    rx_datagrams: int = 0
    """Datagrams read from the socket, before loss injection."""
    internal_errors: int = 0
    """Messages whose handler raised (a bug: reported, with its traceback on stderr once per type)."""


STATS_FIELDS = mavlink.MAVLink_skein_link_stats_message.fieldnames[1:]

REFUSAL_COUNTER = {Verdict.UNSIGNED: "unsigned_frames", Verdict.BAD_SIGNATURE: "bad_signatures",
                    Verdict.REPLAYED: "replayed_frames"}


class LossInjector:
    """Drops datagrams with probability `rate`, reproducibly per (seed, system id, direction)."""

    def __init__(self, rate: float, seed: int, sysid: int) -> None:
        self.rate = rate
        self._rx = random.Random(f"skein-loss:{seed}:{sysid}:rx")
        self._tx = random.Random(f"skein-loss:{seed}:{sysid}:tx")

    def drop_rx(self) -> bool:
        return self._rx.random() < self.rate

    def drop_tx(self) -> bool:
        return self._tx.random() < self.rate


class ReportLimiter:
    """STATUSTEXT for recurring problems: the first of a kind at once, then at most one summary per
    `interval_s` per kind, with the count of what it stands for."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._pending: dict[str, tuple[int, str, int]] = {}

    def report(self, kind: str, severity: int, text: str, now: float) -> tuple[int, str] | None:
        if now - self._last.get(kind, -math.inf) >= self.interval_s and kind not in self._pending:
            self._last[kind] = now
            return severity, text
        _, _, n = self._pending.get(kind, (severity, text, 0))
        self._pending[kind] = (severity, text, n + 1)
        return None

    def flush(self, now: float) -> list[tuple[int, str]]:
        out = []
        for kind, (sev, text, n) in list(self._pending.items()):
            if now - self._last.get(kind, -math.inf) >= self.interval_s:
                del self._pending[kind]
                self._last[kind] = now
                out.append((sev, f"x{n} {text}"))
        return out


_REFUSAL_LABEL = {Verdict.UNSIGNED: "unsigned", Verdict.BAD_SIGNATURE: "bad sig", Verdict.REPLAYED: "replayed"}


class RefusalReport:
    """STATUSTEXT for frames refused by signing: at most one per `interval_s`. A lone refusal names
    the message and its sender; more are summed up by reason."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self.interval_s = interval_s
        self.pending: dict[Verdict, int] = {}
        self._first: tuple[Verdict, str] | None = None
        self._last = -math.inf

    def add(self, verdict: Verdict, msg: Message) -> None:
        if not self.pending:
            self._first = verdict, f"{msg.get_type()} from {msg.get_srcSystem()}"
        self.pending[verdict] = self.pending.get(verdict, 0) + 1

    def text(self, now: float) -> str | None:
        """The report due now, if any (then pending is cleared)."""
        if not self.pending or now - self._last < self.interval_s:
            return None
        self._last = now
        if sum(self.pending.values()) == 1 and self._first is not None:
            verdict, what = self._first
            text = f"refused {_REFUSAL_LABEL[verdict]} {what}"
        else:
            text = "refused " + ", ".join(f"{n} {_REFUSAL_LABEL[v]}" for v, n in self.pending.items())
        self.pending.clear()
        return text
