"""Ctrl-C and SIGTERM as KeyboardInterrupt, but never in the middle of a write that must be whole.

Python raises KeyboardInterrupt wherever the main thread happens to be when the signal comes. In the
middle of a log write that loses data: the MCAP writer takes the open chunk's bytes, compresses them
and only then writes the chunk, so an interrupt raised right after the compression (where a signal
that came during it is handled) drops the whole chunk, up to half a second of steps, while the file
still closes properly. `handler` defers the interrupt to the end of the `whole` call in progress.
"""

from __future__ import annotations

import contextlib
import functools
import signal
import threading
from collections.abc import Callable, Iterator
from typing import ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")


class _State(threading.local):
    depth = 0
    """`whole` calls in progress in this thread."""
    pending = False
    """A signal came during one of them (the main thread's only: Python handles signals there)."""


_state = _State()


def handler(signum: int, frame: object) -> None:
    """A signal handler (SIGINT, SIGTERM): KeyboardInterrupt now, or at the end of the `whole` call
    the main thread is in."""
    if _state.depth:
        _state.pending = True
        return
    raise KeyboardInterrupt


@contextlib.contextmanager
def installed(*signals: int) -> Iterator[None]:
    """`handler` for these signals (SIGINT and SIGTERM by default) within the block, the previous
    handlers after it. Only the main thread has signal handlers: elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, handler) for sig in signals or (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, previous in old.items():
            signal.signal(sig, previous)


def whole(method: Callable[P, R]) -> Callable[P, R]:
    """`method` is never cut by `handler`'s KeyboardInterrupt: it comes when the call returns."""

    @functools.wraps(method)
    def call(*args: P.args, **kwargs: P.kwargs) -> R:
        state = _state
        state.depth += 1
        try:
            return method(*args, **kwargs)
        finally:
            state.depth -= 1
            if state.pending and not state.depth:
                state.pending = False
                raise KeyboardInterrupt  # the deferred interrupt, now that the write is whole

    return call
