"""Scenario files: built-ins load, bad files get an error that names the key and the problem."""

import math

import pytest

from gcs_formation.scenario.model import ScenarioError
from gcs_formation.scenario.parse import load_scenario, parse_scenario

BASE = """
duration_s = 5.0
[trajectory]
waypoints = [{ t = 0.0, p = [0.0, 0.0, 0.0] }, { t = 2.0, p = [0.0, 0.0, 1.0] }]
[[vehicles]]
sysid = 1
role = "leader"
[[vehicles]]
sysid = 2
role = "follower"
offset_m = [1.0, 0.0, 0.0]
"""


def test_paper_scenario_is_spec_section_6():
    s = load_scenario("paper")
    assert [v.sysid for v in s.vehicles] == [1, 2, 3] and s.leader_index == 0 and s.frame == "full"
    assert s.duration_s == 20.0 and s.physics_dt_s == 0.001 and s.control_period_s == 0.002
    lead, f1, f2 = s.vehicles
    assert lead.wind.speed_mps == 10.0 and f1.wind.speed_mps == 5.0
    assert math.isclose(lead.wind.direction_rad, 7 * math.pi / 4)
    assert math.isclose(f1.true_params.mass_kg, 1.05 * 1.3) and f1.nominal_params.mass_kg == 1.3
    assert math.isclose(f2.true_params.izz_kgm2, 1.05 * 0.142)
    assert f1.offsets.sample(0.0)[0].tolist() == [1.0, 0.5, 0.2]
    assert f2.initial.pos_enu_m == (1.0, 1.0, 0.0)
    p, v = s.trajectory.sample(10.0)
    assert p.tolist() == pytest.approx([2 / 3, 1.0, 1.0]) and v.tolist() == pytest.approx([-1 / 6, 0.0, 0.0])
    assert load_scenario("swarm21").frame == "yaw" and len(load_scenario("swarm21").vehicles) == 21


def test_time_varying_offsets():
    text = BASE.replace('offset_m = [1.0, 0.0, 0.0]', 'offsets = [{ t = 0.0, L = [1.0, 0.0, 0.0] }, '
                        '{ t = 4.0, L = [3.0, 0.0, 0.0] }]')
    f = parse_scenario(text).vehicles[1]
    pos, vel = f.offsets.sample(2.0)
    assert pos.tolist() == [2.0, 0.0, 0.0] and vel.tolist() == [0.5, 0.0, 0.0]


@pytest.mark.parametrize("edit,key", [
    (('sysid = 2', 'sysid = 300'), "vehicles[1].sysid"),
    (('role = "follower"', 'role = "wingman"'), "vehicles[1].role"),
    (('offset_m = [1.0, 0.0, 0.0]', 'offset_m = [1.0, 0.0]'), "vehicles[1].offset_m"),
    (('offset_m = [1.0, 0.0, 0.0]', ''), "vehicles[1].offset_m"),
    (('duration_s = 5.0', 'duration_s = -1.0'), "duration_s"),
    (('duration_s = 5.0', 'durration_s = 5.0'), "durration_s"),
    (('sysid = 2', 'sysid = 1'), "vehicles"),
    (('role = "follower"', 'role = "leader"'), "vehicles[1].offset_m"),
    (('t = 2.0', 't = 0.0'), "trajectory.waypoints"),
    (('sysid = 2', 'sysid = 2\nwind = { speed_mps = -3.0 }'), "vehicles[1].wind"),
    (('sysid = 2', 'sysid = 2\nparams = { mass_kg = "heavy" }'), "vehicles[1].params.mass_kg"),
    (('sysid = 2', 'sysid = 2\nparams = { mass_kg = 0.0 }'), "vehicles[1].params"),
    (('sysid = 2', 'sysid = 2\ngains = { pos_k = [1.0, 1.0] }'), "vehicles[1].gains.pos_k"),
    (('sysid = 2', 'sysid = 2\ninitial = { pos_enu_m = [0.0, 0.0, -1.0] }'), "vehicles[1].initial"),
    (('sysid = 2', 'sysid = 2\naddress = "localhost"'), "vehicles[1].address"),
    (('duration_s = 5.0', 'duration_s = 5.0\nframe = "body"'), "frame"),
    (('duration_s = 5.0', 'duration_s = 5.0\n[rates]\nphysics_hz = 1000\ncontrol_hz = 300'), "rates.control_hz"),
])
def test_bad_scenarios_name_the_key(edit, key):
    old, new = edit
    assert old in BASE
    with pytest.raises(ScenarioError) as info:
        parse_scenario(BASE.replace(old, new, 1))
    msg = str(info.value)
    # One line: the key path first, then the problem.
    assert msg.startswith(f"{key}: ") and msg[len(key) + 2:].strip() and "\n" not in msg, msg


def test_files_missing_broken_or_not_toml(tmp_path):
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(str(tmp_path / "nope.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("vehicles = [[[")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(str(bad))
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScenarioError, match=r"bin\.toml"):
        load_scenario(str(binary))
