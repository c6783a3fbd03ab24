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

import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import zenoh

from gcs_formation.bus.keys import StationKeys
from gcs_formation.scenario.model import Scenario, ScenarioError
from sitl_plant.bus.envelope import BusError, PayloadError, Reporter, check_keys, decode, encode, integer, number

LEADER_STATE = "leader_state"
"""Schema `skein.leader_state`: {k, t_s, meas: 12 numbers (pos_enu, vel_enu, euler ENU, omega FLU),
end_k}; end_k (optional, -1: not given) is the last period shard 0 records before its landing."""


def leader_state_key(keys: StationKeys) -> str:
    return f"{keys.prefix}/leader/state"


def shard_token_key(keys: StationKeys, shard: int | None = None) -> str:
    """The liveliness token of shard `shard` > 0 listening for the leader's state (all of them: None)."""
    return f"{keys.prefix}/leader/shards/{'*' if shard is None else int(shard)}"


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
    end_k: int = -1
    """The last period shard 0 records before it lands (the scenario's end, or an operator's `land`,
    or a lost leader's hold): the other shards land after the same period. -1: not given."""


def encode_leader_state(state: LeaderState) -> bytes:
    return encode(LEADER_STATE, {"k": int(state.k), "t_s": float(state.t_s),
                                 "meas": [float(x) for x in state.meas], "end_k": int(state.end_k)})


def parse_leader_state(data: bytes) -> LeaderState:
    obj = check_keys(decode(data, LEADER_STATE), LEADER_STATE, {"schema", "version", "k", "t_s", "meas"}, {"end_k"})
    meas = obj["meas"]
    if not isinstance(meas, list) or len(meas) != 12:
        raise PayloadError("leader_state.meas: must be a list of 12 numbers")
    values = [number(x, f"leader_state.meas[{i}]") for i, x in enumerate(meas)]
    end_k = integer(obj["end_k"], "leader_state.end_k", -1, 2**62) if "end_k" in obj else -1
    return LeaderState(integer(obj["k"], "leader_state.k", 0, 2**62),
                       number(obj["t_s"], "leader_state.t_s", 0.0), np.array(values), end_k)


class LeaderPublisher:
    """Shard 0's end: `put` every control period."""

    def __init__(self, session: zenoh.Session, run_id: str) -> None:
        self._session, self._keys = session, StationKeys(run_id)
        # Never dropped under load (Zenoh's default for puts): a lockstep shard waits for every period.
        self._pub = session.declare_publisher(leader_state_key(StationKeys(run_id)),
                                              congestion_control=zenoh.CongestionControl.BLOCK,
                                              reliability=zenoh.Reliability.RELIABLE,
                                              priority=zenoh.Priority.REAL_TIME)

    def put(self, k: int, t_s: float, meas: np.ndarray, end_k: int = -1) -> None:
        self._pub.put(encode_leader_state(LeaderState(k, t_s, meas, end_k)))

    def wait_for_shards(self, count: int, timeout_s: float, poll_s: float = 0.05) -> None:
        """Return once `count` other shards listen (each one's `LeaderFeed` token, declared after its
        subscriber); BusError after timeout_s. Before that, a state put would never reach a shard still
        starting, and a lockstep shard would wait for that period for ever. Call it before flying."""
        deadline = time.monotonic() + timeout_s
        key = shard_token_key(self._keys)
        while True:
            replies = self._session.liveliness().get(key, timeout=max(min(1.0, deadline - time.monotonic()), 0.01))
            seen = {str(r.ok.key_expr) for r in replies if r.ok is not None}
            if len(seen) >= count:
                return
            if time.monotonic() >= deadline:
                raise BusError(f"waiting for the other ground-station shards: {len(seen)} of {count} listening "
                               f"for the leader's state within {timeout_s:g} s")
            time.sleep(poll_s)

    def close(self) -> None:
        self._pub.undeclare()


class LeaderFeed:
    """The other shards' end: the newest leader state, and (lockstep) the one of a given period.
    Bad payloads are refused with a rate-limited report and never replace a good state."""

    def __init__(self, session: zenoh.Session, run_id: str, report: Callable[[str], None] | None = None,
                 keep: int = 1 << 20, shard: int | None = None) -> None:
        self._lock = threading.Condition()
        self._by_k: dict[int, LeaderState] = {}
        self._drained = -1
        self._keep = keep
        self.latest: LeaderState | None = None
        self._report = Reporter(report, logging.getLogger(__name__))
        self._wake_w, self.wake = socket.socketpair()
        """`wake` becomes readable on every new state: a station can sleep in select on it too."""
        self._wake_w.setblocking(False)
        self.wake.setblocking(False)
        self._sub = session.declare_subscriber(leader_state_key(StationKeys(run_id)), self._on_sample)
        token = None if shard is None else shard_token_key(StationKeys(run_id), shard)
        self._token = None if token is None else session.liveliness().declare_token(token)
        """Shard `shard` listens (after its subscriber: shard 0 flies once it sees every shard's token)."""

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
            self._lock.notify_all()
        try:  # noqa: SIM105 (a full wake-up buffer already wakes the reader)
            self._wake_w.send(b"\x00")
        except OSError:
            pass

    def drain(self) -> list[LeaderState]:
        """Every state not yet drained, oldest first (and clear the wake-up)."""
        with contextlib.suppress(OSError):
            while self.wake.recv(4096):
                pass
        with self._lock:
            out = [self._by_k[k] for k in sorted(self._by_k) if k > self._drained]
            for st in out:  # handed over: the link keeps what it needs
                del self._by_k[st.k]
            if out:
                self._drained = out[-1].k
            return out

    def wait_for(self, k: int, timeout_s: float) -> LeaderState | None:
        """The state of period k (not yet drained), waiting up to timeout_s; None if it did not come."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while k not in self._by_k:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._lock.wait(left)
            return self._by_k[k]

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
        self._sub.undeclare()
        self._wake_w.close()
        self.wake.close()


class RemoteLeaderLink:
    """The leader, seen by a shard that does not fly it: a stand-in for its `VehicleLink` whose frames
    come from the `LeaderFeed` (time = the publishing shard's period time), so that the station's
    lockstep and real-time loops, and its lost-link handling, treat it like any other link. It has
    no MAVLink socket: nothing is ever sent to it, and it is not configured, armed or landed here."""

    remote = True
    signing = None
    sock = None

    def __init__(self, sysid: int, feed: LeaderFeed) -> None:
        from gcs_formation.station.links import Frame

        self._frame_cls = Frame
        self.sysid = sysid
        self.feed = feed
        self.frame: Frame | None = None
        self.frames: dict[int, Frame] = {}
        self.frame_wall = 0.0
        self.heartbeat_wall = 0.0
        self.armed = True
        self.system_status = 4  # MAV_STATE_ACTIVE: flown by shard 0
        self.statustext: list[tuple[int, str]] = []
        self.params: dict[str, float] = {}
        self.acks: dict[int, int] = {}
        self.end_k = -1
        """The last period shard 0 records before landing, as its newest state says (-1: not said)."""
        self.keep = 1 << 20
        """Frames kept: every one not yet flown in lockstep, since shard 0 may run ahead of this shard;
        the newest few in real time (both set by the station's flight). Every one until then: shard 0
        flies while this shard still arms, and its first frames are the ones a lockstep flight needs."""

    def poll(self) -> None:
        states = self.feed.drain()
        if not states:
            return
        now = time.monotonic()
        for st in states:
            f = self._frame_cls(round(st.t_s * 1e6), st.meas, np.full(6, np.nan), np.full(3, np.nan),
                                bool(st.meas[2] < 0.02))
            self.frames[f.time_usec] = f
            self.frame = f
            if st.end_k >= 0:
                self.end_k = st.end_k
        self.frame_wall = self.heartbeat_wall = now
        if len(self.frames) > 2 * self.keep:
            for key in sorted(self.frames)[:-self.keep]:
                del self.frames[key]

    def close(self) -> None:
        pass

    # Nothing goes to the leader from here: shard 0 commands it.
    def wrench(self, *args: object) -> None:
        pass

    def resend_last(self) -> None:
        pass
