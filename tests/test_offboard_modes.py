"""Issue 14, over MAVLink: `fly --command attitude` in lockstep flies what `simulate` flies; a vehicle that
refuses OFFBOARD, or leaves it in flight, is named and the station stops cleanly (the others land).

The plants run in a thread of this process (`plant_wire_helpers.running`), so that one vehicle's
autopilot can be made to refuse the mode (as a PX4 without a position estimate does) or to leave it
(as when its pilot takes over); everything else is the real plant and the real station on loopback.
"""

from __future__ import annotations

import numpy as np
import pytest

from gcs_formation.log.metrics import tracking_errors
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate
from sitl_plant.autopilot.modes import FlightMode
from sitl_plant.autopilot.vehicle import Autopilot
from tests.plant_wire_helpers import config, running
from tests.sitl_helpers import fly_station

pytestmark = pytest.mark.slow  # flights of a few simulated seconds over loopback


def _fly(s, srv, duration_s: float, lockstep: bool = True):
    events: list[str] = []
    rec, station = fly_station(s, {ep.sysid: ep.address for ep in srv.endpoints}, duration_s, lockstep=lockstep,
                               log=events.append)
    return rec, events, station


@pytest.mark.parametrize("command", ["attitude", "rates"])
@pytest.mark.heavy
def test_lockstep_attitude_command_agrees_with_in_process(command):
    s = load_scenario("paper").with_command(command)
    with running(config(3, lockstep=True)) as srv:
        rec, _, _ = _fly(s, srv, 4.0)
        modes = [ap.mode for ap in srv.fleet.autopilots]
    sim, _ = simulate(s, duration_s=4.0)
    assert len(rec.t_s) == len(sim.t_s)
    win = rec.t_s >= 3.0
    diff = tracking_errors(rec)[win] - tracking_errors(sim)[win]
    assert np.sqrt(np.mean(diff**2, axis=0)).max() < 1e-3
    assert rec.meas[-1, 0, 2] > 0.9
    assert all(m is FlightMode.OFFBOARD for m in modes)
    texts = [e.text for e in rec.events]
    assert all(f"system id {i}: mode OFFBOARD" in texts for i in (1, 2, 3)), texts


def test_a_vehicle_that_refuses_offboard_is_named_and_the_others_land(monkeypatch):
    plain = Autopilot.set_mode

    def refusing(self, mode, now):
        if mode is FlightMode.OFFBOARD and self.i == 2:
            return "no position estimate"
        return plain(self, mode, now)

    monkeypatch.setattr(Autopilot, "set_mode", refusing)
    s = load_scenario("paper").with_command("attitude")
    with running(config(3, lockstep=True)) as srv:
        rec, events, station = _fly(s, srv, 20.0)
        armed = [ap.armed for ap in srv.fleet.autopilots]
    said = [e for e in events if "system id 3" in e]
    assert said and ("refused OFFBOARD (MAV_RESULT_TEMPORARILY_REJECTED: mode OFFBOARD denied: no position estimate); "
                     "stopping: the others land") in said[0]
    assert rec.t_s[-1] < 1.0  # stopped at once, not flown for 20 s
    assert station.released == {3}
    assert armed[:2] == [False, False]  # the others landed (never far off the ground) and were disarmed


@pytest.mark.parametrize(("who", "lockstep"), [(1, True), (0, True), (1, False)])
@pytest.mark.alone
def test_a_vehicle_that_leaves_offboard_in_flight_is_named_and_the_others_land(monkeypatch, who, lockstep):
    """A follower (row 1) or the leader (row 0) is switched to LOITER at 2 s, as by its pilot; a leader
    that left is held where it was seen last, and the followers land under it. In real time too: the
    vehicle that left is then sent nothing more."""
    plain = Autopilot.control

    def pilot_takes_over(self, now, realtime):
        if self.i == who and self.plant.t_s >= 2.0 and self.mode is FlightMode.OFFBOARD:
            self.set_mode(FlightMode.LOITER, now)
        return plain(self, now, realtime)

    monkeypatch.setattr(Autopilot, "control", pilot_takes_over)
    s = load_scenario("paper").with_command("attitude")
    with running(config(3, lockstep=lockstep)) as srv:
        rec, events, station = _fly(s, srv, 20.0, lockstep)
        aps = srv.fleet.autopilots
        state = srv.plant.state.copy()
        armed, mode = [ap.armed for ap in aps], aps[who].mode
    sysid = who + 1
    said = [e for e in events if f"system id {sysid}: left OFFBOARD" in e]
    assert said and "left OFFBOARD (now LOITER); stopping: the others land" in said[0]
    # The scenario ended when it was seen (heartbeats: 1 Hz of wall time), on the station's clock: in real
    # time it started a little after the plants', so it reads less than their 2 s at the switch.
    assert 1.0 < rec.t_s[-1] < 8.0
    assert station.released == {sysid}
    others = [i for i in range(3) if i != who]
    assert [armed[i] for i in others] == [False, False] and armed[who]  # the others landed and were disarmed
    assert all(state[i, 2] < 0.05 for i in others)
    assert mode is FlightMode.LOITER and state[who, 2] > 0.1  # still in the air, flown by itself
