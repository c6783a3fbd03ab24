"""Sharding: the partition of the followers and the leader state shared over Zenoh (loopback)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from gcs_formation.scenario.model import ScenarioError
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.station.shard import (
    LeaderFeed,
    LeaderPublisher,
    LeaderState,
    RemoteLeaderLink,
    encode_leader_state,
    parse_leader_state,
    shard_scenario,
)
from sitl_plant.bus.envelope import BusError, PayloadError
from tests.zenoh_helpers import SessionPair, loopback_endpoint


def test_shards_partition_the_followers_and_all_keep_the_leader() -> None:
    sc = load_scenario("swarm21")
    parts = [shard_scenario(sc, i, 3) for i in range(3)]
    lead = sc.vehicles[sc.leader_index].sysid
    follower_ids = [v.sysid for v in sc.vehicles if v.role == "follower"]
    seen: list[int] = []
    for i, p in enumerate(parts):
        assert p.vehicles[p.leader_index].sysid == lead and p.name == f"swarm21-shard{i}of3"
        mine = [v.sysid for v in p.vehicles if v.role == "follower"]
        assert len(mine) in (6, 7)
        seen += mine
    assert sorted(seen) == sorted(follower_ids)
    assert shard_scenario(sc, 0, 1) == sc
    for bad in ((3, 3), (0, 0), (0, 21)):
        with pytest.raises(ScenarioError):
            shard_scenario(sc, *bad)


def test_leader_state_round_trip_and_refusals() -> None:
    st = LeaderState(7, 0.014, np.arange(12.0), end_k=1500)
    back = parse_leader_state(encode_leader_state(st))
    assert back.k == 7 and back.t_s == 0.014 and np.array_equal(back.meas, st.meas) and back.end_k == 1500
    good = encode_leader_state(st).decode()
    assert parse_leader_state(good.replace(',"end_k":1500', "").encode()).end_k == -1  # an older shard 0
    for bad in (b"not json", good.replace('"k":7', '"k":-1').encode(),
                good.replace('"end_k":1500', '"end_k":-2').encode(),
                good.replace('"end_k":1500', '"end_k":1.5').encode(),
                good.replace("[0.0,", "[").encode(), good.replace("leader_state", "wind").encode(),
                good.replace("1.0,", '"x",').encode(), good.replace('"version":1', '"version":9').encode()):
        with pytest.raises(PayloadError):
            parse_leader_state(bad)


def test_the_feed_gets_every_period_and_refuses_garbage(fresh_zenoh_pair: SessionPair) -> None:
    a, b, _ = fresh_zenoh_pair
    run = f"shard{os.getpid()}"
    reports: list[str] = []
    feed = LeaderFeed(b, run, report=reports.append)
    pub = LeaderPublisher(a, run)
    raw = a.declare_publisher(f"skein/{run}/leader/state")
    try:
        deadline = time.monotonic() + 5
        while feed.latest is None:  # declarations take a moment to propagate
            assert time.monotonic() < deadline
            pub.put(0, 0.0, np.zeros(12))
            time.sleep(0.02)
        raw.put(b'{"schema": "skein.leader_state", "version": 1, "k": 5}')
        for k in range(1, 40):
            pub.put(k, k * 0.002, np.full(12, float(k)))
        st = feed.wait_for(39, 5.0)
        assert st is not None and st.k == 39 and np.all(st.meas == 39.0)
        assert feed.wait_for(17, 0.1).t_s == pytest.approx(0.034)
        assert feed.wait_for(1000, 0.05) is None
        assert feed.latest.k == 39
        assert any("refused a leader state" in r for r in reports)
    finally:
        raw.undeclare()
        pub.close()
        feed.close()


def test_shard_0_flies_only_once_every_shard_listens(fresh_zenoh_pair: SessionPair) -> None:
    """A leader state put before a shard subscribed never reaches it (no history), and a lockstep shard
    then waits for that period until it gives up: shard 0 waits for every shard's token first."""
    a, b, _ = fresh_zenoh_pair
    run = f"shardwait{os.getpid()}"
    pub = LeaderPublisher(a, run)
    try:
        with pytest.raises(BusError, match="0 of 1 listening"):
            pub.wait_for_shards(1, 0.3)
        feed = LeaderFeed(b, run, shard=1)
        try:
            pub.wait_for_shards(1, 10.0)
            meas = np.arange(12.0) - 5.5
            pub.put(0, 0.0, meas)  # the very first state, put once: it arrives, as put
            st = feed.wait_for(0, 5.0)
            assert st is not None and (st.k, st.t_s, st.end_k) == (0, 0.0, -1)
            assert st.meas.shape == (12,) and np.array_equal(st.meas, meas) and feed.latest is st
            with pytest.raises(BusError, match="1 of 2 listening"):
                pub.wait_for_shards(2, 0.3)
        finally:
            feed.close()
    finally:
        pub.close()


class _Feed:
    def __init__(self, states: list[LeaderState]) -> None:
        self.states = states

    def drain(self) -> list[LeaderState]:
        out, self.states = self.states, []
        return out


def test_a_shard_still_arming_keeps_every_leader_frame_shard_0_flew() -> None:
    """Shard 0 flies while a slow shard still connects and arms (each shard has its own plants): the
    first frames must still be there when that shard's lockstep flight starts, at t = 0."""
    link = RemoteLeaderLink(1, _Feed([LeaderState(k, k * 0.002, np.full(12, float(k))) for k in range(500)]))
    link.poll()
    assert len(link.frames) == 500 and link.frames[0].meas[0] == 0.0 and link.frame.time_usec == 998_000
    assert link.end_k == -1


@pytest.mark.heavy
def test_the_remote_leader_says_when_shard_0_lands() -> None:
    """Shard 0's newest end_k (its operator's `land`: the last period it records) is the other shards'."""
    states = [LeaderState(k, k * 0.002, np.zeros(12), end_k=5000 if k < 8 else 9) for k in range(12)]
    link = RemoteLeaderLink(1, _Feed(states))
    link.poll()
    assert link.end_k == 9


def _run(*args: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "swarm21", "--followers", "4",
                        "--vehicles-per-plant", "5", "--duration", "2.5", "--json", "--no-log", "--zenoh-listen",
                        loopback_endpoint(), "--run-id", f"sh{os.getpid()}-{len(args)}", *args],
                       capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.slow
@pytest.mark.heavy
def test_a_sharded_lockstep_run_flies_exactly_as_the_unsharded_one() -> None:
    """Two ground-station processes, the followers split between them, the leader's state shared over
    Zenoh: in lockstep every vehicle's numbers are the one-station run's, to the bit."""
    one = _run()
    two = _run("--gcs-shards", "2")
    assert two["scenario"] == one["scenario"] == "swarm21-grid4"
    assert [s["scenario"] for s in two["shards"]] == ["swarm21-grid4-shard0of2", "swarm21-grid4-shard1of2"]
    assert [v["sysid"] for v in two["vehicles"]] == [v["sysid"] for v in one["vehicles"]] == [1, 2, 3, 4, 5]
    for a, b in zip(one["vehicles"], two["vehicles"], strict=True):
        assert a["rms_error_m"] == b["rms_error_m"] and a["max_error_m"] == b["max_error_m"], (a, b)


@pytest.mark.slow
@pytest.mark.heavy
def test_an_operator_land_lands_every_shard_after_the_same_period() -> None:
    """`land` reaches shard 0 (the operator bus); the other shards land after the very period it
    records last, as the leader's state tells them."""
    ep = loopback_endpoint()
    run_id = f"shland{os.getpid()}"
    proc = subprocess.Popen([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "swarm21", "--followers",
                             "4", "--vehicles-per-plant", "5", "--duration", "60", "--json", "--no-log", "--gcs-shards",
                             "2", "--zenoh-listen", ep, "--run-id", run_id], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        op = [sys.executable, "-m", "gcs_formation.cli", "--run-id", run_id, "--zenoh-connect", ep]
        deadline = time.monotonic() + 90
        while True:
            r = subprocess.run([*op[:3], "status", *op[3:], "--once", "--json", "--timeout", "2"], capture_output=True,
                               text=True, timeout=60)
            if r.returncode == 0 and json.loads(r.stdout)["t_s"] > 2.0:
                break
            assert time.monotonic() < deadline and proc.poll() is None, r.stderr
        r = subprocess.run([*op[:3], "land", *op[3:], "--wait", "--timeout", "20"], capture_output=True, text=True,
                           timeout=90)
        assert r.returncode == 0, r.stderr
        t_land = float(re.search(r"landing from t = ([\d.]+) s", r.stdout).group(1))
        out, err = proc.communicate(timeout=90)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
    summary = json.loads(out)
    # 60 s, so that the run is still flying when `land` comes however fast lockstep goes (it ends it).
    assert t_land < 59.0 and summary["sim_time_s"] == pytest.approx(t_land, abs=1e-9)
    assert [s["sim_time_s"] for s in summary["shards"]] == [summary["sim_time_s"]] * 2


@pytest.mark.slow
def test_too_many_shards_is_a_clear_error() -> None:
    r = subprocess.run([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "paper", "--gcs-shards", "3",
                        "--no-log"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "gcs-shards" in r.stderr and "Traceback" not in r.stderr
