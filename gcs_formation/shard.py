"""Sharding: several ground-station processes, each flying a share of the followers, share the leader's
state over Zenoh.

    shard 0        flies the leader and its share of the followers; every control period it publishes
                   the leader's state as it flies it (measured, or frozen or on the landing path when
                   the leader is lost) on skein/<run>/leader/state
    shard 1..N-1   fly followers only; the leader's row of their controller comes from that key

Follower j of the scenario (in file order) belongs to shard j mod N, so every shard gets the same
share. In lockstep a shard waits for the leader's state of the period it flies (the plants wait for
every shard's commands anyway); in real time it flies the newest, and a leader state older than
`LOST_LINK_S` counts as a lost leader (hold, then land), as a lost MAVLink link would.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import zenoh

from gcs_formation.scenario import Scenario, ScenarioError
from sitl_plant.zenoh_common import Keys, PayloadError, Reporter, check_keys, decode, encode, integer, number

LEADER_STATE = "leader_state"
"""Schema `skein.leader_state`: {k, t_s, meas: 12 numbers (pos_enu, vel_enu, euler ENU, omega FLU)}."""


def leader_state_key(keys: Keys) -> str:
    return f"{keys.prefix}/leader/state"


def shard_scenario(scenario: Scenario, index: int, count: int) -> Scenario:
    """The part of `scenario` that shard `index` of `count` flies: the leader (always: its controller
    needs it) and followers j with j mod count == index."""
    if not (isinstance(count, int) and count >= 1):
        raise ScenarioError(f"--gcs-shards: must be >= 1, got {count!r}")
    if not 0 <= index < count:
        raise ScenarioError(f"--shard: must be 0 to {count - 1}, got {index}")
    followers = [v for v in scenario.vehicles if v.role == "follower"]
    if count > max(len(followers), 1):
        raise ScenarioError(f"--gcs-shards: {count} shards for {len(followers)} followers; at most one per follower")
    mine = [v for j, v in enumerate(followers) if j % count == index]
    lead = scenario.vehicles[scenario.leader_index]
    name = scenario.name if count == 1 else f"{scenario.name}-shard{index}of{count}"
    return replace(scenario, name=name, vehicles=(lead, *mine))


@dataclass(frozen=True)
class LeaderState:
    k: int
    """Control period of the publishing shard."""
    t_s: float
    meas: np.ndarray
    """(12,) pos_enu, vel_enu, euler (ENU), omega_flu."""


def encode_leader_state(state: LeaderState) -> bytes:
    return encode(LEADER_STATE, {"k": int(state.k), "t_s": float(state.t_s),
                                 "meas": [float(x) for x in state.meas]})


def parse_leader_state(data: bytes) -> LeaderState:
    obj = check_keys(decode(data, LEADER_STATE), LEADER_STATE, {"schema", "version", "k", "t_s", "meas"})
    meas = obj["meas"]
    if not isinstance(meas, list) or len(meas) != 12:
        raise PayloadError("leader_state.meas: must be a list of 12 numbers")
    values = [number(x, f"leader_state.meas[{i}]") for i, x in enumerate(meas)]
    return LeaderState(integer(obj["k"], "leader_state.k", 0, 2**62),
                       number(obj["t_s"], "leader_state.t_s", 0.0), np.array(values))


class LeaderPublisher:
    """Shard 0's end: `put` every control period."""

    def __init__(self, session: zenoh.Session, run_id: str) -> None:
        self._pub = session.declare_publisher(leader_state_key(Keys(run_id)))

    def put(self, k: int, t_s: float, meas: np.ndarray) -> None:
        self._pub.put(encode_leader_state(LeaderState(k, t_s, meas)))

    def close(self) -> None:
        self._pub.undeclare()


class LeaderFeed:
    """The other shards' end: the newest leader state, and (lockstep) the one of a given period.
    Bad payloads are refused with a rate-limited report and never replace a good state."""

    def __init__(self, session: zenoh.Session, run_id: str, report: Callable[[str], None] | None = None,
                 keep: int = 64) -> None:
        self._lock = threading.Condition()
        self._by_k: dict[int, LeaderState] = {}
        self._keep = keep
        self.latest: LeaderState | None = None
        self.latest_wall = -math.inf
        """time.monotonic() of the newest state's arrival."""
        self._report = Reporter(report, logging.getLogger(__name__))
        self._sub = session.declare_subscriber(leader_state_key(Keys(run_id)), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            state = parse_leader_state(sample.payload.to_bytes())
        except PayloadError as exc:
            self._report(f"bus: refused a leader state: {exc}", topic="leader_state")
            return
        with self._lock:
            self._by_k[state.k] = state
            if len(self._by_k) > 2 * self._keep:
                for k in sorted(self._by_k)[:-self._keep]:
                    del self._by_k[k]
            if self.latest is None or state.k >= self.latest.k or state.k == 0:
                self.latest = state
                self.latest_wall = time.monotonic()
            self._lock.notify_all()

    def wait_for(self, k: int, timeout_s: float) -> LeaderState | None:
        """The state of period k, waiting up to timeout_s; None if it did not come."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while k not in self._by_k:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._lock.wait(left)
            return self._by_k[k]

    def close(self) -> None:
        self._sub.undeclare()
