"""The ground station's payloads: trajectory, offsets, status, operator commands and replies, each
parsed and validated (`PayloadError` naming the field), and their TOML sources for operators.

Times in trajectories and offsets are simulated-clock times (`time_base = "sim"`), so lockstep runs
stay reproducible; `time_base = "applied"` makes them relative to the sim time at which the station
applies them (for an operator who does not know the clock)."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from gcs_formation.scenario.model import CHECK as SCENARIO_CHECK
from gcs_formation.scenario.model import Scenario, ScenarioError
from gcs_formation.scenario.parse import parse_waypoints
from gcs_formation.scenario.trajectory import WaypointTrajectory
from sitl_plant.bus.envelope import (
    PayloadError,
    boolean,
    check_envelope,
    check_keys,
    decode,
    envelope,
    integer,
    number,
    string,
    vector3,
)
from sitl_plant.bus.wind import WindModel

TIME_BASES = ("sim", "applied")

if TYPE_CHECKING:  # the controller pulls in the compiled cascade; operator commands do not need it
    from gcs_formation.formation_controller import FormationController


COMMANDS = ("hold", "resume", "land", "offsets", "trajectory")

MAX_WAYPOINTS = 10_000

_ENV = {"schema", "version"}


def _shift(traj: WaypointTrajectory, dt: float) -> WaypointTrajectory:
    return WaypointTrajectory([t + dt for t in traj.times_s], traj.points, traj.blend_s)


def _waypoints_body(traj: WaypointTrajectory, key: str) -> list[dict[str, Any]]:
    return [{"t": t, key: [float(x) for x in p]} for t, p in zip(traj.times_s, traj.points, strict=True)]


def _blend(obj: dict[str, Any], path: str) -> float:
    return number(obj.get("blend_s", 0.0), f"{path}.blend_s", lo=0.0, hi=10.0)


def _parse_waypoints(items: Any, key: str, path: str, blend_s: float = 0.0) -> WaypointTrajectory:
    if not isinstance(items, list) or not 1 <= len(items) <= MAX_WAYPOINTS:
        raise PayloadError(f"{path}: must be a list of 1 to {MAX_WAYPOINTS} waypoints")
    times, points = [], []
    for i, item in enumerate(items):
        p = f"{path}[{i}]"
        check_keys(item, p, {"t", key})
        times.append(number(item["t"], f"{p}.t", lo=0.0))
        points.append(vector3(item[key], f"{p}.{key}"))
    try:
        return WaypointTrajectory(times, points, blend_s)
    except ValueError as exc:
        raise PayloadError(f"{path}: {exc}") from None


def _time_base(obj: dict[str, Any], path: str) -> str:
    tb = obj.get("time_base", "sim")
    if tb not in TIME_BASES:
        raise PayloadError(f"{path}.time_base: must be one of {', '.join(TIME_BASES)}, got {tb!r:.40}")
    return tb


@dataclass(frozen=True, eq=False)
class TrajectoryUpdate:
    """A new leader reference: timed waypoints (ENU, m) and, optionally, a new yaw reference."""

    KIND: ClassVar[str] = "trajectory"
    trajectory: WaypointTrajectory
    yaw_rad: float | None = None
    """None: keep the current yaw reference."""
    time_base: str = "sim"

    def resolve(self, t_now_s: float) -> WaypointTrajectory:
        """The trajectory on the simulated clock, given the sim time at which it is applied."""
        return _shift(self.trajectory, t_now_s) if self.time_base == "applied" else self.trajectory

    def __eq__(self, other: object) -> bool:  # by value: WaypointTrajectory compares by identity
        return isinstance(other, TrajectoryUpdate) and self.body() == other.body()

    __hash__ = None  # type: ignore[assignment]

    def body(self) -> dict[str, Any]:
        out: dict[str, Any] = {"time_base": self.time_base, "waypoints": _waypoints_body(self.trajectory, "p")}
        if self.trajectory.blend_s > 0.0:
            out["blend_s"] = self.trajectory.blend_s
        if self.yaw_rad is not None:
            out["yaw_rad"] = self.yaw_rad
        return out


@dataclass(frozen=True, eq=False)
class OffsetsUpdate:
    """New desired distances L_d (leader frame, m) for some followers, by system id."""

    KIND: ClassVar[str] = "offsets"
    offsets: dict[int, WaypointTrajectory]
    time_base: str = "sim"

    def resolve(self, t_now_s: float) -> dict[int, WaypointTrajectory]:
        if self.time_base != "applied":
            return dict(self.offsets)
        return {s: _shift(o, t_now_s) for s, o in self.offsets.items()}

    def __eq__(self, other: object) -> bool:
        return isinstance(other, OffsetsUpdate) and self.body() == other.body()

    __hash__ = None  # type: ignore[assignment]

    def body(self) -> dict[str, Any]:
        followers = []
        for sysid, off in sorted(self.offsets.items()):
            if len(off.times_s) == 1 and off.times_s[0] == 0.0:
                followers.append({"sysid": sysid, "offset_m": [float(x) for x in off.points[0]]})
            else:
                item = {"sysid": sysid, "offsets": _waypoints_body(off, "L")}
                followers.append({**item, "blend_s": off.blend_s} if off.blend_s > 0.0 else item)
        return {"time_base": self.time_base, "followers": followers}


def _trajectory_obj(obj: Any) -> TrajectoryUpdate:
    obj = check_keys(check_envelope(obj, "trajectory"), "trajectory", _ENV | {"waypoints"},
                     {"yaw_rad", "time_base", "blend_s"})
    yaw = number(obj["yaw_rad"], "trajectory.yaw_rad") if "yaw_rad" in obj else None
    traj = _parse_waypoints(obj["waypoints"], "p", "trajectory.waypoints", _blend(obj, "trajectory"))
    return TrajectoryUpdate(traj, yaw, _time_base(obj, "trajectory"))


def _offsets_obj(obj: Any) -> OffsetsUpdate:
    obj = check_keys(check_envelope(obj, "offsets"), "offsets", _ENV | {"followers"}, {"time_base"})
    items = obj["followers"]
    if not isinstance(items, list) or not 1 <= len(items) <= 255:
        raise PayloadError("offsets.followers: must be a list of 1 to 255 followers")
    out: dict[int, WaypointTrajectory] = {}
    for i, item in enumerate(items):
        p = f"offsets.followers[{i}]"
        if not isinstance(item, dict) or ("offset_m" in item) == ("offsets" in item):
            raise PayloadError(f"{p}: give sysid and one of offset_m (constant) or offsets (timed)")
        check_keys(item, p, {"sysid"}, {"offset_m"} if "offset_m" in item else {"offsets", "blend_s"})
        sysid = integer(item["sysid"], f"{p}.sysid", 1, 255)
        if sysid in out:
            raise PayloadError(f"{p}.sysid: system id {sysid} given twice")
        out[sysid] = (WaypointTrajectory.constant(vector3(item["offset_m"], f"{p}.offset_m")) if "offset_m" in item
                      else _parse_waypoints(item["offsets"], "L", f"{p}.offsets", _blend(item, p)))
    return OffsetsUpdate(out, _time_base(obj, "offsets"))


def parse_trajectory(data: bytes) -> TrajectoryUpdate:
    return _trajectory_obj(decode(data, "trajectory"))


def parse_offsets(data: bytes) -> OffsetsUpdate:
    return _offsets_obj(decode(data, "offsets"))


def apply_update(controller: FormationController, update: TrajectoryUpdate | OffsetsUpdate, t_now_s: float) -> None:
    """Apply a trajectory or offsets update at sim time t_now_s; ValueError (nothing applied) if it
    names a vehicle that is not a follower of the controller's scenario."""
    if isinstance(update, TrajectoryUpdate):
        controller.set_trajectory(update.resolve(t_now_s))
        if update.yaw_rad is not None:
            controller.yaw_ref_rad = update.yaw_rad
        return
    index = {v.sysid: i for i, v in enumerate(controller.scenario.vehicles)}
    resolved = update.resolve(t_now_s)
    for sysid in resolved:  # check all first: an update is applied whole or not at all
        if sysid not in index:
            raise ValueError(f"system id {sysid} is not in this formation")
        if index[sysid] == controller.leader:
            raise ValueError(f"system id {sysid} is the leader, which has no formation offset")
    for sysid, off in resolved.items():
        controller.set_offsets(index[sysid], off)


def _read_toml(source: str | Path) -> tuple[dict[str, Any], str]:
    path = Path(source)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read: {exc}") from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None


def _time_base_key(doc: dict[str, Any], path: str) -> str:
    tb = doc.get("time_base", "sim")
    if tb not in TIME_BASES:
        raise ScenarioError(f"{path}: must be one of {', '.join(TIME_BASES)}, got {tb!r}")
    return tb


def load_trajectory(source: str | Path | Scenario) -> TrajectoryUpdate:
    """A scenario (its trajectory, on the sim clock), a scenario file, or a TOML file with just a
    ``[trajectory]`` table: ``waypoints = [{t, p = [x, y, z]}, ...]``, ``yaw_rad``, ``blend_s``,
    ``time_base``."""
    if isinstance(source, Scenario):
        return TrajectoryUpdate(source.trajectory, source.yaw_ref_rad)
    doc, text = _read_toml(source)
    try:
        if "vehicles" in doc:
            from gcs_formation.scenario.parse import parse_scenario

            return load_trajectory(parse_scenario(text, Path(source).stem))
        SCENARIO_CHECK.keys(doc, "", optional={"trajectory"})
        t = SCENARIO_CHECK.table(doc.get("trajectory"), "trajectory")
        SCENARIO_CHECK.keys(t, "trajectory", optional={"waypoints", "yaw_rad", "blend_s", "time_base"})
        yaw = SCENARIO_CHECK.number(t["yaw_rad"], "trajectory.yaw_rad") if "yaw_rad" in t else None
        blend = SCENARIO_CHECK.number(t.get("blend_s", 0.0), "trajectory.blend_s", lo=0.0, hi=10.0)
        return TrajectoryUpdate(parse_waypoints(t.get("waypoints"), "p", "trajectory.waypoints", blend), yaw,
                                _time_base_key(t, "trajectory.time_base"))
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None


def load_offsets(source: str | Path | Scenario) -> OffsetsUpdate:
    """A scenario (its followers' offsets), a scenario file, or a TOML file of
    ``[[followers]]`` tables (``sysid`` and ``offset_m = [Lx, Ly, Lz]`` or ``offsets = [{t, L}, ...]``)
    with an optional top-level ``time_base``."""
    if isinstance(source, Scenario):
        return OffsetsUpdate({v.sysid: v.offsets for v in source.vehicles if v.offsets is not None})
    doc, text = _read_toml(source)
    try:
        if "vehicles" in doc:
            from gcs_formation.scenario.parse import parse_scenario

            return load_offsets(parse_scenario(text, Path(source).stem))
        SCENARIO_CHECK.keys(doc, "", optional={"followers", "time_base"})
        items = doc.get("followers")
        if not isinstance(items, list) or not items:
            raise ScenarioError("followers: needs at least one [[followers]] table")
        out: dict[int, WaypointTrajectory] = {}
        for i, item in enumerate(items):
            p = f"followers[{i}]"
            item = SCENARIO_CHECK.table(item, p)
            SCENARIO_CHECK.keys(item, p, optional={"sysid", "offset_m", "offsets"})
            sysid = item.get("sysid")
            if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 254 or sysid in out:
                raise ScenarioError(f"{p}.sysid: must be a distinct integer from 1 to 254, got {sysid!r}")
            if ("offset_m" in item) == ("offsets" in item):
                raise ScenarioError(f"{p}.offset_m: give offset_m (constant) or offsets (timed), exactly one")
            out[sysid] = (WaypointTrajectory.constant(SCENARIO_CHECK.vector(item["offset_m"], 3, f"{p}.offset_m"))
                          if "offset_m" in item else parse_waypoints(item["offsets"], "L", f"{p}.offsets"))
        return OffsetsUpdate(out, _time_base_key(doc, "time_base"))
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None


_VEHICLE_STATUS = {"sysid", "link_ok", "armed", "mode", "pos_enu_m", "formation_error_m"}


def check_status(obj: Any) -> dict[str, Any]:
    obj = check_keys(check_envelope(obj, "status"), "status", _ENV | {"t_s", "state", "vehicles"},
                     {"wall_time_s"})
    number(obj["t_s"], "status.t_s", lo=0.0)
    string(obj["state"], "status.state", 32)
    if "wall_time_s" in obj:
        number(obj["wall_time_s"], "status.wall_time_s")
    vs = obj["vehicles"]
    if not isinstance(vs, list) or len(vs) > 255:
        raise PayloadError("status.vehicles: must be a list of at most 255 vehicles")
    for i, v in enumerate(vs):
        p = f"status.vehicles[{i}]"
        check_keys(v, p, _VEHICLE_STATUS, {"role"})
        integer(v["sysid"], f"{p}.sysid", 1, 255)
        boolean(v["link_ok"], f"{p}.link_ok")
        boolean(v["armed"], f"{p}.armed")
        string(v["mode"], f"{p}.mode", 32)
        vector3(v["pos_enu_m"], f"{p}.pos_enu_m")
        if v["formation_error_m"] is not None:
            number(v["formation_error_m"], f"{p}.formation_error_m", lo=0.0)
        if "role" in v and v["role"] not in ("leader", "follower"):
            raise PayloadError(f"{p}.role: must be leader or follower, got {v['role']!r:.40}")
    return obj


def parse_status(data: bytes) -> dict[str, Any]:
    """A validated `skein.status` payload, as the dict it is."""
    return check_status(decode(data, "status"))


@dataclass(frozen=True)
class Command:
    """An operator request; the station answers it with `StationBus.reply`."""

    id: str
    command: str
    update: TrajectoryUpdate | OffsetsUpdate | None = None
    """The parsed payload of `offsets` and `trajectory` commands."""

    def body(self) -> dict[str, Any]:
        out: dict[str, Any] = {"id": self.id, "command": self.command}
        if self.update is not None:
            out["payload"] = envelope(self.update.KIND, self.update.body())
        return out


@dataclass(frozen=True)
class Reply:
    id: str
    command: str
    ok: bool
    reason: str = ""


def parse_command(data: bytes) -> Command:
    obj = check_keys(decode(data, "command"), "command", _ENV | {"id", "command"}, {"payload"})
    cid = string(obj["id"], "command.id", 64)
    name = obj["command"]
    if name not in COMMANDS:
        raise PayloadError(f"command.command: must be one of {', '.join(COMMANDS)}, got {name!r:.40}")
    update: TrajectoryUpdate | OffsetsUpdate | None = None
    if name in ("offsets", "trajectory"):
        if "payload" not in obj:
            raise PayloadError(f"command.payload: missing (a {name} command carries a skein.{name} payload)")
        try:
            update = _offsets_obj(obj["payload"]) if name == "offsets" else _trajectory_obj(obj["payload"])
        except PayloadError as exc:
            raise PayloadError(f"command.payload: {exc}") from None
    elif "payload" in obj:
        raise PayloadError(f"command.payload: the {name} command takes none")
    return Command(cid, name, update)


def parse_reply(data: bytes) -> Reply:
    obj = check_keys(decode(data, "reply"), "reply", _ENV | {"id", "command", "ok", "reason"})
    return Reply(string(obj["id"], "reply.id", 64), string(obj["command"], "reply.command", 32),
                 boolean(obj["ok"], "reply.ok"), string(obj["reason"], "reply.reason", 1024))


Update = TrajectoryUpdate | OffsetsUpdate | Command | WindModel
