"""Real-time flight: how well the ground station kept its control periods.

Per period the station records, for each live vehicle, the telemetry-to-command latency: from the
kernel's arrival stamp of the datagram holding the frame it used to the moment the whole batch of
commands was sent. A period is met when every live vehicle had a frame newer than the one of the
period before (nothing stale was flown) and every command was out within one control period of
the telemetry it answers (before the plant's next frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class DeadlineStats:
    """Collects `add` per control period; `summary` for the record's metadata and benchmarks."""

    periods: int = 0
    met: int = 0
    stale: int = 0
    """Periods flown with at least one vehicle's frame not renewed since the period before."""
    late: int = 0
    """Periods with a command out more than a control period after its telemetry."""
    _latency_s: list[np.ndarray] = field(default_factory=list, repr=False)

    def add(self, sent_at: float, frame_rx: np.ndarray, fresh: bool, period_s: float) -> None:
        """`sent_at` and the live vehicles' `frame_rx` on one clock (time.time())."""
        self.periods += 1
        on_time = not frame_rx.size or sent_at - float(frame_rx.min()) <= period_s
        self.stale += not fresh
        self.late += not on_time
        self.met += fresh and on_time
        if fresh and frame_rx.size:
            self._latency_s.append(sent_at - frame_rx)

    def summary(self) -> dict[str, float | int]:
        lat = np.concatenate(self._latency_s) * 1e3 if self._latency_s else np.array([np.nan])
        return {"periods": self.periods, "deadlines_met": self.met / self.periods if self.periods else 0.0,
                "stale_periods": self.stale, "late_periods": self.late,
                "p50_latency_ms": float(np.nanpercentile(lat, 50)), "p99_latency_ms": float(np.nanpercentile(lat, 99)),
                "max_latency_ms": float(np.nanmax(lat))}
