"""Plant process configuration: TOML schema, command line, validation messages naming the key."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from sitl_plant.cli import _parser, build_config
from sitl_plant.config import CALM, ConfigError, PlantConfig, VehicleConfig, config_from_dict, parse_vehicle_spec
from sitl_plant.physics.params import PAPER_VARIATION, VehicleParams


def cli(*args: str) -> PlantConfig:
    return build_config(_parser().parse_args(list(args)))


def test_listen_alone_is_one_nominal_vehicle_at_rest_real_time() -> None:
    cfg = cli("--listen", "127.0.0.1:14570")
    assert not cfg.lockstep and len(cfg.vehicles) == 1
    v = cfg.vehicles[0]
    assert (v.sysid, v.host, v.port, v.out) == (1, "127.0.0.1", 14570, None)
    assert v.params == VehicleParams() and v.wind == CALM and v.initial.pos_enu_m == (0.0, 0.0, 0.0)
    assert cfg.control_period_s == 0.002 and cfg.telemetry_period_s == 0.002 and cfg.steps_per_control == 2
    assert cli().vehicles[0].port == 14560  # nothing at all: the default port


def test_command_line_vehicles_and_options() -> None:
    cfg = cli("--listen", "127.0.0.1:0", "--sysid", "5", "--out", "127.0.0.1:14550", "--lockstep", "--seed", "9",
              "--init", "1,2,0,0.5", "--mass-factor", "1.05", "--wind-speed", "10", "--wind-dir", "5.5",
              "--vehicle", "sysid=2,port=14561,x=0.5,y=0.5,wind_speed=5,mass_kg=1.4,command_timeout_s=2",
              "--telemetry-rate", "100")
    assert cfg.lockstep and cfg.seed == 9 and cfg.controls_per_telemetry == 5
    a, b = cfg.vehicles
    assert (a.sysid, a.port, a.out) == (5, 0, ("127.0.0.1", 14550))
    assert a.initial.pos_enu_m == (1.0, 2.0, 0.0) and a.initial.yaw_rad == 0.5
    assert a.params.mass_kg == pytest.approx(1.3 * PAPER_VARIATION)
    assert (a.wind.speed_mps, a.wind.direction_rad, a.wind.noise_mps) == (10.0, 5.5, 0.025)
    assert (b.sysid, b.port, b.params.mass_kg, b.command_timeout_s) == (2, 14561, 1.4, 2.0)
    assert b.initial.pos_enu_m == (0.5, 0.5, 0.0) and b.wind.speed_mps == 5.0


def test_toml_schema(tmp_path: Path) -> None:
    f = tmp_path / "fleet.toml"
    f.write_text("""
lockstep = true
control_period_s = 0.004
seed = 3
[[vehicle]]
sysid = 1
port = 14560
inertia_factor = 1.05
[vehicle.params]
arm_m = 0.25
aero_centre_flu_m = [0.0, 0.0, -0.03]
[vehicle.initial]
pos_enu_m = [0.0, 0.0, 0.0]
yaw_rad = 0.1
[vehicle.wind]
speed_mps = 10.0
direction_rad = 5.497787
[[vehicle]]
sysid = 2
port = 14561
out = "127.0.0.1:14600"
""")
    cfg = cli("--config", str(f), "--vehicle", "sysid=3,port=14562")
    assert cfg.lockstep and cfg.control_period_s == 0.004 and cfg.seed == 3
    assert [v.sysid for v in cfg.vehicles] == [1, 2, 3]
    v1 = cfg.vehicles[0]
    assert v1.params.arm_m == 0.25 and v1.params.aero_centre_flu_m == (0.0, 0.0, -0.03)
    assert v1.params.ixx_kgm2 == pytest.approx(0.081 * 1.05) and v1.params.mass_kg == 1.3
    assert v1.initial.yaw_rad == 0.1 and v1.wind.speed_mps == 10.0
    assert cfg.vehicles[1].out == ("127.0.0.1", 14600) and cfg.vehicles[1].wind == CALM


@pytest.mark.parametrize(("d", "key"), [
    ({"lockstep": "yes"}, "lockstep"),
    ({"speed": 1}, "speed: unknown key"),
    ({"control_period_s": 0.0025}, "control_period_s"),
    ({"telemetry_period_s": 0.003}, "telemetry_period_s"),
    ({"vehicle": [{"sysid": 0}]}, "vehicle[0].sysid"),
    ({"vehicle": [{"sysid": 1, "port": 70000}]}, "vehicle[0].port"),
    ({"vehicle": [{"port": 1}, {"port": 2}]}, "vehicle[1].sysid: 1 already used by vehicle[0]"),
    ({"vehicle": [{"sysid": 1, "port": 5}, {"sysid": 2, "port": 5}]}, "vehicle[1].port"),
    ({"vehicle": [{"params": {"mass_kg": -1.0}}]}, "vehicle[0].params: mass_kg must be > 0"),
    ({"vehicle": [{"params": {"mass": 1.0}}]}, "vehicle[0].params.mass: unknown key"),
    ({"vehicle": [{"params": {"mass_kg": math.nan}}]}, "vehicle[0].params.mass_kg"),
    ({"vehicle": [{"initial": {"pos_enu_m": [0, 0]}}]}, "vehicle[0].initial.pos_enu_m"),
    ({"vehicle": [{"initial": {"pos_enu_m": [0, 0, -1]}}]}, "vehicle[0].initial"),
    ({"vehicle": [{"wind": {"speed_mps": -3}}]}, "vehicle[0].wind"),
    ({"vehicle": [{"out": "nowhere"}]}, "vehicle[0].out"),
    ({"vehicle": [{"command_timeout_s": 0}]}, "vehicle[0].command_timeout_s"),
])
def test_errors_name_the_key(d: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=None) as exc:
        config_from_dict(d)
    assert key in str(exc.value) and "\n" not in str(exc.value)


def test_command_line_errors_name_the_option() -> None:
    for args, key in ((["--listen", "localhost"], "--listen"), (["--vehicle", "sysid=2"], "--vehicle #1.port"),
                      (["--vehicle", "sysid=2,port=1,colour=red"], "--vehicle #1.colour"),
                      (["--vehicle", "sysid=2,port=x"], "--vehicle #1.port"),
                      (["--sysid", "3", "--vehicle", "sysid=2,port=1"], "--sysid"),
                      (["--init", "1,2"], "--init"), (["--telemetry-rate", "0"], "--telemetry-rate")):
        with pytest.raises(ConfigError) as exc:
            cli(*args)
        assert key in str(exc.value), (args, exc.value)


def test_vehicle_spec() -> None:
    t = parse_vehicle_spec("sysid=2,port=14561,host=0.0.0.0,out=127.0.0.1:1,z=2,yaw=-1.5,wind_dir=0.5", "--vehicle")
    assert t == {"sysid": 2, "port": 14561, "host": "0.0.0.0", "out": "127.0.0.1:1",
                 "initial": {"pos_enu_m": [0.0, 0.0, 2], "yaw_rad": -1.5}, "wind": {"direction_rad": 0.5}}
    assert VehicleConfig().command_timeout_s == 0.5
