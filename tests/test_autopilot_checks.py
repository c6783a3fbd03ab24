"""The autopilot's per-period checks (sitl_plant/autopilot.py): which vehicles the fleet's compiled
pre-checks pick, and `after_step`'s touchdown, crash, lift-off and state-sanity rules at their limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_plant.autopilot.fleet import _after_step_attention, _control_attention
from sitl_plant.autopilot.modes import FlightMode
from sitl_plant.autopilot.status import SEV_INFO, STATE_LIMIT, VehicleStatus
from sitl_plant.physics.dynamics import EUL, OMG, POS, VEL
from tests.autopilot_helpers import P, make_fleet


def test_control_attention_picks_exactly_the_vehicles_with_something_to_do():
    armed = np.array([True, True, True, True, False, True, True])
    failsafe = np.array([True, False, False, False, True, False, False])
    attitude = np.array([False, True, False, False, True, False, False])
    last = np.array([0.0, 0.0, 0.0, 0.8, 0.0, 0.75, 0.74])
    timeout = np.full(7, 0.25)
    # 0: failsafe; 1: attitude; 2: timed out (real time); 3: fresh; 4: disarmed; 5: exactly at the timeout;
    # 6: just past it.
    got = _control_attention(armed, failsafe, attitude, last, timeout, 1.0, True)
    assert got.tolist() == [0, 1, 2, 6]
    assert _control_attention(armed, failsafe, attitude, last, timeout, 1.0, False).tolist() == [0, 1]
    assert _control_attention(armed[:3], failsafe[:3], attitude[:3], last[:3], timeout[:3], 0.1, True).tolist() == \
        [0, 1]


def _after_step_inputs():
    _, fleet = make_fleet(n=5, z=0.0)
    plant, b = fleet.plant, fleet.board
    plant.state[1, POS + 2] = 2.0  # flying, known airborne: nothing to do
    b.airborne[1] = True
    plant.state[2, POS + 2] = 0.06  # just lifted off, not yet flagged airborne
    plant.state[3, POS + 2] = 0.05  # exactly the airborne height: not yet
    plant.state[4, POS + 2] = 0.0  # on the ground while flagged airborne: touchdown
    b.airborne[4] = True
    return fleet


def test_after_step_attention_picks_touchdowns_liftoffs_failsafes_and_bad_states():
    fleet = _after_step_inputs()
    p, b = fleet.plant, fleet.board
    wind = np.zeros((5, 3))

    def picked():
        return _after_step_attention(p.state, p.rotor_cmd, wind, p.packed_params, b.last_good, b.airborne,
                                     b.failsafe, b.airborne_m, STATE_LIMIT, b.sink_mps).tolist()

    assert picked() == [2, 4]
    assert np.array_equal(b.last_good[1], p.state[1]) and np.array_equal(b.last_good[3], p.state[3])
    b.failsafe[0] = True
    p.state[3, OMG] = math.nan
    p.state[1, VEL] = 2 * STATE_LIMIT
    assert picked() == [0, 1, 2, 3, 4]
    p.state[1, VEL] = STATE_LIMIT  # at the limit: still sane
    assert 1 not in picked()


def _on_ground_after_flight(impact: float):
    _, fleet = make_fleet(z=0.0)
    ap = fleet.autopilots[0]
    ap.arm(0.0)
    ap.airborne = True
    last = ap.plant.state[0].copy()
    last[POS + 2] = 0.01
    last[VEL + 2] = -impact
    ap._last_good = last
    return fleet, ap


@pytest.mark.parametrize("impact", [0.5, 2.0, 3.0])
def test_a_touchdown_at_or_below_the_crash_speed_is_a_landing(impact):
    fleet, ap = _on_ground_after_flight(impact)
    fleet.after_step()
    assert not ap.airborne and not ap.emergency and ap.armed
    assert ap.events[-1] == (SEV_INFO, f"landed at {impact:.1f} m/s")


@pytest.mark.parametrize("impact", [3.01, 6.0])
def test_a_touchdown_faster_than_the_crash_speed_is_an_emergency(impact):
    fleet, ap = _on_ground_after_flight(impact)
    fleet.after_step()
    assert ap.emergency and not ap.armed and ap.status is VehicleStatus.EMERGENCY
    assert np.array_equal(ap.plant.rotor_cmd[0], np.zeros(4))


def test_a_sideways_or_horizontal_speed_is_not_the_impact():
    fleet, ap = _on_ground_after_flight(1.0)
    last = ap._last_good.copy()
    last[VEL] = -10.0
    last[VEL + 1] = -10.0
    last[EUL] = 1.0  # not the impact either (VEL * 2 = 6 = EUL)
    ap._last_good = last
    fleet.after_step()
    assert not ap.emergency and ap.events[-1] == (SEV_INFO, "landed at 1.0 m/s")


def test_liftoff_is_flagged_above_the_airborne_height_only():
    _, fleet = make_fleet(z=0.0)
    ap = fleet.autopilots[0]
    plant = ap.plant
    plant.state[0, POS] = 1.0  # x and y beyond the height must not count
    plant.state[0, POS + 1] = 1.0
    ap.after_step()
    assert not ap.airborne  # on the ground
    plant.state[0, POS + 2] = ap.gains.airborne_m
    ap.after_step()
    assert not ap.airborne
    plant.state[0, POS + 2] = ap.gains.airborne_m + 1e-6
    ap.after_step()
    assert ap.airborne


def test_grounded_needs_the_altitude_at_the_ground():
    """Flagged airborne, resting-like state but 1 cm up: not a touchdown (z, not x or y, decides)."""
    _, fleet = make_fleet(z=0.0)
    ap = fleet.autopilots[0]
    ap.airborne = True
    ap.plant.state[0, POS] = -5.0
    ap.plant.state[0, POS + 1] = -5.0
    ap.plant.state[0, POS + 2] = 0.01
    ap.after_step()
    assert ap.airborne and ap.events == []
    ap.plant.state[0, POS + 2] = 1e-9  # at the ground's tolerance: down
    ap.plant.state[0, POS] = 0.0
    ap.plant.state[0, POS + 1] = 0.0
    ap.after_step()
    assert not ap.airborne and ap.events[-1][1].startswith("landed")


@pytest.mark.parametrize("bad", [math.nan, math.inf, 2 * STATE_LIMIT])
def test_an_insane_state_goes_back_to_the_last_good_one_at_rest(bad):
    _, fleet = make_fleet(z=3.0)
    ap = fleet.autopilots[0]
    ap.arm(0.0)
    good = ap.plant.state[0].copy()
    good[VEL:VEL + 3] = (1.0, 2.0, 3.0)
    good[OMG:OMG + 3] = (0.1, 0.2, 0.3)
    good[EUL] = 0.2
    good[12:16] = (10.0, 11.0, 12.0, 13.0)  # rotor speeds: kept as they were
    ap._last_good = good
    ap.plant.state[0, VEL] = bad
    ap.after_step()
    x = ap.plant.state[0]
    assert x[POS + 2] == 3.0 and x[EUL] == 0.2
    assert np.array_equal(x[VEL:VEL + 3], np.zeros(3)) and np.array_equal(x[OMG:OMG + 3], np.zeros(3))
    assert np.array_equal(x[12:16], good[12:16])
    assert ap.emergency and not ap.armed


def test_a_state_at_the_limit_is_still_sane():
    _, fleet = make_fleet(z=3.0)
    ap = fleet.autopilots[0]
    ap.arm(0.0)
    ap.plant.state[0, VEL] = STATE_LIMIT
    ap.after_step()
    assert not ap.emergency and ap.armed


def test_emergency_reason_names_what_went_wrong(monkeypatch):
    for bad, why in ((math.nan, "non-finite plant state"), (2 * STATE_LIMIT, "plant state diverged")):
        _, fleet = make_fleet(z=3.0)
        ap = fleet.autopilots[0]
        seen = []
        monkeypatch.setattr(type(ap), "_emergency", lambda self, w, seen=seen: seen.append(w))
        ap.plant.state[0, VEL] = bad
        ap.after_step()
        assert seen == [why]
        monkeypatch.undo()


def test_failsafe_levels_and_holds_the_yaw():
    """Level at the held yaw and at rest: the failsafe asks for no torque (it levels, keeps the heading)."""
    from sitl_plant.physics.rotors import wrench

    _, fleet = make_fleet(z=5.0)
    ap = fleet.autopilots[0]
    ap.arm(0.0)
    ap.command_wrench(P.hover_thrust_n, np.zeros(3), 0.0)  # wrench level: the failsafe's timer runs
    ap.plant.state[0, EUL + 2] = 1.1
    ap.control(1.0, True)
    assert ap.failsafe
    _, tau = wrench(ap.plant.rotor_cmd[0], ap.p_row)
    assert np.allclose(tau, 0.0, atol=1e-12)
    ap.plant.state[0, EUL] = 0.2  # rolled: it torques back
    ap.control(1.01, True)
    _, tau = wrench(ap.plant.rotor_cmd[0], ap.p_row)
    assert tau[0] < -1e-3 and P.mass_kg > 0


def test_touchdown_is_decided_by_the_altitude_and_resting_alone():
    """Other state components (x, vx, rotor speeds) do not matter; thrust above the weight on the
    ground is not a touchdown (the vehicle is lifting off)."""
    from sitl_plant.physics.dynamics import ROT

    _, fleet = make_fleet(z=0.0)
    ap = fleet.autopilots[0]
    ap.arm(0.0)
    ap.airborne = True
    ap.plant.set_command(0, 1.5 * P.hover_thrust_n, np.zeros(3))
    ap.plant.state[0, ROT:ROT + 4] = ap.plant.rotor_cmd[0]  # as after a physics step without lag
    ap.after_step()
    assert ap.airborne and ap.events[-1] == (SEV_INFO, "armed")  # pushed up: not down
    ap.plant.stop_rotors(0)
    x = ap.plant.state[0]
    x[ROT:ROT + 4] = 0.0
    x[POS] = 5.0
    x[POS + 1] = 5.0
    x[VEL] = 0.5
    x[ROT + 2] = 5.0
    ap.after_step()
    assert not ap.airborne and ap.events[-1][1].startswith("landed")


def test_a_wrench_after_an_attitude_setpoint_is_flown_as_sent():
    from sitl_plant.autopilot.attitude import AttitudeSetpoint
    from sitl_plant.autopilot.status import ControlSource
    from sitl_plant.physics.rotors import mix

    _, fleet = make_fleet(z=5.0)
    ap = fleet.autopilots[0]
    ap.arm(0.0)
    ap.command_attitude(AttitudeSetpoint((0.3, 0.0, 0.0), (0.0, 0.0, 0.0), P.hover_thrust_n), 0.0)
    tau = np.array([0.05, -0.02, 0.01])
    ap.command_wrench(P.hover_thrust_n, tau, 0.01)
    assert ap.source is ControlSource.WRENCH and ap.setpoint is not None
    ap.control(0.02, True)
    assert np.array_equal(ap.plant.rotor_cmd[0], mix(P.hover_thrust_n, tau, ap.p_row))


@pytest.mark.parametrize("euler,rates,sign", [((0.3, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0),
                                              ((-0.3, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0),
                                              (None, (0.5, 0.0, 0.0), 1.0), (None, (-0.5, 0.0, 0.0), -1.0)])
def test_attitude_setpoint_steers_to_the_angles_or_the_rates(euler, rates, sign):
    from sitl_plant.autopilot.attitude import AttitudeSetpoint
    from sitl_plant.physics.rotors import wrench

    _, fleet = make_fleet(z=5.0)
    ap = fleet.autopilots[0]
    ap.arm(0.0)
    ap.command_attitude(AttitudeSetpoint(euler, rates, P.hover_thrust_n), 0.0)
    assert ap.set_mode(FlightMode.OFFBOARD, 0.0) is None  # flown in OFFBOARD only (PX4's rule)
    fleet.control(0.01, True)
    _, tau = wrench(ap.plant.rotor_cmd[0], ap.p_row)
    assert sign * tau[0] > 1e-3 and abs(tau[1]) < 1e-9
