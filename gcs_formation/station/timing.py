"""Real-time flight: how well the ground station kept its control periods.

Per period the station records, for each live vehicle, the telemetry-to-command latency: from the
kernel's arrival stamp of the datagram holding the frame it used to the moment the whole batch of
commands was sent. A period is met when every live vehicle had a frame newer than the one of the
period before (nothing stale was flown) and every command was out within one control period of
the telemetry it answers (before the plant's next frame).

The latencies go into a histogram of 1 us bins (to 0.1 s, and one bin beyond), so that the memory
stays flat however long the flight: its percentiles are within 1 us of the exact ones; the largest
is kept exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

LATENCY_BIN_S, LATENCY_BINS = 1e-6, 100_000


@dataclass
class DeadlineStats:
    """Collects `add` per control period; `summary` for the record's metadata and benchmarks."""

    periods: int = 0
    met: int = 0
    stale: int = 0
    """Periods flown with at least one vehicle's frame not renewed since the period before."""
    late: int = 0
    """Periods with a command out more than a control period after its telemetry."""
    _hist: np.ndarray = field(default_factory=lambda: np.zeros(LATENCY_BINS + 1, np.int64), repr=False)
    _max_s: float = -np.inf

    def add(self, sent_at: float, frame_rx: np.ndarray, fresh: bool, period_s: float) -> None:
        """`sent_at` and the live vehicles' `frame_rx` on one clock (time.time())."""
        self.periods += 1
        on_time = not frame_rx.size or sent_at - float(frame_rx.min()) <= period_s
        self.stale += not fresh
        self.late += not on_time
        self.met += fresh and on_time
        if fresh and frame_rx.size:
            lat = sent_at - frame_rx
            self._max_s = max(self._max_s, float(lat.max()))
            bins = np.minimum((np.maximum(lat, 0.0) / LATENCY_BIN_S).astype(np.int64), LATENCY_BINS)
            np.add.at(self._hist, bins, 1)

    def percentile_ms(self, q: float) -> float:
        """The q-th percentile (0 to 100) of the latencies, in ms, to the middle of its 1 us bin
        (NaN when there are none; the largest when it lies beyond the histogram)."""
        n = int(self._hist.sum())
        if not n:
            return float("nan")
        b = int(np.searchsorted(np.cumsum(self._hist), min(n, int(np.floor(q / 100 * (n - 1))) + 1)))
        return 1e3 * self._max_s if b >= LATENCY_BINS else 1e3 * min((b + 0.5) * LATENCY_BIN_S, self._max_s)

    def summary(self) -> dict[str, float | int]:
        return {"periods": self.periods, "deadlines_met": self.met / self.periods if self.periods else 0.0,
                "stale_periods": self.stale, "late_periods": self.late,
                "p50_latency_ms": self.percentile_ms(50), "p99_latency_ms": self.percentile_ms(99),
                "max_latency_ms": 1e3 * self._max_s if np.isfinite(self._max_s) else float("nan")}
