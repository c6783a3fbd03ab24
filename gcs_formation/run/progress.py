"""The progress line of `gcs-formation run` on stderr: simulated time, the station's state, the worst
formation error now and over the scored window."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import IO, Any


@dataclass
class ProgressBar:
    """One line on stderr: simulated time, the station's state and the worst formation error now and
    over the scored window (t >= metrics_from_s, before the landing). On a terminal it redraws in
    place; elsewhere a line every `every_s` of wall time."""

    duration_s: float
    metrics_from_s: float = 0.0
    stream: IO[str] = field(default_factory=lambda: sys.stderr)
    every_s: float = 2.0
    width: int = 30
    worst_m: float = 0.0
    _last_wall: float = -1e9
    _shown: bool = False

    def __call__(self, p: dict[str, Any]) -> None:
        t = float(p.get("t_s", 0.0))
        err = p.get("worst_error_m")
        if isinstance(err, int | float) and t >= self.metrics_from_s and p.get("state") != "landing":
            self.worst_m = max(self.worst_m, float(err))
        tty = self.stream.isatty()
        now = time.monotonic()
        if not tty and now - self._last_wall < self.every_s:
            return
        self._last_wall = now
        frac = min(max(t / self.duration_s, 0.0), 1.0) if self.duration_s > 0 else 1.0
        n = int(self.width * frac)
        now_cm = f"{100 * err:6.2f}" if isinstance(err, int | float) else "     -"
        text = (f"[{'#' * n}{'-' * (self.width - n)}] {t:6.2f}/{self.duration_s:g} s  {p.get('state', ''):<8} "
                f"worst formation error {now_cm} cm (max {100 * self.worst_m:.2f} cm from {self.metrics_from_s:g} s)")
        self.stream.write(("\r" + text) if tty else (text + "\n"))
        self.stream.flush()
        self._shown = True

    def close(self) -> None:
        if self._shown and self.stream.isatty():
            self.stream.write("\n")
            self.stream.flush()
