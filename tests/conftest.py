"""Fixtures shared by the test modules. Helpers that are not fixtures live in helper modules
(tests/plant_wire_helpers.py, tests/sitl_helpers.py, tests/zenoh_helpers.py, tests/frame_reference.py,
tests/reference_runs.py): no test module imports from another."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from tests.zenoh_helpers import SessionPair

# Plain asserts in the helper modules report their operands, as a test module's own do.
pytest.register_assert_rewrite("tests.plant_wire_helpers", "tests.sitl_helpers", "tests.zenoh_helpers")


@pytest.fixture(scope="module")
def zenoh_pair() -> Iterator[SessionPair]:
    """Two Zenoh sessions of this process over loopback, shared by a module's tests: `a` listens on
    the endpoint (the third item), `b` connects to it; yielded once they met, closed after."""
    from tests.zenoh_helpers import session_pair

    with session_pair() as pair:
        yield pair


@pytest.fixture()
def fresh_zenoh_pair() -> Iterator[SessionPair]:
    """The same, opened for one test only."""
    from tests.zenoh_helpers import session_pair

    with session_pair() as pair:
        yield pair


ROOT = Path(__file__).resolve().parents[1]
SHARED_ENV = "SKEIN_TESTS_SHARED"
"""The run's shared directory (the warm-up's and the workers' lanes' files), made by the controller
before its workers start, which inherit the variable, and removed when it ends."""


def pytest_configure(config: pytest.Config) -> None:
    """Byte-compile the project once, up front: the tests start hundreds of processes, and where
    PYTHONDONTWRITEBYTECODE is set (as on this project's machines) each would compile every module
    it imports again (0.44 s of CPU for a station's or a plant's imports: benchmarks/bench_startup.py).
    And make the run's shared directory."""
    if hasattr(config, "workerinput"):
        return  # the controller did it before the workers started
    import compileall
    import shutil
    import tempfile

    for package in ("mavlink_dialect", "sitl_plant", "gcs_formation", "tests"):
        compileall.compile_dir(ROOT / package, quiet=2)
    shared = Path(tempfile.mkdtemp(prefix="skein-tests-"))
    os.environ[SHARED_ENV] = str(shared)

    def remove() -> None:
        os.environ.pop(SHARED_ENV, None)
        shutil.rmtree(shared, ignore_errors=True)

    config.add_cleanup(remove)


def _warm_the_kernel_cache(shared: Path) -> None:
    """Compile the numba kernels into their cache once per run, before its first slow test (on any
    worker: the others' first slow tests wait for it). On a fresh clone every process would
    otherwise compile them itself (about 20 s of CPU each, several at once), and a real-time test
    beside them would not keep its rates. A short SITL run of each command kind compiles what the
    plant, the wind service and the station use; a cached one takes seconds. (Started in the
    background from the collection instead, beside the fast modules compiling their own kernels,
    the suite took 4 % to 12 % longer.)"""
    import fcntl
    import subprocess
    import sys

    from gcs_formation.run.ports import free_port

    with open(shared / "warm.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        done = shared / "warm.done"
        if done.exists():
            return
        for command in ("wrench", "attitude"):
            subprocess.run([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "paper", "--command",
                            command, "--duration", "0.2", "--no-log", "--vehicles-per-plant", "3", "--json",
                            "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}",
                            "--run-id", f"warm{os.getpid()}{command}"],
                           cwd=ROOT, capture_output=True, timeout=900, check=False)
        done.touch()


# --- two workers on two cores (pytest-xdist, `-n 2`) ----------------------------------------------
# Slow tests start processes. A `heavy` one is CPU-bound (lockstep runs of several processes) and
# times nothing by the wall clock; any other slow test is real-time: it times things by the wall
# clock, so its processes run at a higher priority (nice REALTIME_NICE, when root), and a heavy test
# beside it takes only what it leaves, as a user's second job would on a machine that flies SITL.
# An `alone` test (real-time, needing both cores) runs beside fast tests only. Each worker says in a
# shared file what it runs; a worker waiting for a test that cannot pair says so too, and the other
# then starts nothing that would keep it waiting (no starvation). Without xdist there is one
# worker, and nothing to share.

REALTIME_NICE = -10


def _kind(item: pytest.Item) -> str | None:
    if item.get_closest_marker("slow") is None:
        return None
    for kind in ("alone", "heavy"):
        if item.get_closest_marker(kind) is not None:
            return kind
    return "realtime"


class _Lanes:
    """Two workers' kinds of test, in a file both lock while they read and write it."""

    def __init__(self, shared: Path, worker: str) -> None:
        self.path = shared / "lanes"
        self.path.touch()
        self.me = worker

    def _update(self, change: Callable[[dict[str, dict]], bool]) -> bool:
        import fcntl
        import json

        with open(self.path, "r+") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            text = f.read()
            state = json.loads(text) if text else {}
            ok = change(state)
            f.seek(0)
            f.truncate()
            f.write(json.dumps(state))
            return ok

    def enter(self, kind: str) -> None:
        """Wait until the other worker runs nothing this test cannot run beside, nor waits (from
        earlier than this one) for such a test; then say this one runs."""
        import time

        def claim(state: dict[str, dict]) -> bool:
            mine = state.get(self.me, {})
            since = mine.get("since", time.time())
            for worker, other in state.items():
                if worker == self.me or not other:
                    continue
                if "alone" not in (other.get("run") or other["wait"], kind):
                    continue  # any two slow tests pair, but an alone one
                if "run" in other or other["since"] <= since:
                    state[self.me] = {"wait": kind, "since": since}
                    return False
            state[self.me] = {"run": kind}
            return True

        while not self._update(claim):
            time.sleep(0.05)

    def leave(self) -> None:
        self._update(lambda state: state.update({self.me: {}}) is None)


# --- the order of the run ---------------------------------------------------------------------------
# Two workers, `--dist loadgroup`: the tests run in four groups, each whole on one worker, two at a
# time. The fast tests (no slow marker) and the alone tests come first, side by side: an alone test may
# run beside fast tests only. Then the heavy tests beside the real-time ones: a real-time test sleeps
# most of its time, and its processes run at a higher priority, so a heavy test beside it has most of
# both cores; two heavy tests side by side (lockstep runs of several processes each, on two cores)
# take about twice as long each. Measured on fresh clones, 2026-12-18: xdist's own order (whole
# modules, most tests first) 628 s; fast and alone first, then each module's other slow tests longest
# first (heavy often beside heavy) 816 s (of which 90 s a failed MAVProxy flight); these four groups:
# docs/testing.md.

_GROUPS = {None: "fast", "alone": "alone", "heavy": "heavy", "realtime": "realtime"}
"""Each kind's group, in the order the workers take them: the first worker fast then heavy, the
second alone then real-time (each worker is given two groups at the start)."""


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    order = list(_GROUPS.values())
    groups = {id(item): _GROUPS[_kind(item)] for item in items}
    items.sort(key=lambda item: order.index(groups[id(item)]))  # stable: the collection's order within a group
    for item in items:
        item.add_marker(pytest.mark.xdist_group(groups[id(item)]))


_LANES = pytest.StashKey[_Lanes]()
_WARM = pytest.StashKey[bool]()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    """The whole of a slow test, its fixtures' set-up and tear-down included, after the kernel
    cache's warm-up and in its lane."""
    kind = _kind(item)
    if kind is None:
        yield
        return
    shared, stash = Path(os.environ[SHARED_ENV]), item.config.stash
    if _WARM not in stash:
        _warm_the_kernel_cache(shared)
        stash[_WARM] = True
    worker = getattr(item.config, "workerinput", None)
    if worker is None:
        yield
        return
    if _LANES not in stash:
        stash[_LANES] = _Lanes(shared, worker["workerid"])
    lanes = stash[_LANES]
    lanes.enter(kind)
    boost = kind != "heavy" and os.geteuid() == 0
    if boost:
        os.setpriority(os.PRIO_PROCESS, 0, REALTIME_NICE)  # the processes the test starts inherit it
    try:
        yield
    finally:
        if boost:
            os.setpriority(os.PRIO_PROCESS, 0, 0)
        lanes.leave()
