"""The command-loss failsafe (sitl_plant/autopilot.py) pinned to its timeout with an injected clock.

`Autopilot.control(now, realtime)` takes the wall clock as an argument: the tests pass it exact
values, just before and just after `command_timeout_s`, through the per-vehicle and the fleet path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_plant.autopilot.attitude import AttitudeSetpoint
from sitl_plant.autopilot.fleet import Fleet
from sitl_plant.autopilot.modes import FlightMode
from sitl_plant.autopilot.status import SEV_CRITICAL, SEV_INFO, SEV_NOTICE, CommandResult, ControlSource, VehicleStatus
from sitl_plant.config import VehicleConfig
from sitl_plant.physics.params import InitialState
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.rotors import wrench
from tests.autopilot_helpers import PERIOD, TIMEOUT, Env, P, make_fleet


def _armed(z: float = 5.0, t0: float = 1.0):
    plant, fleet = make_fleet(z=z)
    ap = fleet.autopilots[0]
    assert ap.arm(t0) is None
    res, _ = ap.command_wrench(P.hover_thrust_n, np.zeros(3), t0)
    assert res is CommandResult.ACCEPTED
    ap.events.clear()
    return plant, fleet, ap


@pytest.mark.parametrize("path", ["autopilot", "fleet"])
def test_failsafe_fires_just_after_the_timeout_and_not_before(path):
    _, fleet, ap = _armed()
    control = ap.control if path == "autopilot" else fleet.control
    for now in (1.0, 1.1, 1.0 + TIMEOUT - 1e-9, 1.0 + TIMEOUT):  # at exactly the timeout: not yet (strict >)
        control(now, True)
        assert not ap.failsafe and ap.status is VehicleStatus.ACTIVE, now
    assert ap.events == []
    control(1.0 + TIMEOUT + 1e-9, True)
    assert ap.failsafe and ap.status is VehicleStatus.CRITICAL
    assert ap.events == [(SEV_CRITICAL, "failsafe: no command for 0.25 s, landing")]
    assert fleet.board.failsafe[0]  # mirrored for the fleet's compiled check
    control(1.0 + TIMEOUT + 0.5, True)
    assert len(ap.events) == 1  # fires once


def test_failsafe_never_fires_in_lockstep():
    _, fleet, ap = _armed()
    for now in (1.0 + TIMEOUT + 1e-9, 10.0, 1e6):
        ap.control(now, False)
        fleet.control(now, False)
    assert not ap.failsafe and ap.events == []


def test_every_accepted_command_restarts_the_timer():
    _, fleet, ap = _armed()
    ap.command_wrench(P.hover_thrust_n, np.zeros(3), 1.2)
    fleet.control(1.2 + TIMEOUT, True)
    assert not ap.failsafe  # 1.45 > 1.0 + TIMEOUT, but the timer restarted at 1.2
    fleet.control(1.2 + TIMEOUT + 1e-9, True)
    assert ap.failsafe
    # In OFFBOARD at attitude level (PX4's rule) every accepted setpoint restarts the offboard-loss
    # timer (COM_OF_LOSS_T), whose end is LOITER, not the wrench failsafe.
    _, fleet, ap = _armed()
    loss = ap.nav.p.offboard_loss_s
    ap.command_attitude(AttitudeSetpoint((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), P.hover_thrust_n), 1.4)
    assert ap.mode is FlightMode.OFFBOARD and ap.source is ControlSource.ATTITUDE
    fleet.control(1.4 + loss, True)
    assert ap.mode is FlightMode.OFFBOARD and not ap.failsafe
    fleet.control(1.4 + loss + 1e-9, True)
    assert ap.mode is FlightMode.LOITER and not ap.failsafe


def test_refused_commands_do_not_restart_the_timer():
    _, fleet, ap = _armed()
    res, _ = ap.command_wrench(-1.0, np.zeros(3), 1.2)
    assert res is CommandResult.BAD_VALUE
    fleet.control(1.0 + TIMEOUT + 1e-9, True)
    assert ap.failsafe
    res, why = ap.command_wrench(P.hover_thrust_n, np.zeros(3), 1.3)
    assert res is CommandResult.REFUSED and "failsafe" in why


def test_the_timer_starts_at_arming_and_a_disarmed_vehicle_never_fails_safe():
    _, fleet, ap = _armed()
    ap.disarm()
    fleet.control(100.0, True)
    ap.control(100.0, True)
    assert not ap.failsafe
    ap.arm(100.0)
    ap.control(100.0 + TIMEOUT, True)
    assert not ap.failsafe
    ap.control(100.0 + TIMEOUT + 1e-9, True)
    assert ap.failsafe


def test_the_timeout_is_the_configured_one_per_vehicle():
    plant = Plant([P, P], [InitialState((0.0, 0.0, 5.0)), InitialState((2.0, 0.0, 5.0))])
    fleet = Fleet(plant, [VehicleConfig(sysid=1, command_timeout_s=0.125),
                          VehicleConfig(sysid=2, command_timeout_s=0.5)], Env(), PERIOD)
    a, b = fleet.autopilots
    for ap in (a, b):
        ap.arm(0.0)
        ap.command_wrench(P.hover_thrust_n, np.zeros(3), 0.0)  # wrench level: the failsafe's timer runs
    fleet.control(0.125, True)
    assert not a.failsafe and not b.failsafe
    fleet.control(0.125 + 1e-9, True)
    assert a.failsafe and not b.failsafe
    fleet.control(0.5, True)
    assert not b.failsafe
    fleet.control(0.5 + 1e-9, True)
    assert b.failsafe
    # FS_TIMEOUT changes it at run time.
    assert b.get_param("FS_TIMEOUT") == 0.5
    assert a.set_param("FS_TIMEOUT", 2.0) is None
    assert a.command_timeout_s == 2.0 and fleet.board.command_timeout_s[0] == 2.0


def test_clearing_restarts_the_timer_and_arming_clears():
    _, fleet, ap = _armed()
    fleet.control(2.0, True)
    assert ap.failsafe
    assert ap.clear_failsafe(3.0) is None
    assert not ap.failsafe and ap.events[-1] == (SEV_NOTICE, "failsafe cleared")
    fleet.control(3.0 + TIMEOUT, True)
    assert not ap.failsafe
    fleet.control(3.0 + TIMEOUT + 1e-9, True)
    assert ap.failsafe
    assert ap.arm(4.0) is None
    assert not ap.failsafe and ap.armed and ap.events[-1] == (SEV_NOTICE, "failsafe cleared by arming")
    ap.control(4.0 + TIMEOUT, True)
    assert not ap.failsafe


@pytest.mark.parametrize("vz,roll,pitch", [(0.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.5, 0.3, 0.0), (0.0, 1.2, 0.0),
                                           (0.2, 0.3, 0.5), (-10.0, 0.0, 0.0), (10.0, 0.0, 0.0)])
def test_failsafe_descent_thrust(vz, roll, pitch):
    """Level, hold the yaw, descend at 0.5 m/s: thrust m (g + k_vz (-0.5 - vz)) / max(cos roll cos pitch,
    0.5), within 5 %..90 % of full thrust."""
    plant, _, ap = _armed()
    plant.state[0, 5] = vz
    plant.state[0, 6] = roll
    plant.state[0, 7] = pitch
    plant.state[0, 8] = 0.7
    ap.control(2.0, True)
    assert ap.failsafe and ap._hold_yaw == 0.7
    g = ap.gains
    want = P.mass_kg * (P.gravity_mps2 + g.k_vz * (-g.descent_mps - vz)) / max(math.cos(roll) * math.cos(pitch), 0.5)
    want = min(max(want, 0.05 * P.thrust_max_n), 0.9 * P.thrust_max_n)
    thrust, _ = wrench(plant.rotor_cmd[0], ap.p_row)
    assert thrust == pytest.approx(want, rel=1e-9)


def test_failsafe_landing_disarms_after_landed_s_on_the_ground():
    _, fleet, ap = _armed(z=0.0)
    fleet.control(2.0, True)
    assert ap.failsafe and ap.on_ground()
    n = round(ap.gains.landed_s / PERIOD)
    for _ in range(n - 1):
        fleet.after_step()
    assert ap.failsafe and ap.armed
    fleet.after_step()
    assert not ap.failsafe and not ap.armed and ap.status is VehicleStatus.STANDBY
    assert ap.events[-2:] == [(SEV_NOTICE, "failsafe landing complete"), (SEV_INFO, "disarmed: failsafe")]


def test_failsafe_ground_time_restarts_when_it_leaves_the_ground():
    plant, fleet, ap = _armed(z=0.0)
    fleet.control(2.0, True)
    n = round(ap.gains.landed_s / PERIOD)
    for _ in range(n - 1):
        fleet.after_step()
    plant.state[0, 2] = 0.02  # bounced up (below the 'airborne' height)
    fleet.after_step()
    plant.state[0, 2] = 0.0
    for _ in range(n - 1):
        fleet.after_step()
    assert ap.armed
    fleet.after_step()
    assert not ap.armed
