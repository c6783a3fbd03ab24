"""The plant's array paths for a period against the per-endpoint paths they stand in for:

- ordinary wrench batches (`sitl_plant.wire.bulk`): two plants fed the same datagrams, one with the
  array path and one without, keep the same rotor commands, command times, lockstep flags, counters,
  states and sent bytes, bit for bit, and the array path takes exactly the batches in which every
  command is ordinary;
- the frames of a station on one socket (`link.send_run`): the datagrams `send_batched` makes, from
  the same links, split at the same frames."""

from __future__ import annotations

import select
import socket

import numpy as np
import pytest

from mavlink_dialect import mavlink
from sitl_plant.autopilot.status import ControlSource
from sitl_plant.config import PlantConfig, VehicleConfig
from sitl_plant.physics.params import VehicleParams
from sitl_plant.wire import link as link_mod
from sitl_plant.wire import server as server_mod
from sitl_plant.wire.server import Server

N = 5
W = VehicleParams().hover_thrust_n
KINDS = ("ordinary", "stale", "nan", "saturated", "wrong target", "twice", "new peer", "ordinary", "attitude",
         "back to wrenches", "ordinary")
ARRAY_PATH = {"ordinary": [True], "twice": [True], "new peer": [False, False]}
"""Per kind of batch, whether the array path takes it (the others: never). A new peer: its batch, and
the next one from the station's own socket again (a new peer once more). After an attitude target the
first wrench batch switches the vehicle back to wrenches (a mode change: per endpoint)."""


class Plant:
    """A lockstep plant `Server` of N vehicles and the station's socket(s) that talk to it."""

    def __init__(self) -> None:
        cfg = PlantConfig(vehicles=tuple(VehicleConfig(sysid=i + 1, port=0) for i in range(N)), lockstep=True)
        self.srv = Server(cfg)
        self.eps = self.srv.endpoints
        self.socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
        for s in self.socks:
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.heard: list[bytes] = []

    def receive(self, msgs: list, now: float, sock: int = 0) -> None:
        """One datagram of `msgs` to the first vehicle's port (routed to their targets), handled at `now`."""
        self.socks[sock].sendto(b"".join(m.pack(self.mav) for m in msgs), self.eps[0].link.address)
        assert self.srv._selector.select(5.0)
        self.srv._receive([self.eps[0]], now)

    def period(self, now: float) -> None:
        """Step when every vehicle has its command, send the frames, and keep what the station hears."""
        if all(ep.has_command for ep in self.eps):
            self.srv._control_period(now, realtime=False)
        self.srv._send_frames(now)
        for s in self.socks:
            select.select([s], [], [], 0.01)
            while True:
                try:
                    self.heard.append(s.recv(65536))
                except BlockingIOError:
                    break

    def close(self) -> None:
        for s in self.socks:
            s.close()
        self.srv.close()


def _batch(kind: str, eps: list, k: int) -> list:
    ttt = mavlink.MAVLink_thrust_torque_target_message
    msgs = [ttt(ep.frame_us, ep.sysid, 1, W * (1.2 + 0.01 * i), [0.01 * i, -0.02, 0.003 * k])
            for i, ep in enumerate(eps)]
    if kind == "stale":
        msgs[2].time_usec = eps[2].frame_us + 1
    elif kind == "nan":
        msgs[3].thrust = float("nan")
    elif kind == "saturated":
        msgs[1].thrust, msgs[1].torque = 4.0 * W, [0.5, 0.0, 0.0]
    elif kind == "wrong target":
        msgs.insert(0, ttt(eps[0].frame_us, 99, 1, W, [0.0, 0.0, 0.0]))
    elif kind == "twice":
        msgs.append(ttt(eps[0].frame_us, eps[0].sysid, 1, 1.1 * W, [0.0, 0.02, 0.0]))
    elif kind == "back to wrenches":
        pass
    elif kind == "attitude":
        msgs.append(mavlink.MAVLink_set_attitude_target_message(eps[4].frame_us // 1000, eps[4].sysid, 1, 0b111,
                                                                [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.6))
    return msgs


@pytest.fixture
def plants(monkeypatch: pytest.MonkeyPatch):
    on, off = Plant(), Plant()
    taken: list[bool] = []
    real = server_mod.apply_ordinary

    def apply(endpoints, *args):  # type: ignore[no-untyped-def]
        if endpoints is off.eps:
            return False  # the per-endpoint path, always
        taken.append(real(endpoints, *args))
        return taken[-1]

    monkeypatch.setattr(server_mod, "apply_ordinary", apply)
    monkeypatch.setattr(server_mod, "_BATCH_MIN_BYTES", 1)  # the batch decode for every datagram
    yield on, off, taken
    on.close()
    off.close()


def _same(on: Plant, off: Plant) -> None:
    a, b = on.srv, off.srv
    assert np.array_equal(a.plant.rotor_cmd, b.plant.rotor_cmd)
    assert np.array_equal(a.plant.state, b.plant.state)
    assert np.array_equal(a.fleet.board.last_command_wall, b.fleet.board.last_command_wall)
    for x, y in zip(on.eps, off.eps, strict=True):
        assert vars(x.stats) == vars(y.stats)
        assert (x.has_command, x.frame_us, x.ap.mode, x.ap.source) == (y.has_command, y.frame_us, y.ap.mode,
                                                                       y.ap.source)
    assert on.heard == off.heard


def test_the_array_path_is_the_per_endpoint_path_bit_for_bit(plants) -> None:
    on, off, taken = plants
    now = 1.0
    for p in (on, off):
        p.receive([mavlink.MAVLink_command_long_message(ep.sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0) for ep in p.eps],
                  now)
        p.period(now)
    assert all(ep.ap.armed for ep in on.eps)
    for k in range(3 * len(KINDS)):
        kind = KINDS[k % len(KINDS)]
        now += 0.002
        before = len(taken)
        for p in (on, off):
            p.receive(_batch(kind, p.eps, k), now, sock=1 if kind == "new peer" else 0)
            if kind == "new peer":  # the station moves back to its own socket
                p.receive(_batch("ordinary", p.eps, k), now)
            p.period(now)
        _same(on, off)
        if kind == "attitude":
            assert on.eps[4].ap.source is ControlSource.ATTITUDE  # what "back to wrenches" undoes
        # k == 0: the first wrench takes each vehicle offboard (a mode change: per endpoint).
        assert taken[before:] == ([False] if k == 0 else ARRAY_PATH.get(kind, [False])), kind
    stats = [vars(ep.stats) for ep in on.eps]
    assert all(s["rx_frames"] > 3 * len(KINDS) for s in stats)
    assert sum(s["stale_commands"] for s in stats) and sum(s["bad_values"] for s in stats)
    assert sum(s["saturated_commands"] for s in stats) and sum(s["wrong_target"] for s in stats)


class _Recorder:
    """A link stand-in that records what it is asked to send."""

    def __init__(self, name: int, sent: list) -> None:
        self.name, self.sent = name, sent

    def _sendto(self, buf, dest) -> None:  # type: ignore[no-untyped-def]
        self.sent.append((self.name, bytes(buf), list(dest)))


@pytest.mark.parametrize("limit", [60000, 100, 35])
def test_send_run_sends_the_datagrams_send_batched_sends(monkeypatch: pytest.MonkeyPatch, limit: int) -> None:
    monkeypatch.setattr(link_mod, "MAX_DATAGRAM_BYTES", limit)
    rng = np.random.default_rng(3)
    for n in (1, 2, 7):
        sizes = rng.integers(10, 40, size=n)
        bounds = [0, *np.cumsum(sizes).tolist()]
        buf = rng.integers(0, 256, size=bounds[-1], dtype=np.uint8).tobytes()
        dest = [("127.0.0.1", 1), ("127.0.0.1", 2)]
        a: list = []
        b: list = []
        link_mod.send_run([_Recorder(i, a) for i in range(n)], buf, bounds, dest)  # type: ignore[list-item]
        link_mod.send_batched({tuple(dest): [(_Recorder(i, b), memoryview(buf)[bounds[i]:bounds[i + 1]])
                                             for i in range(n)]})  # type: ignore[misc]
        assert a == b and b"".join(x[1] for x in a) == buf
        assert (len(a) > 1) == (limit < bounds[-1] and n > 1)
