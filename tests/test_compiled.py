"""`mavlink_dialect.compiled.kernel`: numba's cached njit, each kernel compiled by one process at a time.

Processes share an empty kernel cache (`NUMBA_CACHE_DIR`), as after an install. A helper process holds
a kernel's lock, as a process compiling it would; the others start and wait. Once it lets go, one of
them compiles the kernel, and the other loads what that one saved: across the two, one cache miss.
A compile that fails lets go of its lock.
"""

from __future__ import annotations

import fcntl
import importlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

KERNEL_MODULE = textwrap.dedent('''
    import math
    from mavlink_dialect.compiled import kernel

    @kernel
    def work(x: float) -> float:  # enough code that its compile takes a while
        s = 0.0
        for i in range(10):
            s += math.sin(x * i) * math.cos(x + i) / (1.0 + math.exp(-x * i)) + math.atan2(x, i + 1.0)
            if s > 100.0:
                s = math.sqrt(s) - math.log1p(abs(x))
        return s
''')

HOLD = textwrap.dedent('''
    import fcntl, os, sys
    import lockmod
    code = lockmod.work.py_func.__code__  # the lock beside the kernel's cache entries (mavlink_dialect.compiled)
    path = os.path.join(lockmod.work.stats.cache_path, f"lockmod.work-{code.co_firstlineno}.lock")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    print("held", flush=True)
    sys.stdin.readline()  # until the test says so
''')

CALL = textwrap.dedent('''
    import json, sys, time
    from mavlink_dialect import compiled
    compiled.LOCK_WAIT_S = float(sys.argv[1])
    import lockmod
    t0 = time.monotonic()
    lockmod.work(0.5)
    s = lockmod.work.stats
    print(json.dumps({"hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values()),
                      "wait_s": time.monotonic() - t0}))
''')


def _env(tmp_path: Path) -> dict[str, str]:
    (tmp_path / "lockmod.py").write_text(KERNEL_MODULE)
    return {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"),
            "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT), os.environ.get("PYTHONPATH", "")])}


def _hold(env: dict[str, str]) -> subprocess.Popen[str]:
    holder = subprocess.Popen([sys.executable, "-c", HOLD], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
    return holder


def _callers(env: dict[str, str], n: int, wait_s: float) -> list[subprocess.Popen[str]]:
    return [subprocess.Popen([sys.executable, "-c", CALL, str(wait_s)], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for _ in range(n)]


def _results(procs: list[subprocess.Popen[str]]) -> list[dict[str, float]]:
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode == 0, stderr
        out.append(json.loads(stdout))
    return out


def _stop(procs: list[subprocess.Popen[str]]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.communicate(timeout=10)


@pytest.mark.slow
def test_two_processes_wanting_one_kernel_compile_it_once(tmp_path):
    env = _env(tmp_path)
    holder = _hold(env)
    callers: list[subprocess.Popen[str]] = []
    try:
        callers = _callers(env, 2, 120.0)
        time.sleep(4.0)  # both start and reach the lock (numba's start-up is about 1 s)
        assert all(p.poll() is None for p in callers), "a caller did not wait for the held lock"
        assert holder.stdin is not None
        holder.stdin.write("go\n")
        holder.stdin.close()
        holder.wait(timeout=10)
        got = _results(callers)
    finally:
        _stop([holder, *callers])
    assert sorted(r["misses"] for r in got) == [0, 1], got  # one compiled it ...
    assert sorted(r["hits"] for r in got) == [0, 1], got  # ... and the other loaded what it saved
    assert all(r["wait_s"] >= 2.0 for r in got), got  # neither compiled while the lock was held


@pytest.mark.slow
def test_a_lock_held_too_long_is_ignored_and_the_kernel_compiled(tmp_path):
    env = _env(tmp_path)
    holder = _hold(env)  # stands for a process stopped in its compile: it never lets go
    try:
        t0 = time.monotonic()
        got = _results(_callers(env, 1, 1.0))
        elapsed = time.monotonic() - t0
    finally:
        _stop([holder])
    assert got[0]["misses"] == 1 and got[0]["hits"] == 0
    assert got[0]["wait_s"] >= 1.0 and elapsed < 60.0


def test_a_compile_that_fails_lets_go_of_the_lock(tmp_path, monkeypatch):
    """A typing error saves nothing: the lock its miss took must not outlive the compile (another
    process would wait LOCK_WAIT_S for it on every miss of that kernel)."""
    from numba.core.errors import TypingError

    (tmp_path / "failmod.py").write_text(textwrap.dedent('''
        from mavlink_dialect.compiled import kernel

        @kernel
        def bad(x):
            return x.no_such_attribute
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    failmod = importlib.import_module("failmod")
    with pytest.raises(TypingError):
        failmod.bad(1.0)
    code = failmod.bad.py_func.__code__
    path = os.path.join(failmod.bad.stats.cache_path, f"failmod.bad-{code.co_firstlineno}.lock")
    assert os.path.exists(path)  # the miss took it
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # BlockingIOError while this process still holds it
    finally:
        os.close(fd)
