"""Scenario validation at every level of the file (gcs_formation/scenario.py): unknown keys and
out-of-range values in the top level, rates, trajectory, defaults, vehicles, their initial state,
parameters, wind and gains, each named in the error. Parsing only: fast, no flight."""

from __future__ import annotations

import copy
import json
import math

import pytest

from gcs_formation.scenario.model import ScenarioError
from gcs_formation.scenario.parse import parse_scenario


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return repr(v)


def _toml(doc: dict) -> str:
    lines = [f"{k} = {_value(v)}" for k, v in doc.items() if not isinstance(v, dict) and k != "vehicles"]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {_value(vv)}" for kk, vv in v.items()]
    for veh in doc.get("vehicles", []):
        lines.append("[[vehicles]]")
        lines += [f"{kk} = {_value(vv)}" for kk, vv in veh.items()]
    return "\n".join(lines) + "\n"


BASE = {
    "name": "t", "duration_s": 5.0, "seed": 3, "frame": "full", "metrics_from_s": 1.0,
    "rates": {"physics_hz": 1000, "control_hz": 500},
    "trajectory": {"yaw_rad": 0.0, "waypoints": [{"t": 0.0, "p": [0.0, 0.0, 0.0]}, {"t": 2.0, "p": [1.0, 0.0, 1.0]}]},
    "defaults": {"mass_variation": 1.05, "inertia_variation": 1.05, "wind": {"omega_radps": 0.1},
                 "params": {"arm_m": 0.23}, "nominal": {"arm_m": 0.23}},
    "gains": {"pos_k": [1.3, 1.3, 1.3]},
    "vehicles": [
        {"sysid": 1, "role": "leader", "initial": {"pos_enu_m": [0.0, 0.0, 0.0], "yaw_rad": 0.0},
         "wind": {"speed_mps": 3.0}, "address": "127.0.0.1:14561"},
        {"sysid": 2, "role": "follower", "offset_m": [1.0, 0.5, 0.2],
         "initial": {"pos_enu_m": [0.5, 0.5, 0.0], "vel_enu_mps": [0.0, 0.0, 0.0]},
         "params": {"mass_kg": 1.4}, "nominal": {"mass_kg": 1.3}, "gains": {"rate_k": [30.0, 30.0, 10.0]}},
    ],
}


def _parse(change=None):
    doc = copy.deepcopy(BASE)
    if change is not None:
        change(doc)
    return parse_scenario(_toml(doc), "t")


def _fails(change, key: str, what: str = "") -> str:
    with pytest.raises(ScenarioError) as ei:
        _parse(change)
    msg = str(ei.value)
    assert msg.startswith(f"{key}: "), msg
    assert what in msg, msg
    return msg


def test_the_base_document_parses_to_what_it_says():
    s = _parse()
    assert s.name == "t" and s.duration_s == 5.0 and s.seed == 3 and s.metrics_from_s == 1.0
    assert s.physics_dt_s == 0.001 and s.control_period_s == 0.002
    lead, fol = s.vehicles
    assert lead.wind.speed_mps == 3.0 and lead.wind.omega_radps == 0.1 and lead.address == "127.0.0.1:14561"
    assert fol.true_params.mass_kg == 1.4 and fol.nominal_params.mass_kg == 1.3
    assert lead.true_params.mass_kg == pytest.approx(1.3 * 1.05) and lead.true_params.ixx_kgm2 == pytest.approx(
        0.081 * 1.05)
    assert fol.initial.pos_enu_m == (0.5, 0.5, 0.0)
    assert fol.offsets is not None and lead.offsets is None


def _set(path: list, value):
    def change(doc):
        d = doc
        for p in path[:-1]:
            d = d[p]
        d[path[-1]] = value
    return change


UNKNOWN = [
    (["bogus"], "bogus"),
    (["rates", "bogus"], "rates.bogus"),
    (["trajectory", "bogus"], "trajectory.bogus"),
    (["trajectory", "waypoints", 1, "q"], "trajectory.waypoints[1].q"),
    (["defaults", "bogus"], "defaults.bogus"),
    (["defaults", "wind", "bogus"], "vehicles[0].wind.bogus"),  # merged into every vehicle
    (["defaults", "params", "bogus"], "vehicles[0].params.bogus"),
    (["gains", "bogus"], "gains.bogus"),
    (["vehicles", 0, "bogus"], "vehicles[0].bogus"),
    (["vehicles", 1, "bogus"], "vehicles[1].bogus"),
    (["vehicles", 0, "initial", "bogus"], "vehicles[0].initial.bogus"),
    (["vehicles", 1, "initial", "yaw_deg"], "vehicles[1].initial.yaw_deg"),
    (["vehicles", 1, "params", "bogus"], "vehicles[1].params.bogus"),
    (["vehicles", 1, "nominal", "bogus"], "vehicles[1].nominal.bogus"),
    (["vehicles", 0, "wind", "bogus"], "vehicles[0].wind.bogus"),
    (["vehicles", 1, "gains", "bogus"], "vehicles[1].gains.bogus"),
]


@pytest.mark.parametrize("path,key", UNKNOWN, ids=[k for _, k in UNKNOWN])
def test_unknown_keys_are_named_at_every_level(path, key):
    _fails(_set(path, 1.0), key, "unknown key (known: ")


def test_unknown_key_lists_the_allowed_ones():
    msg = _fails(_set(["vehicles", 0, "initial", "bogus"], 1.0), "vehicles[0].initial.bogus")
    assert msg.endswith("(known: pos_enu_m, vel_enu_mps, yaw_rad)")
    msg = _fails(_set(["defaults", "bogus"], 1.0), "defaults.bogus")
    assert msg.endswith("(known: inertia_variation, mass_variation, nominal, params, sensors, wind)")


RANGE = [
    (["duration_s"], 0.0, "duration_s", "must be > 0"),
    (["duration_s"], 86401.0, "duration_s", "must be <= 86400"),
    (["metrics_from_s"], -0.5, "metrics_from_s", "must be >= 0"),
    (["seed"], -1, "seed", "must be an integer from 0"),
    (["seed"], 2**24, "seed", "must be an integer from 0"),
    (["seed"], True, "seed", "must be an integer"),
    (["frame"], "body", "frame", "must be 'full' or 'yaw'"),
    (["name"], 3, "name", "must be a string"),
    (["feedforward"], 1, "feedforward", "must be true or false"),
    (["assembly_s"], 601.0, "assembly_s", "must be <= 600"),
    (["assembly_s"], -1.0, "assembly_s", "must be >= 0"),
    (["rates", "physics_hz"], 5, "rates.physics_hz", "must be >= 10"),
    (["rates", "physics_hz"], 200_000, "rates.physics_hz", "must be <= 100000"),
    (["rates", "control_hz"], 0.5, "rates.control_hz", "must be >= 1"),
    (["rates", "control_hz"], 2000, "rates.control_hz", "must be <= 1000"),
    (["rates", "control_hz"], 300, "rates.control_hz", "whole number"),
    (["trajectory", "blend_s"], 11.0, "trajectory.blend_s", "must be <= 10"),
    (["trajectory", "blend_s"], -0.1, "trajectory.blend_s", "must be >= 0"),
    (["trajectory", "yaw_rad"], "x", "trajectory.yaw_rad", "must be a finite number"),
    (["trajectory", "waypoints", 0, "t"], -1.0, "trajectory.waypoints[0].t", "must be >= 0"),
    (["trajectory", "waypoints", 1, "p"], [1.0, 2.0], "trajectory.waypoints[1].p", "must be a list of 3"),
    (["trajectory", "waypoints"], [], "trajectory.waypoints", "non-empty list"),
    (["defaults", "mass_variation"], 0.0, "vehicles[0].mass_variation", "must be > 0"),
    (["defaults", "inertia_variation"], -1.0, "vehicles[0].inertia_variation", "must be > 0"),
    (["defaults", "wind"], 3.0, "vehicles[1].wind", "must be a table"),  # vehicle 0 has its own
    (["vehicles", 0, "sysid"], 0, "vehicles[0].sysid", "from 1 to 254"),
    (["vehicles", 0, "sysid"], 255, "vehicles[0].sysid", "from 1 to 254"),
    (["vehicles", 0, "sysid"], True, "vehicles[0].sysid", "from 1 to 254"),
    (["vehicles", 1, "role"], "wingman", "vehicles[1].role", "'leader' or 'follower'"),
    (["vehicles", 0, "initial", "pos_enu_m"], [0.0, 0.0, -1.0], "vehicles[0].initial", "altitude must be >= 0"),
    # (a problem inside `initial` is named twice: the table, then the key)
    (["vehicles", 0, "initial", "pos_enu_m"], [0.0, 0.0], "vehicles[0].initial",
     "vehicles[0].initial.pos_enu_m: must be a list of 3"),
    (["vehicles", 1, "initial", "yaw_rad"], "north", "vehicles[1].initial",
     "vehicles[1].initial.yaw_rad: must be a finite"),
    (["vehicles", 1, "initial", "vel_enu_mps"], [0.0, 1.0], "vehicles[1].initial",
     "vehicles[1].initial.vel_enu_mps: must be a list"),
    (["vehicles", 0, "initial"], 1.0, "vehicles[0].initial", "must be a table"),
    (["vehicles", 1, "params", "mass_kg"], -1.0, "vehicles[1].params", "mass_kg must be > 0"),
    (["vehicles", 1, "params", "mass_kg"], "heavy", "vehicles[1].params.mass_kg", "finite number"),
    (["vehicles", 1, "params", "aero_centre_flu_m"], [0.0], "vehicles[1].params.aero_centre_flu_m",
     "list of 3"),
    (["vehicles", 1, "nominal", "arm_m"], 0.0, "vehicles[1].nominal", "arm_m must be > 0"),
    (["vehicles", 0, "wind", "speed_mps"], -3.0, "vehicles[0].wind", ">= 0"),
    (["vehicles", 0, "wind", "direction_deg"], "NE", "vehicles[0].wind.direction_deg", "finite number"),
    (["vehicles", 1, "gains", "rate_k"], [30.0, -1.0, 10.0], "vehicles[1].gains", "rate_k"),
    (["vehicles", 1, "gains", "rate_k"], [30.0, 10.0], "vehicles[1].gains.rate_k", "list of 3"),
    (["vehicles", 0, "address"], "localhost", "vehicles[0].address", "must be HOST:PORT"),
    (["vehicles", 0, "address"], "h:0", "vehicles[0].address", "port in 1..65535"),
    (["vehicles", 0, "address"], "h:65536", "vehicles[0].address", "port in 1..65535"),
    (["vehicles", 0, "address"], "h:x1", "vehicles[0].address", "port in 1..65535"),
    (["vehicles", 0, "offset_m"], [1.0, 0.0, 0.0], "vehicles[0].offset_m", "the leader has no formation offset"),
    (["vehicles", 1, "offset_m"], [1.0, 0.0], "vehicles[1].offset_m", "list of 3"),
    (["gains", "pos_k"], [1.0, float("inf"), 1.0], "gains.pos_k[1]", "finite number"),
    (["controller"], "nope", "controller", ""),
    (["vehicles"], [], "vehicles", "at least one"),
]


@pytest.mark.parametrize("path,value,key,what", RANGE, ids=[f"{k}={v!r}" for _, v, k, _ in RANGE])
def test_out_of_range_values_are_named_at_every_level(path, value, key, what):
    if isinstance(value, list) and any(isinstance(x, float) and math.isinf(x) for x in value):
        text = _toml(_changed(_set(path, [1.0, 0.0, 1.0])))
        text = text.replace("pos_k = [1.0, 0.0, 1.0]", "pos_k = [1.0, inf, 1.0]")
        with pytest.raises(ScenarioError, match=r"^gains\.pos_k\[1\]: must be a finite number"):
            parse_scenario(text)
        return
    _fails(_set(path, value), key, what)


def _changed(change) -> dict:
    doc = copy.deepcopy(BASE)
    change(doc)
    return doc


def test_edge_values_inside_the_ranges_are_accepted():
    s = _parse(_set(["rates", "control_hz"], 1000))
    assert s.control_period_s == 0.001
    assert _parse(_set(["seed"], 2**24 - 1)).seed == 2**24 - 1
    assert _parse(_set(["vehicles", 0, "sysid"], 254)).vehicles[0].sysid == 254
    assert _parse(_set(["vehicles", 0, "address"], "h:65535")).vehicles[0].address == "h:65535"
    assert _parse(_set(["duration_s"], 86400.0)).duration_s == 86400.0
    assert _parse(_set(["metrics_from_s"], 0.0)).metrics_from_s == 0.0
    assert _parse(_set(["trajectory", "blend_s"], 10.0)) is not None
    assert _parse(_set(["assembly_s"], 600.0)).assembly_s == 600.0
    assert _parse(_set(["feedforward"], True)).feedforward is True
    assert _parse(_set(["frame"], "yaw")).frame == "yaw"
    assert _parse(_set(["rates", "physics_hz"], 100_000)).physics_dt_s == pytest.approx(1e-5)


def test_structure_errors():
    _fails(lambda d: d["vehicles"][1].pop("offset_m"), "vehicles[1].offset_m", "needs its desired distance")
    _fails(lambda d: (d["vehicles"][1].update(role="leader"), d["vehicles"][1].pop("offset_m")), "vehicles",
           "exactly one vehicle with role = 'leader'")
    _fails(lambda d: d["vehicles"][1].update(sysid=1), "vehicles", "system id 1 is used twice")
    _fails(lambda d: d.pop("trajectory"), "trajectory", "missing")
    _fails(lambda d: d["vehicles"][0]["wind"].update(direction_rad=1.0, direction_deg=10.0),
           "vehicles[0].wind.direction_deg", "not both")
    _fails(lambda d: d["vehicles"][1].update(offsets=[{"t": 0.0, "L": [1.0, 0.0, 0.0]}]), "vehicles[1].offsets",
           "not both")
    _fails(lambda d: d["trajectory"]["waypoints"][0].pop("p"), "trajectory.waypoints[0]", "needs both t and p")
    _fails(lambda d: d.update(rates=3), "rates", "must be a table")
    with pytest.raises(ScenarioError, match=r"^not valid TOML"):
        parse_scenario("x = = 1")


def test_vehicle_tables_merge_over_the_defaults_key_by_key():
    s = _parse(lambda d: d["vehicles"][0]["wind"].update(omega_radps=0.5))
    assert s.vehicles[0].wind.omega_radps == 0.5 and s.vehicles[1].wind.omega_radps == 0.1
    assert s.vehicles[0].wind.speed_mps == 3.0
    s = _parse(lambda d: d["defaults"]["wind"].update(direction_deg=90.0))
    assert s.vehicles[0].wind.direction_rad == pytest.approx(math.pi / 2)
    s = _parse(lambda d: d["vehicles"][1].update(mass_variation=2.0))
    assert s.vehicles[1].true_params.mass_kg == 1.4  # params override the variation
    assert s.vehicles[0].true_params.mass_kg == pytest.approx(1.3 * 1.05)
    s = _parse(lambda d: d["vehicles"][0].update(mass_variation=2.0, inertia_variation=3.0))
    assert s.vehicles[0].true_params.mass_kg == pytest.approx(2.6)
    assert s.vehicles[0].true_params.izz_kgm2 == pytest.approx(3 * 0.142)
    assert s.vehicles[1].gains.rate_k == (30.0, 30.0, 10.0)
    s = _parse(lambda d: d["gains"].update(rate_k=[5.0, 5.0, 5.0]))
    assert s.vehicles[0].gains.rate_k == (5.0, 5.0, 5.0) and s.vehicles[1].gains.rate_k == (30.0, 30.0, 10.0)


MINIMAL = """
[trajectory]
waypoints = [{ t = 0.0, p = [0.0, 0.0, 0.0] }, { t = 2.0, p = [1.0, 0.0, 1.0] }]
[[vehicles]]
sysid = 1
role = "leader"
"""


def test_defaults_of_every_optional_key():
    from gcs_formation.control.registry import DEFAULT_CONTROLLER
    from sitl_plant.physics.params import VehicleParams
    from sitl_plant.physics.wind import WindParams

    s = parse_scenario(MINIMAL, "given-name")
    assert s.name == "given-name" and s.seed == 0 and s.frame == "full" and s.duration_s == 20.0
    assert s.metrics_from_s == 3.0 and s.feedforward is False and s.assembly_s == 0.0
    assert s.physics_dt_s == 0.001 and s.control_period_s == 0.002 and s.yaw_ref_rad == 0.0
    assert s.controller == DEFAULT_CONTROLLER
    assert s.trajectory.blend_s == 0.0 and list(s.trajectory.times_s) == [0.0, 2.0]
    (v,) = s.vehicles
    assert v.initial.pos_enu_m == (0.0, 0.0, 0.0) and v.initial.vel_enu_mps == (0.0, 0.0, 0.0)
    assert v.initial.yaw_rad == 0.0
    assert v.true_params == VehicleParams() and v.nominal_params == VehicleParams() and v.wind == WindParams()
    assert v.address is None and v.offsets is None
    assert parse_scenario(MINIMAL + "", "x").seed == 0
    assert parse_scenario("seed = 0\n" + MINIMAL).seed == 0  # the lowest seed is allowed


def test_timed_offsets_are_not_blended():
    s = _parse(lambda d: (d["vehicles"][1].pop("offset_m"),
                          d["vehicles"][1].update(offsets=[{"t": 0.0, "L": [1.0, 0.0, 0.0]},
                                                           {"t": 4.0, "L": [2.0, 0.0, 0.0]}]),
                          d["trajectory"].update(blend_s=2.0)))
    assert s.trajectory.blend_s == 2.0 and s.vehicles[1].offsets.blend_s == 0.0


def test_boolean_parameters_take_booleans_only():
    s = _parse(lambda d: d["vehicles"][0]["wind"].update(constant_direction=True))
    assert s.vehicles[0].wind.constant_direction is True
    _fails(lambda d: d["vehicles"][0]["wind"].update(constant_direction=1), "vehicles[0].wind.constant_direction",
           "must be true or false")


def test_vectors_need_exactly_their_length_and_ports_start_at_1():
    _fails(_set(["vehicles", 1, "offset_m"], [1.0, 0.0, 0.0, 0.0]), "vehicles[1].offset_m", "list of 3")
    _fails(_set(["vehicles", 1, "offset_m"], 1.0), "vehicles[1].offset_m", "list of 3")
    assert _parse(_set(["vehicles", 0, "address"], "h:1")).vehicles[0].address == "h:1"


def test_ports_above_65535_are_refused():
    _fails(_set(["vehicles", 0, "address"], "h:70000"), "vehicles[0].address", "port in 1..65535")
