"""The lockstep hand-over's spin: how long to poll for the other side's answer before sleeping.

Spinning pays when the answer comes within it: a sleeping process wakes tens of microseconds later,
with cold caches. It costs when the machine has more runnable work than cores: the spinner then
holds a core that the other side of the hand-over, or another program, needs, and a run beside one
busy program collapses to a fraction of its speed. So the spin looks at the machine's load, the
tasks runnable right now (`procs_running` of /proc/stat, read every SAMPLE_EVERY waits and
smoothed): it spins while they fit in the cores and blocks at once when they do not. Timing only:
what is exchanged, and so every result, is the same bit for bit.
"""

from __future__ import annotations

import os

SAMPLE_EVERY = 32
"""Waits between two readings of the load (a reading costs about 20 us)."""
SMOOTHING = 0.25
"""Weight of the newest reading in the load's running average."""
SPARE = 0.75
"""Runnable tasks beyond the cores, on average, that still leave spinning worth it (kernel threads
and the like come and go; a busy program is a whole task more)."""


def runnable_tasks() -> int | None:
    """Tasks running or waiting for a core right now, this one included (None where unknown)."""
    try:
        with open("/proc/stat", "rb") as f:
            for line in f:
                if line.startswith(b"procs_running"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


class SpinBudget:
    """Per wait, `spin_s()`: the seconds to poll before sleeping. The ceiling while the machine's
    runnable tasks fit in its cores (the hand-over's two sides, running or spinning, and less than
    one more on average), 0 when they do not."""

    def __init__(self, ceiling_s: float, cores: int | None = None) -> None:
        self.ceiling_s = max(0.0, float(ceiling_s))
        self.cores = cores or os.cpu_count() or 1
        self.load = 0.0
        """The smoothed count of runnable tasks."""
        self._waits = 0

    def spin_s(self) -> float:
        if self.ceiling_s == 0.0:
            return 0.0
        if self._waits % SAMPLE_EVERY == 0:
            n = runnable_tasks()
            if n is not None:
                self.load += SMOOTHING * (n - self.load)
        self._waits += 1
        return self.ceiling_s if self.load <= self.cores + SPARE else 0.0
