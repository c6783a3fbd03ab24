"""Child processes of a run, supervised: started, their output drained and shown, stopped in every
outcome (the end, an error, Ctrl-C, SIGTERM) within a grace period, never outliving the supervisor."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import IO

from sitl_plant.common.lifecycle import exit_reason

STOP_GRACE_S = 5.0
"""After SIGTERM, how long a child may take to close its files before it is killed."""

POLL_S = 0.05

# Run in the child between fork and exec (as `python -c`): ask the kernel for SIGTERM when the
# launcher dies, give up if it already has, then become the real child (same pid).
_DIE_WITH_PARENT = ("import ctypes, os, sys; ctypes.CDLL(None).prctl(1, 15); "
                    "os.getppid() == int(sys.argv[1]) or sys.exit(143); os.execv(sys.argv[2], sys.argv[2:])")


class LaunchError(RuntimeError):
    """The run cannot go on; the message names the child at fault and why."""


@dataclass
class Child:
    """One process of the run: its command line and, once started, what it said."""

    name: str
    args: list[str]
    on_line: Callable[[str], None] | None = None
    """Called with each line the child writes on stderr (from a reader thread)."""
    capture_stdout: bool = False
    proc: subprocess.Popen[str] | None = None
    stderr_tail: deque[str] = field(default_factory=lambda: deque(maxlen=20))
    stdout_lines: list[str] = field(default_factory=list)
    readers: list[threading.Thread] = field(default_factory=list)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def exit_reason(self) -> str:
        assert self.proc is not None and self.proc.returncode is not None
        return exit_reason(self.proc.returncode)

    def last_words(self) -> str:
        for t in self.readers:  # the child has exited: its pipes end soon
            t.join(1.0)
        lines = [ln for ln in self.stderr_tail if ln and not ln.startswith("{")]
        return lines[-1] if lines else "(no message)"


class Supervisor:
    """Starts children, watches them, and always stops them (SIGTERM, then SIGKILL)."""

    def __init__(self) -> None:
        self.children: list[Child] = []

    def start(self, child: Child, extra: Sequence[str] = ()) -> Child:
        """Start `child` (its args, then `extra`) with its stderr (and stdout if captured) read by threads."""
        args = [*child.args, *extra]
        if sys.platform == "linux":
            args = [sys.executable, "-c", _DIE_WITH_PARENT, str(os.getpid()), *args]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}  # progress lines as they are written
        # A session of its own: the terminal's Ctrl-C reaches the launcher only, which stops the
        # children in order (the station closes its log) instead of all dying at once.
        child.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL,
                                      stdout=subprocess.PIPE if child.capture_stdout else subprocess.DEVNULL,
                                      stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
        self.children.append(child)
        assert child.proc.stderr is not None
        streams: list[tuple[IO[str], Callable[[str], None]]] = [(child.proc.stderr, lambda ln: _on_stderr(child, ln))]
        if child.capture_stdout:
            assert child.proc.stdout is not None
            streams.append((child.proc.stdout, child.stdout_lines.append))
        for stream, sink in streams:
            t = threading.Thread(target=_drain, args=(stream, sink), name=f"drain {child.name}", daemon=True)
            t.start()
            child.readers.append(t)
        return child

    def failed(self, ignore: Child | None = None) -> Child | None:
        """The first child (other than `ignore`) that has exited, if any."""
        for c in self.children:
            if c is not ignore and c.proc is not None and c.proc.poll() is not None:
                return c
        return None

    def stop_all(self) -> None:
        """SIGTERM to every child still running, then SIGKILL to those still there after STOP_GRACE_S."""
        with _ignoring_interrupts():  # a second Ctrl-C (or SIGTERM) must not cut the clean-up short
            for c in self.children:
                if c.proc is not None and c.proc.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        c.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + STOP_GRACE_S
            for c in self.children:
                if c.proc is None:
                    continue
                try:
                    c.proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        c.proc.kill()
                    c.proc.wait(timeout=STOP_GRACE_S)


def _drain(stream: IO[str], sink: Callable[[str], None]) -> None:
    with contextlib.suppress(ValueError, OSError):  # the pipe closed under us at shutdown
        for line in stream:
            sink(line.rstrip("\n"))


def _on_stderr(child: Child, line: str) -> None:
    child.stderr_tail.append(line)
    if child.on_line is not None:
        child.on_line(line)


@contextlib.contextmanager
def _ignoring_interrupts() -> Iterator[None]:
    """SIGINT and SIGTERM ignored for the duration (main thread only: elsewhere signals cannot be set)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
