"""Process lifecycle helpers for command-line programs that a supervisor (such as a launcher)
starts: exit when the supervisor dies, and bounded closes of what can hang."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable


def watch_parent(grace_s: float) -> None:
    """Exit (os._exit(0)) at the latest grace_s after the process that started this one died. The
    supervisor's death signal (PR_SET_PDEATHSIG) asks for a clean stop first; this is the backstop
    when a native call (a Zenoh session whose peers died with the parent) keeps the main thread from
    ever finishing it."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.25)
        time.sleep(grace_s)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def close_within(close: Callable[[], None], timeout_s: float) -> bool:
    """Run close() in a daemon thread; whether it finished within timeout_s."""
    t = threading.Thread(target=close, daemon=True)
    t.start()
    t.join(timeout_s)
    return not t.is_alive()


def exit_reason(returncode: int) -> str:
    """How a child process ended, from its return code (`subprocess.Popen.returncode`)."""
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exited with code {returncode}"
