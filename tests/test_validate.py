"""One validator set (`sitl_plant.common.validate.Checks`) serves the scenario files, the plant's
configuration and the bus payloads: each check returns the value typed or raises the domain's own
error, its message starting with the path of the key at fault."""

from __future__ import annotations

import math

import pytest

from gcs_formation.scenario.model import CHECK as SCENARIO
from gcs_formation.scenario.model import ScenarioError
from gcs_formation.scenario.parse import parse_scenario
from sitl_plant.bus.envelope import CHECK as PAYLOAD
from sitl_plant.bus.envelope import PayloadError
from sitl_plant.common.validate import Checks, join
from sitl_plant.config import CHECK as CONFIG
from sitl_plant.config import ConfigError, config_from_dict, parse_address
from sitl_plant.physics.wind import WindParams

C = Checks(ValueError)


def fails(call, path: str, problem: str, error: type[Exception] = ValueError) -> None:
    with pytest.raises(error) as info:
        call()
    assert str(info.value).startswith(f"{path}: "), str(info.value)
    assert problem in str(info.value), str(info.value)


def test_each_check_names_the_path():
    assert join("", "a") == "a" and join("a.b", "c") == "a.b.c"
    assert C.number(3, "x") == 3.0 and isinstance(C.number(3, "x"), float)
    fails(lambda: C.number(True, "v.x"), "v.x", "must be a finite number")
    fails(lambda: C.number(math.nan, "v.x"), "v.x", "must be a finite number")
    fails(lambda: C.number(0.0, "v.x", lo=0.0, strict_lo=True), "v.x", "must be > 0")
    fails(lambda: C.number(-1, "v.x", lo=0.0), "v.x", "must be >= 0")
    fails(lambda: C.number(11, "v.x", hi=10), "v.x", "must be <= 10")
    assert C.integer(7, "n", 1, 9) == 7
    fails(lambda: C.integer(1.0, "n", 1, 9), "n", "must be an integer from 1 to 9")
    fails(lambda: C.flag(1, "f"), "f", "must be true or false")
    fails(lambda: C.string("x" * 9, "s", max_len=8), "s", "at most 8 characters")
    assert C.vector([1, 2, 3], 3, "p") == (1.0, 2.0, 3.0)
    fails(lambda: C.vector([1, 2], 3, "p"), "p", "must be a list of 3 numbers")
    fails(lambda: C.vector([1, "a", 3], 3, "p"), "p[1]", "must be a finite number")
    fails(lambda: C.table([], "t"), "t", "must be a table")
    assert C.keys({"a": 1}, "t", required={"a"}, optional={"b"}) == {"a": 1}
    fails(lambda: C.keys({}, "t", required={"a"}), "t.a", "missing")
    fails(lambda: C.keys({"a": 1, "zz": 2}, "t", optional={"a"}), "t.zz", "unknown key (known: a)")
    fails(lambda: C.keys({"zz": 2}, "", optional={"a"}), "zz", "unknown key")


def test_one_address_parser():
    assert C.address("127.0.0.1:14550", "a") == ("127.0.0.1", 14550)
    assert C.address("[::1]:5", "a") == ("::1", 5)
    fails(lambda: C.address("localhost", "a"), "a", "must be HOST:PORT")
    fails(lambda: C.address("h:0", "a"), "a", "port in 1..65535")
    assert C.address("h:0", "a", any_port=True) == ("h", 0)
    fails(lambda: C.address("h:70000", "a", any_port=True), "a", "port in 0..65535")
    assert parse_address("127.0.0.1:0", "--listen") == ("127.0.0.1", 0)  # the plant: any free port
    fails(lambda: parse_address("nope", "--listen"), "--listen", "HOST:PORT", ConfigError)


def test_fields_apply_a_table_to_a_dataclass():
    w = C.fields(WindParams, WindParams(), {"speed_mps": 3, "constant_direction": True}, "wind")
    assert w.speed_mps == 3.0 and w.constant_direction is True and w.noise_mps == WindParams().noise_mps
    fails(lambda: C.fields(WindParams, WindParams(), {"speed": 3}, "wind"), "wind.speed", "unknown key")
    fails(lambda: C.fields(WindParams, WindParams(), {"constant_direction": 1}, "wind"), "wind.constant_direction",
          "true or false")
    fails(lambda: C.fields(WindParams, WindParams(), {"speed_mps": -1.0}, "wind"), "wind", "must be >= 0")


def test_the_three_domains_share_it_with_their_own_errors():
    assert SCENARIO.error is ScenarioError and CONFIG.error is ConfigError and PAYLOAD.error is PayloadError
    fails(lambda: config_from_dict({"vehicle": [{"wind": {"speed_mps": "fast"}}]}), "vehicle[0].wind.speed_mps",
          "must be a finite number", ConfigError)
    fails(lambda: config_from_dict({"vehicle": [{"initial": {"pos_enu_m": [0, 0]}}]}), "vehicle[0].initial.pos_enu_m",
          "must be a list of 3 numbers", ConfigError)
    fails(lambda: parse_scenario("duration_s = 1.0\n[rates]\nphysics_hz = true\n"), "rates.physics_hz",
          "must be a finite number", ScenarioError)


def test_the_edges_of_each_check():
    fails(lambda: C.keys({}, "t", required={"b", "a"}), "t.a", "missing")  # the first missing, sorted
    fails(lambda: C.keys({"z": 1, "y": 2}, "t"), "t.y", "unknown key")  # the first unknown, sorted
    assert C.integer(1, "n", 1, 9) == 1 and C.integer(9, "n", 1, 9) == 9  # both ends included
    fails(lambda: C.integer(0, "n", 1, 9), "n", "from 1 to 9")
    fails(lambda: C.integer(10, "n", 1, 9), "n", "from 1 to 9")
    fails(lambda: C.integer(5.0, "n", 1, 9), "n", "an integer")
    assert C.string("x" * 256, "s") == "x" * 256  # the default limit, included
    fails(lambda: C.string("x" * 257, "s"), "s", "at most 256 characters")
    assert C.string("abcd", "s", max_len=4) == "abcd" and C.string("ab", "s", max_len=4) == "ab"
    fails(lambda: C.string(1234, "s"), "s", "must be a string")
    fails(lambda: C.address(14550, "a"), "a", "must be HOST:PORT")  # not a string: the check's own error
    fails(lambda: C.address(":14550", "a"), "a", "must be HOST:PORT with a port")  # no host
