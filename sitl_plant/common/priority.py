"""Real-time scheduling for a control loop (`--rt-priority N`): SCHED_FIFO at priority N for the
thread that calls it, and for nothing else.

On a 2-core machine a real-time run shares the cores between the plant, the station, the log's
writer and Zenoh's threads; under the default policy a control loop that wakes for its period can
wait behind any of them, which is most of the real-time misses that remain (docs/reliability.md).
Under SCHED_FIFO the loop runs as soon as it wakes. Only the calling thread changes: Zenoh's
threads and the log's writer stay under the default policy, and SCHED_RESET_ON_FORK makes every
thread or process the loop starts later begin under it again. A FIFO thread that never blocks could
starve the machine: the loops that take it block for every period (a real-time plant or station),
and Linux keeps 5 % of each second for the others (kernel.sched_rt_runtime_us).
"""

from __future__ import annotations

import os

MIN_PRIORITY, MAX_PRIORITY = 1, 99


class PriorityError(Exception):
    """A priority that is out of range, or that the system refuses; the message says which and why."""


def check_priority(priority: int, option: str = "--rt-priority") -> int:
    if not MIN_PRIORITY <= priority <= MAX_PRIORITY:
        raise PriorityError(f"{option}: must be {MIN_PRIORITY}..{MAX_PRIORITY} (a SCHED_FIFO priority), got {priority}")
    return priority


def run_at_priority(priority: int, option: str = "--rt-priority") -> str:
    """Put the calling thread under SCHED_FIFO at `priority`; what it runs at now (read back), for a
    log line. A PriorityError when the system refuses (no root, no CAP_SYS_NICE, RLIMIT_RTPRIO)."""
    check_priority(priority, option)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except PermissionError as exc:
        raise PriorityError(f"{option} {priority}: the system refused real-time scheduling ({exc.strerror}): run as "
                            f"root, or give the program CAP_SYS_NICE or a real-time limit of at least {priority} "
                            "(ulimit -r)") from None
    except OSError as exc:
        raise PriorityError(f"{option} {priority}: real-time scheduling failed ({exc.strerror or exc})") from None
    policy = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
    got = os.sched_getparam(0).sched_priority
    name = "SCHED_FIFO" if policy == os.SCHED_FIFO else f"policy {policy}"
    return f"control loop at real-time priority {got} ({name})"
