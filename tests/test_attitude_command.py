"""Issue 14, in-process: the attitude and rate commands (`control.setpoints`), the wire's quaternion and
normalised thrust both ways, and the in-process model of the vehicle's own inner loop against the
SITL vehicle's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs_formation.control.formation import euler_rates
from gcs_formation.control.outputs import N_OUT, O_PSI_D, O_RATE_D, O_SIN_D, O_THRUST
from gcs_formation.control.setpoints import ATTITUDE, RATES, attitude_targets, body_rates_flu
from gcs_formation.log.metrics import tracking_errors
from gcs_formation.scenario.model import ScenarioError
from gcs_formation.scenario.parse import load_scenario, parse_scenario
from gcs_formation.simulate import OnboardAttitude, simulate
from mavlink_dialect.frames import (
    euler_to_quaternion,
    normalised_to_thrust,
    quaternion_to_euler,
    rotation_body_to_world,
    thrust_to_normalised,
)
from sitl_plant.autopilot.attitude import AttitudeGains, AttitudeSetpoint, attitude_torque, gain_rows, setpoint_wrench
from sitl_plant.physics.params import pack_params
from sitl_plant.physics.rotors import allocate

RNG = np.random.default_rng(14)


def test_quaternion_round_trip_and_rotation():
    for _ in range(50):
        e = (RNG.uniform(-1.2, 1.2), RNG.uniform(-1.4, 1.4), RNG.uniform(-math.pi, math.pi))
        q = euler_to_quaternion(*e)
        assert math.isclose(sum(v * v for v in q), 1.0, rel_tol=1e-12)
        assert np.allclose(quaternion_to_euler(list(q)), e, atol=1e-12)
        w, x, y, z = q  # the quaternion's own rotation matrix is R(eta)
        r_q = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        assert np.allclose(r_q, rotation_body_to_world(*e), atol=1e-12)


def test_normalised_thrust_is_the_inverse_of_what_the_vehicle_reads():
    hover_norm, hover_n, max_n = 0.523, 13.39, 25.58
    for t in (0.0, 1.0, 6.5, 13.39, 20.0):
        norm = thrust_to_normalised(t, hover_norm, hover_n)
        assert 0.0 <= norm <= 1.0
        assert math.isclose(normalised_to_thrust(norm, hover_norm, hover_n, max_n), t, rel_tol=1e-12, abs_tol=1e-12)
    assert normalised_to_thrust(thrust_to_normalised(1e3, hover_norm, hover_n), hover_norm, hover_n, max_n) <= max_n
    # Believed lighter than it is: the vehicle's own hover thrust scales the command (MPC_THR_HOVER).
    norm = thrust_to_normalised(1.3 * 9.81, hover_norm, 1.3 * 9.81)
    assert math.isclose(normalised_to_thrust(norm, hover_norm, 1.365 * 9.81, max_n), 1.365 * 9.81, rel_tol=1e-12)
    assert math.isnan(normalised_to_thrust(math.nan, hover_norm, hover_n, max_n))
    assert normalised_to_thrust(-0.5, hover_norm, hover_n, max_n) == -0.5  # for the vehicle to refuse


def test_body_rates_invert_the_euler_rate_map():
    eta = RNG.uniform(-0.6, 0.6, size=(20, 3))
    deta = RNG.normal(size=(20, 3))
    omega = body_rates_flu(eta, deta)
    back = np.array([euler_rates(eta[i], omega[i]) for i in range(20)])
    assert np.allclose(back, deta, atol=1e-12)


def _outputs(n: int) -> tuple[np.ndarray, np.ndarray]:
    out = np.zeros((n, N_OUT))
    out[:, O_THRUST] = RNG.uniform(8.0, 18.0, n)
    out[:, O_SIN_D:O_SIN_D + 2] = RNG.uniform(-0.5, 0.5, (n, 2))
    out[:, O_PSI_D] = RNG.uniform(-0.3, 0.3, n)
    out[:, O_RATE_D:O_RATE_D + 3] = RNG.normal(scale=0.5, size=(n, 3))
    meas = np.zeros((n, 12))
    meas[:, 2] = 1.0
    meas[:, 6:9] = RNG.uniform(-0.4, 0.4, (n, 3))
    meas[:, 9:12] = RNG.normal(scale=0.3, size=(n, 3))
    return out, meas


def test_attitude_targets():
    out, meas = _outputs(4)
    att = attitude_targets(out, meas, ATTITUDE)
    assert np.allclose(np.sin(att.euler_enu[:, 0:2]), out[:, O_SIN_D:O_SIN_D + 2])
    assert np.array_equal(att.euler_enu[:, 2], out[:, O_PSI_D]) and not att.rates_flu.any()
    assert np.array_equal(att.thrust_n, out[:, O_THRUST])
    rates = attitude_targets(out, meas, RATES)
    assert rates.euler_enu is None
    assert np.allclose(rates.rates_flu, body_rates_flu(meas[:, 6:9], out[:, O_RATE_D:O_RATE_D + 3]))
    with pytest.raises(ValueError, match="wrench"):
        attitude_targets(out, meas, "wrench")


@pytest.mark.parametrize("command", [ATTITUDE, RATES])
def test_the_in_process_inner_loop_is_the_sitl_vehicles(command):
    """The fleet kernel gives, vehicle by vehicle, the vehicle's law (numpy's `attitude_torque`, then the
    prioritised allocation, with its own true parameters), and exactly what `Autopilot.control` flies."""
    sc = load_scenario("paper")
    onboard = OnboardAttitude(sc, command)
    out, meas = _outputs(len(sc.vehicles))
    state = np.zeros((len(sc.vehicles), 13))
    state[:, 0:12] = meas
    got = onboard.wrenches(state, out, meas)
    tg = attitude_targets(out, meas, command)
    for i, v in enumerate(sc.vehicles):
        p = v.true_params
        hover_norm = round(p.hover_thrust_n / p.thrust_max_n, 3)
        thrust = normalised_to_thrust(thrust_to_normalised(tg.thrust_n[i], hover_norm, v.nominal_params.hover_thrust_n),
                                      hover_norm, p.hover_thrust_n, p.thrust_max_n)
        assert math.isclose(thrust, tg.thrust_n[i] * 1.05, rel_tol=1e-9)  # the true mass hovers at MPC_THR_HOVER
        # The vehicle's law written out with numpy: the geometric attitude controller, then the allocation.
        r_des = None if tg.euler_enu is None else rotation_body_to_world(*tg.euler_enu[i])
        tau = attitude_torque(state[i], r_des, tg.rates_flu[i], p, AttitudeGains())
        t, tau, _ = allocate(thrust, tau, pack_params([p])[0])
        assert np.allclose(got[i], [t, *tau], rtol=1e-12, atol=1e-12)
        # And what the SITL vehicle itself flies for that setpoint (`Autopilot.control`).
        euler = None if tg.euler_enu is None else tuple(tg.euler_enu[i])
        sp = AttitudeSetpoint(euler, tuple(tg.rates_flu[i]), thrust)  # type: ignore[arg-type]
        t_v, tau_v = setpoint_wrench(state[i], sp, pack_params([p])[0], gain_rows(AttitudeGains()))
        assert np.array_equal(got[i], [t_v, *tau_v])


def test_command_is_checked():
    sc = load_scenario("paper")
    assert sc.command == "wrench" and sc.with_command("attitude").command == "attitude"
    with pytest.raises(ScenarioError, match="--command: must be one of wrench, attitude, rates"):
        sc.with_command("foo")
    with pytest.raises(ScenarioError, match="needs a backstepping controller"):
        sc.with_command("rates").with_controller("pid")
    with pytest.raises(ScenarioError, match="needs a backstepping controller"):
        sc.with_controller("pid").with_command("attitude")
    assert parse_scenario('command = "attitude"\n' + sc.source, "x").command == "attitude"
    with pytest.raises(ScenarioError, match="command: must be one of"):
        parse_scenario('command = "torque"\n' + sc.source, "x")


def test_attitude_command_flies_the_paper_take_off():
    """4 s of the paper scenario flown by attitude targets: the leader is up at its first corner, every
    vehicle within 15 cm of its reference (as the wrench flies it: 1, 10 and 6 cm)."""
    sc = load_scenario("paper").with_command(ATTITUDE)
    rec, _ = simulate(sc, duration_s=4.0)
    assert rec.meas[-1, rec.leader, 2] > 0.95
    assert np.all(np.linalg.norm(tracking_errors(rec)[-1], axis=1) < 0.15)


@pytest.mark.parametrize(("argv", "said"), [
    (["simulate", "--command", "foo"], "--command: must be one of wrench, attitude, rates, got 'foo'"),
    (["simulate", "--command", "attitude", "--controller", "pid"], "needs a backstepping controller"),
    (["fly", "--external-leader", "127.0.0.1:14599", "--lockstep"], "--external-leader: flies in real time"),
    (["fly", "--external-leader", "nowhere"], "--external-leader"),
])
def test_bad_command_line_input_is_one_line(argv, said, capsys):
    from gcs_formation.cli.main import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err and err.count("\n") == 1, err


def test_the_station_packs_set_attitude_target_as_pymavlink_does():
    """`OffboardControl.send`: the batch-packed SET_ATTITUDE_TARGET frames are byte for byte pymavlink's,
    their fields the wire's inverse of what the vehicle reads; the OFFBOARD request rides along once."""
    from gcs_formation.station.links import GCS_COMPID, GCS_SYSID, VehicleLink
    from gcs_formation.station.offboard import OffboardControl
    from mavlink_dialect import mavlink
    from mavlink_dialect.frames import euler_enu_to_ned

    sc = load_scenario("paper").with_command(ATTITUDE)
    links = [VehicleLink(v.sysid, ("127.0.0.1", 9)) for v in sc.vehicles]
    sent: list[list[bytes]] = []

    class Sink:
        def send_packed(self, idx, datas):
            sent.append(datas)

    try:
        for lk in links:
            lk.params["MPC_THR_HOVER"] = 0.52
        oc = OffboardControl(sc, links)
        out, meas = _outputs(3)
        for _ in range(2):
            oc.send(Sink(), [0, 1, 2], [4000, 4000, 4000], out, meas, {2})
    finally:
        for lk in links:
            lk.close()
    parser = mavlink.MAVLink(None)
    ref = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
    tg = attitude_targets(out, meas, ATTITUDE)
    for rnd, datas in enumerate(sent):
        for i, data in enumerate(datas):
            msgs = parser.parse_buffer(data)
            assert [m.get_type() for m in msgs] == ["SET_ATTITUDE_TARGET"] + (["COMMAND_LONG"] if rnd == 0 else [])
            m = msgs[0]
            ref.seq = m.get_seq()
            assert data.startswith(mavlink.MAVLink_set_attitude_target_message(
                m.time_boot_ms, m.target_system, m.target_component, m.type_mask, m.q, m.body_roll_rate,
                m.body_pitch_rate, m.body_yaw_rate, m.thrust).pack(ref))
            assert m.time_boot_ms == 4 and m.target_system == sc.vehicles[i].sysid and m.type_mask == 7
            if i == 2:  # touched down: level, no thrust
                assert list(m.q) == [1.0, 0.0, 0.0, 0.0] and m.thrust == 0.0
                continue
            e_ned = euler_enu_to_ned(tg.euler_enu[i])
            assert np.allclose(quaternion_to_euler(list(m.q)), e_ned, atol=1e-6)
            believed = sc.vehicles[i].nominal_params.hover_thrust_n
            assert math.isclose(m.thrust, tg.thrust_n[i] * 0.52 / believed, rel_tol=1e-6)
            if rnd == 0:
                mode = msgs[1]
                assert (mode.command, mode.param1, mode.param2) == (mavlink.MAV_CMD_DO_SET_MODE, 1.0, 6.0)
