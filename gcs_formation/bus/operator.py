"""The operator's side of the bus: send a command and wait for its reply, publish a trajectory or
offsets, watch the station's status."""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh

from gcs_formation.bus.keys import STATION_ENDPOINT, StationKeys
from gcs_formation.bus.payloads import (
    Command,
    OffsetsUpdate,
    Reply,
    TrajectoryUpdate,
    load_offsets,
    load_trajectory,
    parse_command,
    parse_reply,
    parse_status,
)
from gcs_formation.scenario.model import Scenario
from sitl_plant.bus.envelope import (
    BusTimeoutError,
    PayloadError,
    Reporter,
    encode,
)
from sitl_plant.bus.session import open_session, zenoh_config

_log = logging.getLogger(__name__)


@contextlib.contextmanager
def _session_scope(session: zenoh.Session | None, config: zenoh.Config | None,
                   default_connect: str = STATION_ENDPOINT) -> Iterator[zenoh.Session]:
    if session is not None:
        yield session
        return
    own = open_session(config if config is not None else zenoh_config(connect=[default_connect]))
    try:
        yield own
    finally:
        own.close()


def _wait_matching(pub: zenoh.Publisher, deadline: float) -> bool:
    while not pub.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def send_command(run_id: str, command: str, payload: TrajectoryUpdate | OffsetsUpdate | None = None,
                 timeout_s: float = 5.0, *, session: zenoh.Session | None = None,
                 config: zenoh.Config | None = None, retry_s: float = 0.5) -> Reply:
    """Send an operator command and wait for the station's reply (`Reply.ok`, `Reply.reason`).

    The command is re-sent with the same id every retry_s until answered (the station answers a
    repeat with its first answer). BusTimeoutError if no station answers within timeout_s.
    """
    keys = StationKeys(run_id)
    cmd = Command(uuid.uuid4().hex, command, payload)
    data = encode("command", cmd.body())
    parse_command(data)  # refuse locally what the station would refuse
    replies: queue.SimpleQueue[Reply] = queue.SimpleQueue()

    def on_reply(sample: zenoh.Sample) -> None:
        with contextlib.suppress(PayloadError):
            r = parse_reply(sample.payload.to_bytes())
            if r.id == cmd.id:
                replies.put(r)

    deadline = time.monotonic() + timeout_s
    with _session_scope(session, config) as s:
        sub = s.declare_subscriber(keys.reply, on_reply)
        pub = s.declare_publisher(keys.command)
        try:
            if not _wait_matching(pub, deadline):
                raise BusTimeoutError(f"no ground station on run {run_id!r} within {timeout_s:g} s")
            while True:
                pub.put(data)
                wait = min(retry_s, deadline - time.monotonic())
                if wait <= 0:
                    break
                with contextlib.suppress(queue.Empty):
                    return replies.get(timeout=wait)
            raise BusTimeoutError(f"the ground station of run {run_id!r} did not answer {command!r} "
                             f"within {timeout_s:g} s")
        finally:
            pub.undeclare()
            sub.undeclare()


def _publish_once(run_id: str, key: str, data: bytes, what: str, timeout_s: float,
                  session: zenoh.Session | None, config: zenoh.Config | None) -> None:
    with _session_scope(session, config) as s:
        pub = s.declare_publisher(key)
        try:
            if not _wait_matching(pub, time.monotonic() + timeout_s):
                raise BusTimeoutError(f"nobody listens for {what} on run {run_id!r} within {timeout_s:g} s")
            pub.put(data)
        finally:
            pub.undeclare()


def publish_trajectory(source: str | Path | Scenario | TrajectoryUpdate, run_id: str, timeout_s: float = 5.0, *,
                       session: zenoh.Session | None = None, config: zenoh.Config | None = None
                       ) -> TrajectoryUpdate:
    """Broadcast a new leader trajectory (from a TOML file, a scenario or an update) on
    ``leader/trajectory``, once somebody listens. Unacknowledged: `send_command(run, "trajectory",
    update)` gets the station's answer instead."""
    update = source if isinstance(source, TrajectoryUpdate) else load_trajectory(source)
    _publish_once(run_id, StationKeys(run_id).trajectory, encode("trajectory", update.body()), "a trajectory",
                  timeout_s, session, config)
    return update


def publish_offsets(source: str | Path | Scenario | OffsetsUpdate, run_id: str, timeout_s: float = 5.0, *,
                    session: zenoh.Session | None = None, config: zenoh.Config | None = None) -> OffsetsUpdate:
    """Broadcast new follower offsets on ``formation/offsets`` (unacknowledged, like
    `publish_trajectory`)."""
    update = source if isinstance(source, OffsetsUpdate) else load_offsets(source)
    _publish_once(run_id, StationKeys(run_id).offsets, encode("offsets", update.body()), "offsets", timeout_s,
                  session, config)
    return update


def watch_status(run_id: str, *, session: zenoh.Session | None = None, config: zenoh.Config | None = None,
                 count: int | None = None, duration_s: float | None = None, idle_timeout_s: float = 5.0,
                 report: Callable[[str], None] | None = None) -> Iterator[dict[str, Any]]:
    """Yield the station's status payloads (validated dicts) as they come, until `count` of them or
    `duration_s`; BusTimeoutError after idle_timeout_s without one."""
    keys = StationKeys(run_id)
    rep = Reporter(report, _log)
    got: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()

    def on_status(sample: zenoh.Sample) -> None:
        try:
            got.put(parse_status(sample.payload.to_bytes()))
        except PayloadError as exc:
            rep(f"bus: refused a status payload: {exc}", topic=keys.status)

    end = math.inf if duration_s is None else time.monotonic() + duration_s
    with _session_scope(session, config) as s:
        sub = s.declare_subscriber(keys.status, on_status)
        try:
            n = 0
            while (count is None or n < count) and time.monotonic() < end:
                wait = min(idle_timeout_s, max(end - time.monotonic(), 0.0))
                try:
                    status = got.get(timeout=wait)
                except queue.Empty:
                    if time.monotonic() >= end:
                        return
                    raise BusTimeoutError(f"no status from run {run_id!r} for {idle_timeout_s:g} s") from None
                n += 1
                yield status
        finally:
            sub.undeclare()
