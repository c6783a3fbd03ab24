"""The Zenoh bus: payload schemas, the wind broadcast, the station's bus, operator commands.

Loopback only: every session has explicit tcp/127.0.0.1 endpoints on free ports, no scouting.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace

import numpy as np
import pytest
import zenoh

from gcs_formation.bus import keys as bus_keys
from gcs_formation.bus import operator, payloads
from gcs_formation.bus.payloads import Command, OffsetsUpdate, TrajectoryUpdate, apply_update
from gcs_formation.bus.station import StationBus
from gcs_formation.bus.wind_service import run_wind_service, scenario_wind_models
from gcs_formation.formation_controller import FormationController
from gcs_formation.scenario import model as scenario_model
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.scenario.trajectory import WaypointTrajectory
from sitl_plant.bus.envelope import BusConfigError, BusTimeoutError, PayloadError, encode
from sitl_plant.bus.envelope import BusConfigError as CommonBusConfigError
from sitl_plant.bus.session import zenoh_config
from sitl_plant.bus.wind import WindModel, encode_wind, parse_wind
from sitl_plant.bus.wind_source import ZenohWind
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.wind import PaperWind, WindParams
from tests.zenoh_helpers import loopback_endpoint, wait_until

PAPER = load_scenario("paper")
SYSIDS = [v.sysid for v in PAPER.vehicles]
POS = np.zeros((3, 3))


_run = iter(range(10_000))


def run_id() -> str:
    return f"t{os.getpid()}-{next(_run)}"


def publish_until(pub: zenoh.Publisher, data: bytes, done: Callable[[], bool], timeout_s: float = 5.0) -> None:
    """Put (again) until the receiver has it: declarations take a moment to propagate."""
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, "not received"
        pub.put(data)
        time.sleep(0.02)


def applied(wind: ZenohWind, sysid: int = 2) -> list[WindModel]:
    """The models a ZenohWind has taken in (it takes them in on its next query, in the plant's thread)."""
    wind.wind_enu(0.0, np.zeros((len(wind.sysids), 3)))
    return wind.models(sysid)


# --- payloads ------------------------------------------------------------------------------------

MODEL = WindModel(sysid=2, seed=7, from_t_s=0.0, params=WindParams(speed_mps=5.0, direction_rad=5.5))


def good_wind() -> dict:
    return json.loads(encode_wind(MODEL))


def bad_wind_payloads() -> dict[str, bytes]:
    def mutated(f: Callable[[dict], None]) -> bytes:
        d = good_wind()
        f(d)
        return json.dumps(d).encode()  # json.dumps writes NaN as the bare token NaN

    return {
        "schema": mutated(lambda d: d.update(schema="skein.offsets")),
        "version": mutated(lambda d: d.update(version=2)),
        "nan": mutated(lambda d: d["model"].update(speed_mps=float("nan"))),
        "infinity": mutated(lambda d: d.update(from_t_s=float("inf"))),
        "missing field": mutated(lambda d: d["model"].pop("omega_radps")),
        "missing seed": mutated(lambda d: d.pop("seed")),
        "unknown field": mutated(lambda d: d.update(colour="blue")),
        "negative speed": mutated(lambda d: d["model"].update(speed_mps=-1.0)),
        "wrong sysid": mutated(lambda d: d.update(sysid=3)),
        "bool as number": mutated(lambda d: d.update(seed=True)),
        "not json": b"\x00\xff garbage {",
        "json array": b"[1, 2, 3]",
    }


def test_wind_payload_round_trip_and_refusals():
    assert parse_wind(encode_wind(MODEL), 2) == MODEL
    d = good_wind()
    assert d["schema"] == "skein.wind" and d["version"] == 1 and set(d["model"]) >= {"speed_mps", "noise_mps"}
    for name, data in bad_wind_payloads().items():
        with pytest.raises(PayloadError):
            parse_wind(data, 2)
            pytest.fail(name)
    with pytest.raises(PayloadError, match=r"wind\.model\.omega_radps: missing"):
        parse_wind(bad_wind_payloads()["missing field"], 2)
    with pytest.raises(PayloadError, match="non-finite"):
        parse_wind(bad_wind_payloads()["nan"], 2)
    with pytest.raises(PayloadError, match="cannot encode"):
        encode("wind", {"x": float("nan")})


def test_trajectory_offsets_command_status_schemas(tmp_path):
    traj = TrajectoryUpdate(WaypointTrajectory([0.0, 2.0], [[0, 0, 1], [1, 0, 1]]), yaw_rad=0.5, time_base="applied")
    back = payloads.parse_trajectory(encode("trajectory", traj.body()))
    assert back.trajectory.times_s == [0.0, 2.0] and back.yaw_rad == 0.5 and back == traj
    assert back.resolve(10.0).times_s == [10.0, 12.0]
    blended = TrajectoryUpdate(WaypointTrajectory([0.0, 2.0, 4.0], [[0, 0, 1], [1, 0, 1], [1, 1, 1]], blend_s=0.5))
    assert payloads.parse_trajectory(encode("trajectory", blended.body())).resolve(3.0).blend_s == 0.5
    off = OffsetsUpdate({2: WaypointTrajectory.constant([1, 0, 0]),
                         3: WaypointTrajectory([0.0, 5.0], [[2, 0, 0], [3, 0, 0]])})
    back_off = payloads.parse_offsets(encode("offsets", off.body()))
    assert sorted(back_off.offsets) == [2, 3] and back_off.offsets[3].times_s == [0.0, 5.0]
    for bad, why in [({"waypoints": []}, "waypoints"),
                     ({"waypoints": [{"t": 1.0, "p": [0, 0, 0]}, {"t": 0.5, "p": [0, 0, 0]}]}, "increase"),
                     ({"waypoints": [{"t": 0.0, "p": [0, 0]}]}, r"p: must be a list of 3"),
                     ({"waypoints": [{"t": 0.0, "p": [0, 0, 0]}], "time_base": "wall"}, "time_base")]:
        with pytest.raises(PayloadError, match=why):
            payloads.parse_trajectory(encode("trajectory", bad))
    with pytest.raises(PayloadError, match="given twice"):
        payloads.parse_offsets(encode("offsets", {"followers": [{"sysid": 2, "offset_m": [0, 0, 0]}] * 2}))
    with pytest.raises(PayloadError, match=r"command\.command"):
        payloads.parse_command(encode("command", {"id": "x", "command": "fly"}))
    with pytest.raises(PayloadError, match=r"command\.payload"):
        payloads.parse_command(encode("command", {"id": "x", "command": "offsets"}))
    cmd = payloads.parse_command(encode("command", Command("abc", "trajectory", traj).body()))
    assert cmd.update == traj
    # Files: a [trajectory] table, [[followers]] tables, or a whole scenario.
    f = tmp_path / "t.toml"
    f.write_text('[trajectory]\ntime_base = "applied"\nwaypoints = [{t = 0, p = [0, 0, 1]}, {t = 3, p = [1, 1, 1]}]\n')
    assert payloads.load_trajectory(f).time_base == "applied"
    f.write_text("[[followers]]\nsysid = 2\noffset_m = [1, 2, 0]\n")
    assert payloads.load_offsets(f).offsets[2].points.tolist() == [[1.0, 2.0, 0.0]]
    f.write_text("[[followers]]\nsysid = 2\noffset = [1, 2, 0]\n")
    with pytest.raises(scenario_model.ScenarioError, match=r"followers\[0\].offset: unknown key"):
        payloads.load_offsets(f)
    assert sorted(payloads.load_offsets(PAPER).offsets) == [2, 3]


def test_config_is_loopback_explicit_and_quiet():
    cfg = zenoh_config(listen=["tcp/127.0.0.1:7000"], connect=["tcp/127.0.0.1:7001"])
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7000"]
    # Zenoh's own peer default would listen on every interface: an empty list must be explicit.
    assert json.loads(zenoh_config().get_json("listen/endpoints")) == []
    client = zenoh_config(router="tcp/10.0.0.5:7447", insecure_ok=True)  # off loopback: plain TCP only if asked
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/10.0.0.5:7447"]
    assert BusConfigError is CommonBusConfigError
    with pytest.raises(BusConfigError):
        zenoh_config(listen=["tcp/127.0.0.1:7000"], router="tcp/127.0.0.1:7447")
    with pytest.raises(BusConfigError):
        zenoh_config(connect=["127.0.0.1:7447"])
    with pytest.raises(BusConfigError):
        bus_keys.StationKeys("a/b")


def _socket_inodes() -> set[str]:
    out = set()
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            m = re.match(r"socket:\[(\d+)\]", os.readlink(f"/proc/self/fd/{fd}"))
            if m:
                out.add(m.group(1))
    return out


def test_two_sessions_talk_over_explicit_loopback_endpoints_only(zenoh_pair):
    a, b, ep = zenoh_pair
    got: list[bytes] = []
    sub = b.declare_subscriber("skein/probe/x", lambda s: got.append(s.payload.to_bytes()))
    lonely = zenoh.open(zenoh_config())  # no endpoints: with scouting off it must hear nothing
    heard: list[bytes] = []
    lonely_sub = lonely.declare_subscriber("skein/probe/x", lambda s: heard.append(s.payload.to_bytes()))
    try:
        pub = a.declare_publisher("skein/probe/x")
        publish_until(pub, b"hello", lambda: bool(got))
        time.sleep(0.2)
        assert heard == [] and list(lonely.info.peers_zid()) == []
        # This process's sockets: TCP on 127.0.0.1 only, and no UDP (no multicast scouting).
        mine = _socket_inodes()
        port = int(ep.rsplit(":", 1)[1])
        seen_listen = False
        for table in ("tcp", "tcp6", "udp", "udp6"):
            with open(f"/proc/net/{table}") as fh:
                for line in fh.readlines()[1:]:
                    cols = line.split()
                    local, state, inode = cols[1], cols[3], cols[9]
                    if inode not in mine:
                        continue
                    addr, lport = local.split(":")
                    if table.startswith("udp"):
                        pytest.fail(f"unexpected UDP socket {local}")
                    if state == "0A":  # LISTEN
                        assert addr == "0100007F", f"listening on {local}, not loopback"
                        seen_listen |= int(lport, 16) == port
        assert seen_listen
    finally:
        lonely_sub.undeclare()
        lonely.close()
        sub.undeclare()


# --- the wind broadcast ----------------------------------------------------------------------------


def test_wind_broadcast_refuses_bad_payloads_and_keeps_the_last_good(zenoh_pair):
    a, b, _ = zenoh_pair
    run = run_id()
    reports: list[str] = []
    with ZenohWind(b, run, [2], report=reports.append) as wind:
        assert np.array_equal(wind.wind_enu(1.0, POS[:1]), np.zeros((1, 3)))  # still air until a model
        pub = a.declare_publisher(bus_keys.StationKeys(run).wind(2))
        publish_until(pub, encode_wind(MODEL), lambda: wind.wait_for_models(0.0))
        expected = PaperWind([MODEL.params], MODEL.seed, keys=[2]).wind_enu(1.0, POS[:1])
        assert np.array_equal(wind.wind_enu(1.0, POS[:1]), expected)
        bad = bad_wind_payloads()
        for data in bad.values():
            pub.put(data)
        # The model came after the query at t = 1 s: that is reported as late (not reproducible).
        assert sum("arrived at sim t = 1 s" in r for r in reports) == 1
        refused = lambda: [r for r in reports if "refused" in r]  # noqa: E731
        assert wait_until(lambda: len(refused()) == len(bad), 5.0), reports
        assert all("keeping the last good" in r for r in refused())
        assert np.array_equal(wind.wind_enu(1.0, POS[:1]), expected)
        assert wind.models(2) == [MODEL]
        # A repeat of the same bad payload within the quiet period is not reported again.
        pub.put(bad["nan"])
        # A new good model (same from_t_s) replaces the old one.
        stronger = replace(MODEL, params=replace(MODEL.params, speed_mps=8.0))
        publish_until(pub, encode_wind(stronger), lambda: applied(wind) == [stronger])
        assert np.array_equal(wind.wind_enu(1.0, POS[:1]),
                              PaperWind([stronger.params], 7, keys=[2]).wind_enu(1.0, POS[:1]))
        assert len(refused()) == len(bad)
        pub.undeclare()


@pytest.mark.slow
def test_zenoh_wind_equals_paper_wind_and_switches_at_from_t(zenoh_pair):
    a, b, _ = zenoh_pair
    run = run_id()
    stop = threading.Event()
    gust = WindModel(2, PAPER.seed, 5.0, replace(PAPER.vehicles[1].wind, speed_mps=9.0))
    models = [*scenario_wind_models(PAPER), gust]
    service = threading.Thread(target=run_wind_service, args=(None, run, None, stop),
                               kwargs={"models": models, "session": a, "rate_hz": 20.0}, daemon=True)
    service.start()
    try:
        # The in-process path, and one plant process hosting the vehicles in another order.
        ref = PaperWind([v.wind for v in PAPER.vehicles], PAPER.seed, keys=SYSIDS)
        ref_gust = PaperWind([gust.params], PAPER.seed, keys=[2])
        with ZenohWind(b, run, SYSIDS) as zw, ZenohWind(b, run, [3, 1]) as zw31:
            assert zw.wait_for_models(5.0) and zw31.wait_for_models(5.0)
            assert wait_until(lambda: len(applied(zw, 2)) == 2, 5.0)
            for t in [*np.linspace(0.0, 9.99, 700), 5.0, 4.999, 0.0]:  # and back again, as after a reset
                t = float(t)
                want = ref.wind_enu(t, POS)
                if t >= 5.0:
                    want[1] = ref_gust.wind_enu(t, POS[:1])[0]
                got = zw.wind_enu(t, POS)
                assert np.array_equal(got, want), t
                assert np.array_equal(zw31.wind_enu(t, POS[:2]), want[[2, 0]]), t
            # A plant flown on the broadcast is bit-identical to one flown on the in-process wind.
            plants = []
            for source in (PaperWind([v.wind for v in PAPER.vehicles], PAPER.seed, keys=SYSIDS), zw):
                p = Plant([v.true_params for v in PAPER.vehicles], [v.initial for v in PAPER.vehicles], source)
                # 1.1 x hover thrust, level: it climbs and the wind pushes it sideways.
                p.set_commands(np.array([[1.1 * v.true_params.mass_kg * 9.81, 0.0, 0.0, 0.0] for v in PAPER.vehicles]))
                p.step(500)
                plants.append(p.state.copy())
            assert np.array_equal(plants[0], plants[1])
            assert np.abs(plants[0][:, 3:5]).min() > 1e-3  # the wind did act
    finally:
        stop.set()
        service.join(5.0)


def test_fallback_before_the_first_model_applies(zenoh_pair):
    a, b, _ = zenoh_pair
    run = run_id()
    config_wind = PaperWind([WindParams(speed_mps=3.0)], 0, keys=[4])
    later = WindModel(4, 11, 2.0, WindParams(speed_mps=6.0, direction_rad=1.0))
    with ZenohWind(b, run, [4], fallback=config_wind) as zw:
        pub = a.declare_publisher(bus_keys.StationKeys(run).wind(4))
        publish_until(pub, encode_wind(later), lambda: zw.wait_for_models(0.0))
        assert np.array_equal(zw.wind_enu(1.0, POS[:1]), config_wind.wind_enu(1.0, POS[:1]))
        assert np.array_equal(zw.wind_enu(2.5, POS[:1]),
                              PaperWind([later.params], 11, keys=[4]).wind_enu(2.5, POS[:1]))
        pub.undeclare()


@contextlib.contextmanager
def wind_service_process(run: str, ep: str) -> Iterator[subprocess.Popen]:
    proc = subprocess.Popen([sys.executable, "-m", "gcs_formation.bus.wind_service", "--scenario", "paper",
                             "--run-id", run, "--zenoh-listen", ep, "--rate-hz", "5"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=5)


@pytest.mark.slow
def test_wind_service_killed_keeps_the_last_wind_reports_once_and_resumes():
    run = run_id()
    ep = loopback_endpoint()
    events: list[str] = []
    ref = PaperWind([v.wind for v in PAPER.vehicles], PAPER.seed, keys=SYSIDS)
    with ZenohWind.open(zenoh_config(connect=[ep]), run, SYSIDS, report=events.append) as zw:
        with wind_service_process(run, ep) as proc:
            assert zw.wait_for_models(20.0), "no wind from the service"
            assert wait_until(lambda: zw.service_alive, 5.0)
            assert np.array_equal(zw.wind_enu(3.0, POS), ref.wind_enu(3.0, POS))
            proc.kill()
        assert wait_until(lambda: not zw.service_alive, 5.0)
        time.sleep(0.5)
        lost = [e for e in events if "went away" in e]
        assert len(lost) == 1, events
        assert np.array_equal(zw.wind_enu(4.0, POS), ref.wind_enu(4.0, POS))  # the last wind is kept
        with wind_service_process(run, ep):
            assert wait_until(lambda: zw.service_alive, 20.0), events
            assert wait_until(lambda: any("back" in e for e in events), 2.0)
            assert np.array_equal(zw.wind_enu(5.0, POS), ref.wind_enu(5.0, POS))
        assert sum("went away" in e for e in events) <= 2 and sum("back" in e for e in events) == 1
        assert not any("refused" in e for e in events)


# --- the station's bus -----------------------------------------------------------------------------


class FakeStation:
    """A control loop in a thread: polls the bus each period, applies updates, answers commands."""

    def __init__(self, station_bus: StationBus) -> None:
        self.bus = station_bus
        self.ctrl = FormationController(PAPER)
        self.t_s = 10.0
        self.executed: list[str] = []
        self.broadcasts: list[TrajectoryUpdate | OffsetsUpdate] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        while not self.stop.is_set():
            for u in self.bus.poll():
                if isinstance(u, Command):
                    self.executed.append(u.command)
                    if u.command == "land" and self.t_s > 5.0:
                        self.bus.reply(u, False, "already landing")
                        continue
                    try:
                        if u.update is not None:
                            apply_update(self.ctrl, u.update, self.t_s)
                    except ValueError as exc:
                        self.bus.reply(u, False, str(exc))
                    else:
                        self.bus.reply(u, True)
                else:
                    self.broadcasts.append(u)
                    apply_update(self.ctrl, u, self.t_s)
            time.sleep(0.002)

    def __enter__(self) -> FakeStation:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5.0)


def test_command_reply_round_trip_with_refusal_reasons(zenoh_pair):
    a, b, _ = zenoh_pair
    run = run_id()
    reports: list[str] = []
    with StationBus(a, run, report=reports.append) as sb, FakeStation(sb) as st:
        assert operator.send_command(run, "hold", session=b).ok
        r = operator.send_command(run, "land", session=b)
        assert not r.ok and r.reason == "already landing" and r.command == "land"
        to_leader = OffsetsUpdate({1: WaypointTrajectory.constant([1, 0, 0])})
        r = operator.send_command(run, "offsets", to_leader, session=b)
        assert not r.ok and "leader" in r.reason
        both = OffsetsUpdate({2: WaypointTrajectory.constant([0.0, 2.0, 0.0]),
                              9: WaypointTrajectory.constant([0.0, 3.0, 0.0])})
        r = operator.send_command(run, "offsets", both, session=b)
        assert not r.ok and "system id 9" in r.reason
        assert st.ctrl.offsets[1].points.tolist() == [[1.0, 0.5, 0.2]]  # refused whole: nothing applied
        ok = OffsetsUpdate({2: WaypointTrajectory([0.0, 4.0], [[1, 0.5, 0.2], [1, -0.5, 0.2]])}, time_base="applied")
        assert operator.send_command(run, "offsets", ok, session=b).ok
        assert st.ctrl.offsets[1].times_s == [10.0, 14.0]  # applied at the station's sim time 10 s
        # A repeated command id is answered again, not executed again.
        got: list[payloads.Reply] = []
        sub = b.declare_subscriber(bus_keys.StationKeys(run).reply,
                                   lambda s: got.append(payloads.parse_reply(s.payload.to_bytes())))
        n = len(st.executed)
        pub = b.declare_publisher(bus_keys.StationKeys(run).command)
        data = encode("command", {"id": "dup-1", "command": "resume"})
        publish_until(pub, data, lambda: len(got) >= 3)
        assert all(r.id == "dup-1" and r.ok for r in got) and len(st.executed) == n + 1
        # A malformed command with an id is answered with the reason, and reported.
        got.clear()
        pub.put(encode("command", {"id": "bad-1", "command": "fly"}))
        assert wait_until(lambda: bool(got), 5.0)
        assert not got[0].ok and "command.command" in got[0].reason
        assert any("refused a command" in r for r in reports)
        pub.undeclare()
        sub.undeclare()
    with pytest.raises(BusTimeoutError, match="no ground station"):
        operator.send_command(run_id(), "hold", timeout_s=0.3, session=b)


def test_trajectory_and_offsets_broadcasts_and_status(zenoh_pair, tmp_path):
    a, b, _ = zenoh_pair
    run = run_id()
    reports: list[str] = []
    with StationBus(a, run, report=reports.append) as sb, FakeStation(sb) as st:
        f = tmp_path / "path.toml"
        f.write_text("[trajectory]\nyaw_rad = 0.3\nwaypoints = [{t = 12, p = [0, 0, 1]}, {t = 15, p = [2, 0, 1]}]\n")
        sent = operator.publish_trajectory(f, run, session=b)
        assert wait_until(lambda: len(st.broadcasts) == 1, 5.0)
        assert st.ctrl.trajectory.times_s == [12.0, 15.0] and st.ctrl.yaw_ref_rad == 0.3
        assert st.broadcasts[0] == sent
        # Bad trajectories are refused and reported; the controller keeps the last good one.
        pub = b.declare_publisher(bus_keys.StationKeys(run).trajectory)
        pub.put(b'{"schema": "skein.trajectory", "version": 1, "waypoints": [{"t": 0, "p": [NaN, 0, 0]}]}')
        pub.put(encode("trajectory", {"waypoints": [{"t": 0, "p": [0, 0, 0]}]}).replace(b'"version":1', b'"version":3'))
        assert wait_until(lambda: len(reports) == 2, 5.0), reports
        assert st.ctrl.trajectory.times_s == [12.0, 15.0] and len(st.broadcasts) == 1
        pub.undeclare()
        operator.publish_offsets(OffsetsUpdate({3: WaypointTrajectory.constant([2.0, -1.0, 0.0])}), run, session=b)
        assert wait_until(lambda: len(st.broadcasts) == 2, 5.0)
        assert st.ctrl.offsets[2].points.tolist() == [[2.0, -1.0, 0.0]]
        # Status: checked before it leaves, watched on the other side.
        status = {"t_s": 10.0, "state": "flying", "vehicles": [
            {"sysid": 1, "role": "leader", "link_ok": True, "armed": True, "mode": "lockstep",
             "pos_enu_m": [0.0, 0.0, 1.0], "formation_error_m": None},
            {"sysid": 2, "link_ok": False, "armed": True, "mode": "failsafe", "pos_enu_m": [1.0, 0.5, 1.2],
             "formation_error_m": 0.03}]}
        with pytest.raises(PayloadError, match=r"vehicles\[1\].pos_enu_m\[0\]"):
            sb.publish_status({**status, "vehicles": [status["vehicles"][0],
                                                      {**status["vehicles"][1], "pos_enu_m": [math_nan(), 0, 0]}]})
        stop = threading.Event()

        def publisher() -> None:
            while not stop.is_set():
                sb.publish_status(status)
                stop.wait(0.05)

        t = threading.Thread(target=publisher, daemon=True)
        t.start()
        try:
            seen = list(operator.watch_status(run, session=b, count=2, idle_timeout_s=5.0))
        finally:
            stop.set()
            t.join(5.0)
        assert len(seen) == 2 and seen[0]["vehicles"][1]["formation_error_m"] == 0.03
        assert seen[0]["schema"] == "skein.status" and seen[0]["vehicles"][0]["formation_error_m"] is None
    with pytest.raises(BusTimeoutError, match="no status"):
        list(operator.watch_status(run, session=b, idle_timeout_s=0.2))
    with pytest.raises(BusTimeoutError, match="nobody listens"):
        operator.publish_trajectory(PAPER, run, timeout_s=0.2, session=b)


def math_nan() -> float:
    return float("nan")


def test_a_client_started_before_its_router_waits_for_it():
    """`--zenoh-router`: a process (a plant, the wind service) started a moment before its router
    connects when the router comes up, instead of exiting (with no router at all it gives up after
    ROUTER_WAIT_MS)."""
    import zenoh

    from sitl_plant.bus.session import ROUTER_WAIT_MS, open_session, zenoh_config
    from tests.zenoh_helpers import loopback_endpoint

    ep = loopback_endpoint()
    opened: list[zenoh.Session] = []
    client = threading.Thread(target=lambda: opened.append(open_session(zenoh_config(router=ep))))
    t0 = time.monotonic()
    client.start()
    time.sleep(1.0)
    router = zenoh.open(zenoh_config(listen=[ep], mode="router"))
    try:
        client.join(timeout=ROUTER_WAIT_MS / 1000 + 5)
        assert opened and not client.is_alive()
        assert 1.0 <= time.monotonic() - t0 < ROUTER_WAIT_MS / 1000
        opened[0].close()
    finally:
        router.close()
    assert ROUTER_WAIT_MS <= 30_000  # bounded: nobody waits for ever
