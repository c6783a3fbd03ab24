"""The project's one way to compile a kernel: numba's `njit` with its on-disk cache, each kernel
compiled by one process at a time.

After an install the cache is empty, and `run` starts its plants, its station and its wind service
at once: each would compile the same kernels (a plant's take about 45 s of CPU), three or four times
over on two cores. With a lock file per kernel beside its cache entries, a process that misses the
cache holds the kernel's lock while it compiles and saves it; one that wants the same kernel
meanwhile waits, then loads what the first one saved, and the processes' different kernels still
compile side by side. Locks are taken along the call graph, callers before callees, which has no
cycles, so two processes cannot wait for each other. A compile lets go of its lock when it ends,
saved or failed; a holder that dies releases it; one that holds it past `LOCK_WAIT_S` (stopped, say)
is ignored, and the waiter compiles the kernel itself.
The machine code is numba's, unchanged: only who compiles it, and when, differs.

This package is the bottom of the three, so the plant's and the station's kernels use it too.
"""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Callable
from typing import Any

from numba import njit
from numba.core.caching import FunctionCache
from numba.core.compiler_lock import global_compiler_lock

LOCK_WAIT_S = 120.0
"""The longest a process waits for another one's compile of a kernel before compiling it itself."""
_POLL_S = 0.02


class _OneCompilerCache(FunctionCache):
    """numba's per-function cache, with the kernel's lock held from a miss until the compile of that
    signature ends (saved or failed: `release`)."""

    def __init__(self, py_func: Callable[..., Any]) -> None:
        super().__init__(py_func)
        # numba's own file name for the kernel (module, name, first line): unique in the directory.
        name = f"{py_func.__module__}.{py_func.__qualname__}-{py_func.__code__.co_firstlineno}"
        self._lock_path = os.path.join(self.cache_path, f"{name}.lock")
        self._held: int | None = None
        self._held_for: Any = None
        """The signature whose miss took the lock."""

    def load_overload(self, sig: Any, target_context: Any) -> Any:
        got = super().load_overload(sig, target_context)
        if got is not None or self._held is not None:
            return got  # a hit, or this process compiles this kernel already (another signature)
        fd = self._lock()
        if fd is None:
            return None  # no lock to be had: compile, as numba alone would
        got = super().load_overload(sig, target_context)  # saved while this process waited
        if got is not None:
            os.close(fd)
            return got
        self._held, self._held_for = fd, sig
        return None

    def save_overload(self, sig: Any, data: Any) -> None:
        try:
            super().save_overload(sig, data)
        finally:
            self.release(sig)

    def release(self, sig: Any) -> None:
        """Let go of the lock if `sig`'s miss took it (closing the descriptor releases it)."""
        if self._held is not None and sig == self._held_for:
            os.close(self._held)
            self._held = self._held_for = None

    def _lock(self) -> int | None:
        try:
            os.makedirs(self.cache_path, exist_ok=True)
            fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:
            return None  # a read-only cache: numba itself does without saving
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return fd
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    return fd  # compile without the lock (the cache's own writes are atomic)
                time.sleep(_POLL_S)
            except OSError:
                return fd


def kernel(fn: Callable[..., Any] | None = None, **options: Any) -> Any:
    """`numba.njit(cache=True, **options)`, compiled once across processes (see the module's text).
    Used bare (`@kernel`) or with options (`@kernel(inline="always")`)."""

    def build(f: Callable[..., Any]) -> Any:
        dispatcher = njit(cache=True, **options)(f)
        if not hasattr(dispatcher, "enable_caching"):
            return dispatcher  # NUMBA_DISABLE_JIT: the Python function itself
        # numba has no option for the cache's class; its dispatcher keeps the cache in `_cache`.
        cache = dispatcher._cache = _OneCompilerCache(dispatcher.py_func)
        numba_compile = dispatcher.compile

        def compile(sig: Any) -> Any:
            # A compile that raises (a typing error, or numba's retry with literal arguments) saves
            # nothing: the lock its miss took goes when it ends, however it ends.
            with global_compiler_lock:
                try:
                    return numba_compile(sig)
                finally:
                    cache.release(sig)

        dispatcher.compile = compile  # what numba's dispatcher calls for every signature
        return dispatcher

    return build if fn is None else build(fn)
