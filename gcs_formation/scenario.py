"""Scenarios: a TOML file (or a built-in name) -> validated, typed `Scenario`.

Every error names the key and the problem (`ScenarioError`), e.g.
``vehicles[1].wind.speed_mps: must be >= 0, got -3``. Unknown keys are errors too, so a typo never
silently falls back to a default. The schema is documented in the README and in `scenarios/paper.toml`.
"""

from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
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
from gcs_formation.shapes import SHAPES, ShapeError, formation_offsets
from gcs_formation.trajectory import WaypointTrajectory
from sitl_plant.params import InitialState, VehicleParams
from sitl_plant.wind import WindParams

BUILTIN = ("paper", "paper-yaw", "paper-tuned", "swarm21")


class ScenarioError(ValueError):
    """A scenario file that cannot be flown, with the key at fault."""


@dataclass(frozen=True)
class VehicleSpec:
    sysid: int
    role: str
    """"leader" or "follower"."""
    initial: InitialState
    true_params: VehicleParams
    nominal_params: VehicleParams
    wind: WindParams
    gains: Gains
    offsets: WaypointTrajectory | None
    """Followers: the desired distance L_d (leader frame) against time; None for the leader."""
    address: str | None = None
    """host:port of the vehicle's MAVLink endpoint, for `fly`."""


@dataclass(frozen=True)
class Scenario:
    name: str
    vehicles: tuple[VehicleSpec, ...]
    trajectory: WaypointTrajectory
    yaw_ref_rad: float = 0.0
    frame: str = "full"
    duration_s: float = 20.0
    seed: int = 0
    physics_dt_s: float = 0.001
    control_period_s: float = 0.002
    metrics_from_s: float = 3.0
    feedforward: bool = False
    """Feed the leader's reference acceleration forward into every dV_d/dt (issue 8's tuned mode)."""
    assembly_s: float = 0.0
    """> 0: the followers are commanded from where they start to their L_d along a minimum-jerk
    blend of this duration (the formation assembles smoothly); 0: L_d from the start (the paper)."""
    source: str = ""
    """The TOML text the scenario came from (kept as log metadata)."""
    controller: str = DEFAULT_CONTROLLER
    """Which controller flies it (`control.registry.CONTROLLERS`); every path picks it up."""
    pid: PidGains = field(default_factory=PidGains)
    eso: EsoGains = field(default_factory=EsoGains)

    @property
    def leader_index(self) -> int:
        return next(i for i, v in enumerate(self.vehicles) if v.role == "leader")

    @property
    def steps_per_control(self) -> int:
        return round(self.control_period_s / self.physics_dt_s)

    def varied(self, mass_factor: float = 1.0, wind_factor: float = 1.0) -> Scenario:
        """Every vehicle's true mass and inertias times mass_factor (on top of its own variation), and
        its wind speed times wind_factor: a corner of a robustness spread. The controller's nominal
        parameters stay as they are."""
        vs = tuple(replace(v, true_params=v.true_params.varied(mass_factor, mass_factor),
                           wind=replace(v.wind, speed_mps=v.wind.speed_mps * wind_factor)) for v in self.vehicles)
        return replace(self, vehicles=vs)

    def with_frame(self, frame: str) -> Scenario:
        if frame not in ("full", "yaw"):
            raise ScenarioError(f"frame: must be 'full' or 'yaw', got {frame!r}")
        return replace(self, frame=frame)

    def with_followers(self, n: int, shape: str = "grid", spacing_m: float = 1.0) -> Scenario:
        """The same scenario with its followers replaced by `n` generated ones in `shape` (shapes.py),
        `spacing_m` apart. Each is a copy of the scenario's first follower (true and nominal parameters,
        wind, gains; the leader's if it has none) with its own system id, its slot as L_d, and a start
        on the ground under its slot at the leader's start (formation frame = the leader's start yaw)."""
        try:
            offsets = formation_offsets(shape, n, spacing_m)
        except ShapeError as exc:
            raise ScenarioError(str(exc)) from None
        lead = self.vehicles[self.leader_index]
        template = next((v for v in self.vehicles if v.role == "follower"), None)
        if template is None:
            template = replace(lead, role="follower", gains=Gains())
        ids = [s for s in range(1, 255) if s != lead.sysid][:n]
        c, s = math.cos(lead.initial.yaw_rad), math.sin(lead.initial.yaw_rad)
        p0 = lead.initial.pos_enu_m
        followers = []
        for sysid, off in zip(ids, offsets, strict=True):
            # P_F = P_L - R(yaw) L_d, on the template's ground height.
            pos = (p0[0] - (c * off[0] - s * off[1]), p0[1] - (s * off[0] + c * off[1]), template.initial.pos_enu_m[2])
            followers.append(replace(template, sysid=sysid, address=None,
                                     initial=replace(template.initial, pos_enu_m=tuple(float(x) for x in pos),
                                                     yaw_rad=lead.initial.yaw_rad),
                                     offsets=WaypointTrajectory.constant(tuple(float(x) for x in off))))
        return replace(self, name=f"{self.name}-{shape}{n}", vehicles=(replace(lead, address=None), *followers))

    def with_controller(self, name: str) -> Scenario:
        try:
            get_controller(name)
        except UnknownControllerError as exc:
            raise ScenarioError(f"controller: {exc}") from None
        return replace(self, controller=name)


def _fail(path: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{path}: {msg}")


def _check_keys(table: dict, allowed: set[str], path: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        where = f"{path}." if path else ""
        raise _fail(f"{where}{unknown[0]}", f"unknown key (expected one of: {', '.join(sorted(allowed))})")


def _number(v: Any, path: str, lo: float | None = None, hi: float | None = None, strict_lo: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise _fail(path, f"must be a finite number, got {v!r}")
    if lo is not None and (v <= lo if strict_lo else v < lo):
        raise _fail(path, f"must be {'>' if strict_lo else '>='} {lo:g}, got {v!r}")
    if hi is not None and v > hi:
        raise _fail(path, f"must be <= {hi:g}, got {v!r}")
    return float(v)


def _flag(v: Any, path: str) -> bool:
    if not isinstance(v, bool):
        raise _fail(path, f"must be true or false, got {v!r}")
    return v


def _vector(v: Any, n: int, path: str) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise _fail(path, f"must be a list of {n} numbers, got {v!r}")
    return tuple(_number(x, f"{path}[{i}]") for i, x in enumerate(v))


def _table(v: Any, path: str) -> dict:
    if not isinstance(v, dict):
        raise _fail(path, f"must be a table, got {v!r}")
    return v


def _dataclass_overrides(cls: type, base: Any, table: dict, path: str) -> Any:
    """Apply a TOML table's keys to a dataclass instance, type-checked, errors naming the key."""
    table = _table(table, path)
    kinds = {f.name: f for f in fields(cls)}
    _check_keys(table, set(kinds), path)
    values = {}
    for key, v in table.items():
        current = getattr(base, key)
        if isinstance(current, bool):
            if not isinstance(v, bool):
                raise _fail(f"{path}.{key}", f"must be true or false, got {v!r}")
            values[key] = v
        elif isinstance(current, tuple):
            values[key] = _vector(v, len(current), f"{path}.{key}")
        else:
            values[key] = _number(v, f"{path}.{key}")
    try:
        return replace(base, **values)
    except ValueError as exc:
        raise _fail(path, str(exc)) from None


def _wind(table: Any, path: str) -> WindParams:
    table = dict(_table(table, path))
    if "direction_deg" in table:
        if "direction_rad" in table:
            raise _fail(f"{path}.direction_deg", "give direction_rad or direction_deg, not both")
        table["direction_rad"] = math.radians(_number(table.pop("direction_deg"), f"{path}.direction_deg"))
    return _dataclass_overrides(WindParams, WindParams(), table, path)


def _waypoints(items: Any, key: str, path: str, blend_s: float = 0.0) -> WaypointTrajectory:
    if not isinstance(items, list) or not items:
        raise _fail(path, "must be a non-empty list of {t = ..., " + key + " = [x, y, z]} tables")
    times, points = [], []
    for i, item in enumerate(items):
        p = f"{path}[{i}]"
        item = _table(item, p)
        _check_keys(item, {"t", key}, p)
        if "t" not in item or key not in item:
            raise _fail(p, f"needs both t and {key}")
        times.append(_number(item["t"], f"{p}.t", lo=0.0))
        points.append(_vector(item[key], 3, f"{p}.{key}"))
    try:
        return WaypointTrajectory(times, points, blend_s)
    except ValueError as exc:
        raise _fail(path, str(exc)) from None


_VEHICLE_KEYS = {"sysid", "role", "initial", "params", "nominal", "mass_variation", "inertia_variation", "wind",
                 "gains", "offset_m", "offsets", "address"}
_TOP_KEYS = {"name", "duration_s", "seed", "frame", "metrics_from_s", "rates", "trajectory", "defaults",
             "gains", "vehicles", "feedforward", "assembly_s", "controller", "pid", "eso"}


def _vehicle(v: Any, i: int, defaults: dict, gains_default: Gains) -> VehicleSpec:
    path = f"vehicles[{i}]"
    v = _table(v, path)
    _check_keys(v, _VEHICLE_KEYS, path)
    merged = {**defaults, **v}
    for key in ("params", "nominal", "wind"):  # tables merge key by key, the vehicle's keys winning
        if isinstance(defaults.get(key), dict) and isinstance(v.get(key), dict):
            merged[key] = {**defaults[key], **v[key]}
    sysid = v.get("sysid")
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 254:
        raise _fail(f"{path}.sysid", f"must be an integer from 1 to 254, got {sysid!r}")
    role = v.get("role")
    if role not in ("leader", "follower"):
        raise _fail(f"{path}.role", f"must be 'leader' or 'follower', got {role!r}")
    init_t = _table(v.get("initial", {}), f"{path}.initial")
    _check_keys(init_t, {"pos_enu_m", "yaw_rad", "vel_enu_mps"}, f"{path}.initial")
    try:
        initial = InitialState(
            pos_enu_m=_vector(init_t.get("pos_enu_m", [0, 0, 0]), 3, f"{path}.initial.pos_enu_m"),
            yaw_rad=_number(init_t.get("yaw_rad", 0.0), f"{path}.initial.yaw_rad"),
            vel_enu_mps=_vector(init_t.get("vel_enu_mps", [0, 0, 0]), 3, f"{path}.initial.vel_enu_mps"))
    except ValueError as exc:
        raise _fail(f"{path}.initial", str(exc)) from None
    nominal = _dataclass_overrides(VehicleParams, VehicleParams(), merged.get("nominal", {}), f"{path}.nominal")
    mv = _number(merged.get("mass_variation", 1.0), f"{path}.mass_variation", lo=0.0, strict_lo=True)
    iv = _number(merged.get("inertia_variation", 1.0), f"{path}.inertia_variation", lo=0.0, strict_lo=True)
    true = _dataclass_overrides(VehicleParams, nominal.varied(mv, iv), merged.get("params", {}), f"{path}.params")
    wind = _wind(merged.get("wind", {}), f"{path}.wind")
    gains = _dataclass_overrides(Gains, gains_default, v.get("gains", {}), f"{path}.gains")
    offsets = None
    if role == "follower":
        if "offset_m" in v and "offsets" in v:
            raise _fail(f"{path}.offsets", "give offset_m (constant) or offsets (timed), not both")
        if "offsets" in v:
            offsets = _waypoints(v["offsets"], "L", f"{path}.offsets")
        elif "offset_m" in v:
            offsets = WaypointTrajectory.constant(_vector(v["offset_m"], 3, f"{path}.offset_m"))
        else:
            raise _fail(f"{path}.offset_m", "a follower needs its desired distance to the leader")
    elif "offset_m" in v or "offsets" in v:
        raise _fail(f"{path}.offset_m", "the leader has no formation offset")
    address = v.get("address")
    if address is not None:
        _parse_address(address, f"{path}.address")
    return VehicleSpec(sysid=sysid, role=role, initial=initial, true_params=true, nominal_params=nominal,
                       wind=wind, gains=gains, offsets=offsets, address=address)


def _parse_address(a: Any, path: str) -> tuple[str, int]:
    if not isinstance(a, str) or a.count(":") < 1:
        raise _fail(path, f"must be 'host:port', got {a!r}")
    host, _, port = a.rpartition(":")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise _fail(path, f"port must be 1..65535, got {port!r}")
    return host.strip("[]"), int(port)


def parse_scenario(text: str, name: str = "scenario") -> Scenario:
    """Parse and validate TOML text."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"not valid TOML: {exc}") from None
    _check_keys(doc, _TOP_KEYS, "")
    rates = _table(doc.get("rates", {}), "rates")
    _check_keys(rates, {"physics_hz", "control_hz"}, "rates")
    physics_hz = _number(rates.get("physics_hz", 1000), "rates.physics_hz", lo=10, hi=100_000)
    control_hz = _number(rates.get("control_hz", 500), "rates.control_hz", lo=1, hi=physics_hz)
    ratio = physics_hz / control_hz
    if abs(ratio - round(ratio)) > 1e-9:
        raise _fail("rates.control_hz", f"physics_hz / control_hz must be a whole number, got {ratio:g}")
    traj_t = _table(doc.get("trajectory"), "trajectory") if "trajectory" in doc else None
    if traj_t is None:
        raise _fail("trajectory", "missing: the leader needs a reference (trajectory.waypoints)")
    _check_keys(traj_t, {"waypoints", "yaw_rad", "blend_s"}, "trajectory")
    blend = _number(traj_t.get("blend_s", 0.0), "trajectory.blend_s", lo=0.0, hi=10.0)
    trajectory = _waypoints(traj_t.get("waypoints"), "p", "trajectory.waypoints", blend)
    gains = _dataclass_overrides(Gains, Gains(), doc.get("gains", {}), "gains")
    defaults = _table(doc.get("defaults", {}), "defaults")
    _check_keys(defaults, {"params", "nominal", "mass_variation", "inertia_variation", "wind"}, "defaults")
    vs = doc.get("vehicles")
    if not isinstance(vs, list) or not vs:
        raise _fail("vehicles", "needs at least one [[vehicles]] table")
    vehicles = tuple(_vehicle(v, i, defaults, gains) for i, v in enumerate(vs))
    if sum(v.role == "leader" for v in vehicles) != 1:
        raise _fail("vehicles", "needs exactly one vehicle with role = 'leader'")
    ids = [v.sysid for v in vehicles]
    dup = next((s for s in ids if ids.count(s) > 1), None)
    if dup is not None:
        raise _fail("vehicles", f"system id {dup} is used twice")
    frame = doc.get("frame", "full")
    if frame not in ("full", "yaw"):
        raise _fail("frame", f"must be 'full' or 'yaw', got {frame!r}")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**24:
        raise _fail("seed", f"must be an integer from 0 to 2^24 - 1, got {seed!r}")
    controller = doc.get("controller", DEFAULT_CONTROLLER)
    try:
        get_controller(controller)
    except UnknownControllerError as exc:
        raise _fail("controller", str(exc)) from None
    scen_name = doc.get("name", name)
    if not isinstance(scen_name, str):
        raise _fail("name", f"must be a string, got {scen_name!r}")
    return Scenario(
        name=scen_name, vehicles=vehicles, trajectory=trajectory,
        yaw_ref_rad=_number(traj_t.get("yaw_rad", 0.0), "trajectory.yaw_rad"), frame=frame,
        duration_s=_number(doc.get("duration_s", 20.0), "duration_s", lo=0.0, strict_lo=True, hi=86400),
        seed=seed, physics_dt_s=1.0 / physics_hz, control_period_s=1.0 / control_hz,
        metrics_from_s=_number(doc.get("metrics_from_s", 3.0), "metrics_from_s", lo=0.0),
        feedforward=_flag(doc.get("feedforward", False), "feedforward"),
        assembly_s=_number(doc.get("assembly_s", 0.0), "assembly_s", lo=0.0, hi=600.0), source=text,
        controller=controller, pid=_dataclass_overrides(PidGains, PidGains(), doc.get("pid", {}), "pid"),
        eso=_dataclass_overrides(EsoGains, EsoGains(), doc.get("eso", {}), "eso"))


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
        text = resources.files("gcs_formation").joinpath(f"scenarios/{name_or_path}.toml").read_text()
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
