"""Scenarios: a TOML file (or a built-in name) -> validated, typed `Scenario`.

Every error names the key and the problem (`ScenarioError`), e.g.
``vehicles[1].wind.speed_mps: must be >= 0, got -3``. Unknown keys are errors too, so a typo never
silently falls back to a default. The schema is documented in the README and in `builtin/paper.toml`.
"""

from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import fields
from importlib import resources
from pathlib import Path
from typing import Any

from gcs_formation.control.gains import Gains
from gcs_formation.control.registry import (
    DEFAULT_CONTROLLER,
    EsoGains,
    PidGains,
    UnknownControllerError,
    get_controller,
)
from gcs_formation.control.setpoints import WRENCH
from gcs_formation.scenario.model import BUILTIN, CHECK, Scenario, ScenarioError, VehicleSpec, check_command
from gcs_formation.scenario.shapes import SHAPES
from gcs_formation.scenario.trajectory import WaypointTrajectory
from sitl_plant.physics.params import InitialState, VehicleParams
from sitl_plant.physics.sensors import SensorParams
from sitl_plant.physics.wind import WindParams


def _wind(table: Any, path: str) -> WindParams:
    table = dict(CHECK.table(table, path))
    if "direction_deg" in table:
        if "direction_rad" in table:
            raise CHECK.fail(f"{path}.direction_deg", "give direction_rad or direction_deg, not both")
        table["direction_rad"] = math.radians(CHECK.number(table.pop("direction_deg"), f"{path}.direction_deg"))
    return CHECK.fields(WindParams, WindParams(), table, path)


_SENSOR_KEYS = tuple(f.name for f in fields(SensorParams))


def _sensors(table: Any, path: str) -> SensorParams:
    """A `sensors` table: any field of `SensorParams`, each a number >= 0 (drop_prob also <= 1)."""
    table = CHECK.keys(table, path, optional=_SENSOR_KEYS)
    return SensorParams(**{k: CHECK.number(x, f"{path}.{k}", lo=0.0, hi=1.0 if k == "drop_prob" else None)
                           for k, x in table.items()})


def parse_waypoints(items: Any, key: str, path: str, blend_s: float = 0.0) -> WaypointTrajectory:
    if not isinstance(items, list) or not items:
        raise CHECK.fail(path, "must be a non-empty list of {t = ..., " + key + " = [x, y, z]} tables")
    times, points = [], []
    for i, item in enumerate(items):
        p = f"{path}[{i}]"
        item = CHECK.table(item, p)
        CHECK.keys(item, p, optional={"t", key})
        if "t" not in item or key not in item:
            raise CHECK.fail(p, f"needs both t and {key}")
        times.append(CHECK.number(item["t"], f"{p}.t", lo=0.0))
        points.append(CHECK.vector(item[key], 3, f"{p}.{key}"))
    try:
        return WaypointTrajectory(times, points, blend_s)
    except ValueError as exc:
        raise CHECK.fail(path, str(exc)) from None


_VEHICLE_KEYS = {"sysid", "role", "initial", "params", "nominal", "mass_variation", "inertia_variation", "wind",
                 "gains", "offset_m", "offsets", "address", "sensors"}

_TOP_KEYS = {"name", "duration_s", "seed", "frame", "metrics_from_s", "rates", "trajectory", "defaults",
             "gains", "vehicles", "feedforward", "assembly_s", "controller", "pid", "eso",
             "command"}


def _vehicle(v: Any, i: int, defaults: dict, gains_default: Gains) -> VehicleSpec:
    path = f"vehicles[{i}]"
    v = CHECK.table(v, path)
    CHECK.keys(v, path, optional=_VEHICLE_KEYS)
    merged = {**defaults, **v}
    for key in ("params", "nominal", "wind", "sensors"):  # tables merge key by key, the vehicle's keys winning
        if isinstance(defaults.get(key), dict) and isinstance(v.get(key), dict):
            merged[key] = {**defaults[key], **v[key]}
    sysid = v.get("sysid")
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 254:
        raise CHECK.fail(f"{path}.sysid", f"must be an integer from 1 to 254, got {sysid!r}")
    role = v.get("role")
    if role not in ("leader", "follower"):
        raise CHECK.fail(f"{path}.role", f"must be 'leader' or 'follower', got {role!r}")
    init_t = CHECK.table(v.get("initial", {}), f"{path}.initial")
    CHECK.keys(init_t, f"{path}.initial", optional={"pos_enu_m", "yaw_rad", "vel_enu_mps"})
    try:
        initial = InitialState(
            pos_enu_m=CHECK.vector(init_t.get("pos_enu_m", [0, 0, 0]), 3, f"{path}.initial.pos_enu_m"),
            yaw_rad=CHECK.number(init_t.get("yaw_rad", 0.0), f"{path}.initial.yaw_rad"),
            vel_enu_mps=CHECK.vector(init_t.get("vel_enu_mps", [0, 0, 0]), 3, f"{path}.initial.vel_enu_mps"))
    except ValueError as exc:
        raise CHECK.fail(f"{path}.initial", str(exc)) from None
    nominal = CHECK.fields(VehicleParams, VehicleParams(), merged.get("nominal", {}), f"{path}.nominal")
    mv = CHECK.number(merged.get("mass_variation", 1.0), f"{path}.mass_variation", lo=0.0, strict_lo=True)
    iv = CHECK.number(merged.get("inertia_variation", 1.0), f"{path}.inertia_variation", lo=0.0, strict_lo=True)
    true = CHECK.fields(VehicleParams, nominal.varied(mv, iv), merged.get("params", {}), f"{path}.params")
    wind = _wind(merged.get("wind", {}), f"{path}.wind")
    sensors = _sensors(merged.get("sensors", {}), f"{path}.sensors")
    gains = CHECK.fields(Gains, gains_default, v.get("gains", {}), f"{path}.gains")
    offsets = None
    if role == "follower":
        if "offset_m" in v and "offsets" in v:
            raise CHECK.fail(f"{path}.offsets", "give offset_m (constant) or offsets (timed), not both")
        if "offsets" in v:
            offsets = parse_waypoints(v["offsets"], "L", f"{path}.offsets")
        elif "offset_m" in v:
            offsets = WaypointTrajectory.constant(CHECK.vector(v["offset_m"], 3, f"{path}.offset_m"))
        else:
            raise CHECK.fail(f"{path}.offset_m", "a follower needs its desired distance to the leader")
    elif "offset_m" in v or "offsets" in v:
        raise CHECK.fail(f"{path}.offset_m", "the leader has no formation offset")
    address = v.get("address")
    if address is not None:
        CHECK.address(address, f"{path}.address")
    return VehicleSpec(sysid=sysid, role=role, initial=initial, true_params=true, nominal_params=nominal,
                       wind=wind, gains=gains, offsets=offsets, address=address, sensors=sensors)


def parse_scenario(text: str, name: str = "scenario") -> Scenario:
    """Parse and validate TOML text."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"not valid TOML: {exc}") from None
    CHECK.keys(doc, "", optional=_TOP_KEYS)
    rates = CHECK.table(doc.get("rates", {}), "rates")
    CHECK.keys(rates, "rates", optional={"physics_hz", "control_hz"})
    physics_hz = CHECK.number(rates.get("physics_hz", 1000), "rates.physics_hz", lo=10, hi=100_000)
    control_hz = CHECK.number(rates.get("control_hz", 500), "rates.control_hz", lo=1, hi=physics_hz)
    ratio = physics_hz / control_hz
    if abs(ratio - round(ratio)) > 1e-9:
        raise CHECK.fail("rates.control_hz", f"physics_hz / control_hz must be a whole number, got {ratio:g}")
    traj_t = CHECK.table(doc.get("trajectory"), "trajectory") if "trajectory" in doc else None
    if traj_t is None:
        raise CHECK.fail("trajectory", "missing: the leader needs a reference (trajectory.waypoints)")
    CHECK.keys(traj_t, "trajectory", optional={"waypoints", "yaw_rad", "blend_s"})
    blend = CHECK.number(traj_t.get("blend_s", 0.0), "trajectory.blend_s", lo=0.0, hi=10.0)
    trajectory = parse_waypoints(traj_t.get("waypoints"), "p", "trajectory.waypoints", blend)
    gains = CHECK.fields(Gains, Gains(), doc.get("gains", {}), "gains")
    defaults = CHECK.table(doc.get("defaults", {}), "defaults")
    CHECK.keys(defaults, "defaults",
               optional={"params", "nominal", "mass_variation", "inertia_variation", "wind", "sensors"})
    vs = doc.get("vehicles")
    if not isinstance(vs, list) or not vs:
        raise CHECK.fail("vehicles", "needs at least one [[vehicles]] table")
    vehicles = tuple(_vehicle(v, i, defaults, gains) for i, v in enumerate(vs))
    if sum(v.role == "leader" for v in vehicles) != 1:
        raise CHECK.fail("vehicles", "needs exactly one vehicle with role = 'leader'")
    ids = [v.sysid for v in vehicles]
    dup = next((s for s in ids if ids.count(s) > 1), None)
    if dup is not None:
        raise CHECK.fail("vehicles", f"system id {dup} is used twice")
    frame = doc.get("frame", "full")
    if frame not in ("full", "yaw"):
        raise CHECK.fail("frame", f"must be 'full' or 'yaw', got {frame!r}")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**24:
        raise CHECK.fail("seed", f"must be an integer from 0 to 2^24 - 1, got {seed!r}")
    controller = doc.get("controller", DEFAULT_CONTROLLER)
    try:
        get_controller(controller)
    except UnknownControllerError as exc:
        raise CHECK.fail("controller", str(exc)) from None
    scen_name = doc.get("name", name)
    if not isinstance(scen_name, str):
        raise CHECK.fail("name", f"must be a string, got {scen_name!r}")
    return Scenario(
        name=scen_name, vehicles=vehicles, trajectory=trajectory,
        yaw_ref_rad=CHECK.number(traj_t.get("yaw_rad", 0.0), "trajectory.yaw_rad"), frame=frame,
        duration_s=CHECK.number(doc.get("duration_s", 20.0), "duration_s", lo=0.0, strict_lo=True, hi=86400),
        seed=seed, physics_dt_s=1.0 / physics_hz, control_period_s=1.0 / control_hz,
        metrics_from_s=CHECK.number(doc.get("metrics_from_s", 3.0), "metrics_from_s", lo=0.0),
        feedforward=CHECK.flag(doc.get("feedforward", False), "feedforward"),
        assembly_s=CHECK.number(doc.get("assembly_s", 0.0), "assembly_s", lo=0.0, hi=600.0), source=text,
        controller=controller, pid=CHECK.fields(PidGains, PidGains(), doc.get("pid", {}), "pid"),
        eso=CHECK.fields(EsoGains, EsoGains(), doc.get("eso", {}), "eso"),
        command=check_command(doc.get("command", WRENCH), controller))


def add_formation_arguments(p: argparse.ArgumentParser) -> None:
    """`--followers N --shape S --spacing M`: a generated formation (`Scenario.with_followers`) for
    any scenario; `run` passes them on to every child that loads the scenario."""
    p.add_argument("--followers", type=int, metavar="N", help="replace the followers by N generated ones")
    p.add_argument("--shape", choices=SHAPES, default="grid", help="shape of the generated formation (grid)")
    p.add_argument("--spacing", type=float, default=1.0, metavar="M", help="generated formation: spacing (m)")


def formation_arguments(args: argparse.Namespace) -> list[str]:
    """The command-line options that give the same generated formation to a child process."""
    if getattr(args, "followers", None) is None:
        return []
    return ["--followers", str(args.followers), "--shape", args.shape, "--spacing", repr(args.spacing)]


def load_with_formation(args: argparse.Namespace) -> Scenario:
    """`args.scenario`, with the generated formation of `add_formation_arguments` applied."""
    scenario = load_scenario(args.scenario)
    if getattr(args, "followers", None) is not None:
        scenario = scenario.with_followers(args.followers, args.shape, args.spacing)
    return scenario


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name (`paper`, ...) or a TOML file by path."""
    if name_or_path in BUILTIN:
        text = resources.files("gcs_formation.scenario").joinpath(f"builtin/{name_or_path}.toml").read_text()
        return parse_scenario(text, name_or_path)
    path = Path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{name_or_path}: no such scenario file (built-in: {', '.join(BUILTIN)})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{name_or_path}: cannot read: {exc}") from None
    try:
        return parse_scenario(text, path.stem)
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None
