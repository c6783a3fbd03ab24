"""The run's Zenoh bus, ground side: leader trajectory, formation offsets, status, operator commands.

Keys (all under ``skein/<run>/``; see `sitl_plant.zenoh_common.Keys`):

    wind/<sysid>          skein.wind        the wind service -> plants (sitl_plant.zenoh_wind)
    leader/trajectory     skein.trajectory  anyone -> the station: a new leader reference
    formation/offsets     skein.offsets     anyone -> the station: new follower offsets
    status                skein.status      the station -> operators, every status period
    command               skein.command     operator -> the station: hold, resume, land, offsets, trajectory
    reply                 skein.reply       the station -> operator: ok or the reason of a refusal
    alive/<role>/<zid>    liveliness tokens of the wind service and the station

Times in trajectories and offsets are simulated-clock times (`time_base = "sim"`), so lockstep runs
stay reproducible; `time_base = "applied"` makes them relative to the sim time at which the station
applies them (for an operator who does not know the clock).

The station owns a `StationBus`: Zenoh's callbacks only validate and queue, and the control loop
calls `poll()` (non-blocking) once per period and applies what it gets with `apply_update`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
import tomllib
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import zenoh

from gcs_formation.scenario import Scenario, ScenarioError, _check_keys, _number, _table, _vector, _waypoints
from gcs_formation.trajectory import WaypointTrajectory
from sitl_plant.zenoh_common import (
    DEFAULT_RUN_ID,
    STATION_ENDPOINT,
    VERSION,
    WIND_ENDPOINT,
    BusConfigError,
    BusError,
    BusTimeoutError,
    Keys,
    PayloadError,
    Reporter,
    WindModel,
    add_zenoh_arguments,
    boolean,
    check_envelope,
    check_keys,
    check_run_id,
    config_from_args,
    decode,
    encode,
    encode_wind,
    envelope,
    integer,
    number,
    open_session,
    parse_wind,
    string,
    vector3,
    zenoh_config,
)

if TYPE_CHECKING:  # the controller pulls in the compiled cascade; operator commands do not need it
    from gcs_formation.control.formation_controller import FormationController

__all__ = [
    "COMMANDS", "DEFAULT_RUN_ID", "STATION_ENDPOINT", "TIME_BASES", "VERSION", "WIND_ENDPOINT", "BusConfigError",
    "BusError", "BusTimeoutError", "Command", "Keys", "OffsetsUpdate", "PayloadError", "Reply", "StationBus",
    "TrajectoryUpdate", "WindModel", "add_zenoh_arguments", "apply_update", "check_run_id", "config_from_args",
    "encode_wind", "load_offsets", "load_trajectory", "open_session", "parse_command", "parse_offsets", "parse_reply",
    "parse_status", "parse_trajectory", "parse_wind", "publish_offsets", "publish_trajectory", "send_command",
    "watch_status", "zenoh_config",
]

_log = logging.getLogger(__name__)

TIME_BASES = ("sim", "applied")
COMMANDS = ("hold", "resume", "land", "offsets", "trajectory")
MAX_WAYPOINTS = 10_000
_ENV = {"schema", "version"}


# --- trajectory and offsets --------------------------------------------------------------------------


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


# --- files -----------------------------------------------------------------------------------------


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
            from gcs_formation.scenario import parse_scenario

            return load_trajectory(parse_scenario(text, Path(source).stem))
        _check_keys(doc, {"trajectory"}, "")
        t = _table(doc.get("trajectory"), "trajectory")
        _check_keys(t, {"waypoints", "yaw_rad", "blend_s", "time_base"}, "trajectory")
        yaw = _number(t["yaw_rad"], "trajectory.yaw_rad") if "yaw_rad" in t else None
        blend = _number(t.get("blend_s", 0.0), "trajectory.blend_s", lo=0.0, hi=10.0)
        return TrajectoryUpdate(_waypoints(t.get("waypoints"), "p", "trajectory.waypoints", blend), yaw,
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
            from gcs_formation.scenario import parse_scenario

            return load_offsets(parse_scenario(text, Path(source).stem))
        _check_keys(doc, {"followers", "time_base"}, "")
        items = doc.get("followers")
        if not isinstance(items, list) or not items:
            raise ScenarioError("followers: needs at least one [[followers]] table")
        out: dict[int, WaypointTrajectory] = {}
        for i, item in enumerate(items):
            p = f"followers[{i}]"
            item = _table(item, p)
            _check_keys(item, {"sysid", "offset_m", "offsets"}, p)
            sysid = item.get("sysid")
            if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 254 or sysid in out:
                raise ScenarioError(f"{p}.sysid: must be a distinct integer from 1 to 254, got {sysid!r}")
            if ("offset_m" in item) == ("offsets" in item):
                raise ScenarioError(f"{p}.offset_m: give offset_m (constant) or offsets (timed), exactly one")
            out[sysid] = (WaypointTrajectory.constant(_vector(item["offset_m"], 3, f"{p}.offset_m"))
                          if "offset_m" in item else _waypoints(item["offsets"], "L", f"{p}.offsets"))
        return OffsetsUpdate(out, _time_base_key(doc, "time_base"))
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None


# --- status, commands, replies ---------------------------------------------------------------------

_VEHICLE_STATUS = {"sysid", "link_ok", "armed", "mode", "pos_enu_m", "formation_error_m"}


def _status_obj(obj: Any) -> dict[str, Any]:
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
    return _status_obj(decode(data, "status"))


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


# --- the station's side ----------------------------------------------------------------------------

Update = TrajectoryUpdate | OffsetsUpdate | Command | WindModel


class StationBus:
    """The ground station's end of the bus. Zenoh callbacks validate and queue; `poll()` hands the
    control loop what arrived since the last call. Bad payloads are refused and reported; nothing
    reaches the controller unless valid.

    `wind_sysids`: also watch the wind broadcast of these vehicles, so that the station can log it;
    each distinct model is handed over once (the service repeats them at 2 Hz)."""

    def __init__(self, session: zenoh.Session, run_id: str, report: Callable[[str], None] | None = None,
                 keep_replies: int = 128, wind_sysids: Sequence[int] = ()) -> None:
        self.keys = Keys(run_id)
        self._session = session
        self._owns_session = False
        self._report = Reporter(report, _log)
        self._queue: queue.SimpleQueue[Update] = queue.SimpleQueue()
        self._lock = threading.Lock()
        # Command ids seen -> their encoded reply (None while pending): a client re-sends a command
        # until answered, and must get the same answer, not a second execution.
        self._answers: OrderedDict[str, bytes | None] = OrderedDict()
        self._keep = keep_replies
        self._status_pub = session.declare_publisher(self.keys.status)
        self._reply_pub = session.declare_publisher(self.keys.reply)
        self._subs = [session.declare_subscriber(self.keys.trajectory, self._on_trajectory),
                      session.declare_subscriber(self.keys.offsets, self._on_offsets),
                      session.declare_subscriber(self.keys.command, self._on_command)]
        self._winds_seen: set[bytes] = set()
        self._subs += [session.declare_subscriber(self.keys.wind(s), self._on_wind) for s in wind_sysids]
        self._token = session.liveliness().declare_token(self.keys.alive("station", str(session.info.zid())))

    @classmethod
    def open(cls, config: zenoh.Config, run_id: str, **kwargs: Any) -> StationBus:
        session = open_session(config)
        try:
            bus = cls(session, run_id, **kwargs)
        except Exception:
            session.close()
            raise
        bus._owns_session = True
        return bus

    @property
    def session(self) -> zenoh.Session:
        """The Zenoh session it runs on (others may declare on it too, e.g. the shards' leader state)."""
        return self._session

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        self._token.undeclare()
        self._status_pub.undeclare()
        self._reply_pub.undeclare()
        if self._owns_session:
            self._session.close()

    def __enter__(self) -> StationBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _receive(self, sample: zenoh.Sample, parse: Callable[[bytes], Update]) -> Update | None:
        if sample.kind != zenoh.SampleKind.PUT:
            return None
        key = str(sample.key_expr)
        try:
            return parse(sample.payload.to_bytes())
        except PayloadError as exc:
            self._report(f"bus: refused a payload on {key}: {exc}", topic=key)
            return None

    def _on_trajectory(self, sample: zenoh.Sample) -> None:
        update = self._receive(sample, parse_trajectory)
        if update is not None:
            self._queue.put(update)

    def _on_offsets(self, sample: zenoh.Sample) -> None:
        update = self._receive(sample, parse_offsets)
        if update is not None:
            self._queue.put(update)

    def _on_wind(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        with self._lock:
            if data in self._winds_seen:
                return
        try:
            model = parse_wind(data, int(key.rsplit("/", 1)[1]))
        except (PayloadError, ValueError) as exc:
            self._report(f"bus: refused a wind payload on {key}: {exc}", topic=key)
            return
        with self._lock:
            if len(self._winds_seen) < 4096:  # bounded: a flood of distinct models is not remembered forever
                self._winds_seen.add(data)
        self._queue.put(model)

    def _on_command(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        data = sample.payload.to_bytes()
        try:
            cmd = parse_command(data)
        except PayloadError as exc:
            self._report(f"bus: refused a command: {exc}", topic=self.keys.command)
            self._refuse_unparsable(data, str(exc))
            return
        with self._lock:
            if cmd.id in self._answers:
                answer = self._answers[cmd.id]
                if answer is not None:
                    self._reply_pub.put(answer)
                return
            self._answers[cmd.id] = None
            while len(self._answers) > self._keep:
                self._answers.popitem(last=False)
        self._queue.put(cmd)

    def _refuse_unparsable(self, data: bytes, reason: str) -> None:
        # Answer a malformed command if it has a usable id, so the operator sees why, not a timeout.
        try:
            obj = decode(data, "command")
            cid = string(obj.get("id"), "command.id", 64)
        except PayloadError:
            return
        name = obj.get("command") if isinstance(obj.get("command"), str) else ""
        self._reply_pub.put(encode("reply", {"id": cid, "command": name[:32], "ok": False, "reason": reason}))

    def poll(self) -> list[Update]:
        """Everything that arrived since the last call, in order; never blocks."""
        if self._queue.empty():  # the common case, every control period
            return []
        out: list[Update] = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(self._queue.get_nowait())
        return out

    def reply(self, command: Command, ok: bool, reason: str = "") -> None:
        data = encode("reply", {"id": command.id, "command": command.command, "ok": bool(ok),
                                "reason": reason[:1024]})
        with self._lock:
            self._answers[command.id] = data
        self._reply_pub.put(data)

    def publish_status(self, status: dict[str, Any]) -> None:
        """`status`: ``t_s``, ``state``, ``vehicles`` = [{sysid, link_ok, armed, mode, pos_enu_m,
        formation_error_m (None for the leader), role?}]. Checked before sending (PayloadError)."""
        body = {**status, "wall_time_s": status.get("wall_time_s", time.time())}
        _status_obj(envelope("status", body))
        self._status_pub.put(encode("status", body))


# --- the operator's side ---------------------------------------------------------------------------


@contextlib.contextmanager
def _session_scope(session: zenoh.Session | None, config: zenoh.Config | None,
                   default_connect: str = STATION_ENDPOINT) -> Iterator[zenoh.Session]:
    if session is not None:
        yield session
        return
    own = open_session(config if config is not None else zenoh_config(connect=[default_connect]))
    try:
        yield own
    finally:
        own.close()


def _wait_matching(pub: zenoh.Publisher, deadline: float) -> bool:
    while not pub.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def send_command(run_id: str, command: str, payload: TrajectoryUpdate | OffsetsUpdate | None = None,
                 timeout_s: float = 5.0, *, session: zenoh.Session | None = None,
                 config: zenoh.Config | None = None, retry_s: float = 0.5) -> Reply:
    """Send an operator command and wait for the station's reply (`Reply.ok`, `Reply.reason`).

    The command is re-sent with the same id every retry_s until answered (the station answers a
    repeat with its first answer). BusTimeoutError if no station answers within timeout_s.
    """
    keys = Keys(run_id)
    cmd = Command(uuid.uuid4().hex, command, payload)
    data = encode("command", cmd.body())
    parse_command(data)  # refuse locally what the station would refuse
    replies: queue.SimpleQueue[Reply] = queue.SimpleQueue()

    def on_reply(sample: zenoh.Sample) -> None:
        with contextlib.suppress(PayloadError):
            r = parse_reply(sample.payload.to_bytes())
            if r.id == cmd.id:
                replies.put(r)

    deadline = time.monotonic() + timeout_s
    with _session_scope(session, config) as s:
        sub = s.declare_subscriber(keys.reply, on_reply)
        pub = s.declare_publisher(keys.command)
        try:
            if not _wait_matching(pub, deadline):
                raise BusTimeoutError(f"no ground station on run {run_id!r} within {timeout_s:g} s")
            while True:
                pub.put(data)
                wait = min(retry_s, deadline - time.monotonic())
                if wait <= 0:
                    break
                with contextlib.suppress(queue.Empty):
                    return replies.get(timeout=wait)
            raise BusTimeoutError(f"the ground station of run {run_id!r} did not answer {command!r} "
                             f"within {timeout_s:g} s")
        finally:
            pub.undeclare()
            sub.undeclare()


def _publish_once(run_id: str, key: str, data: bytes, what: str, timeout_s: float,
                  session: zenoh.Session | None, config: zenoh.Config | None) -> None:
    with _session_scope(session, config) as s:
        pub = s.declare_publisher(key)
        try:
            if not _wait_matching(pub, time.monotonic() + timeout_s):
                raise BusTimeoutError(f"nobody listens for {what} on run {run_id!r} within {timeout_s:g} s")
            pub.put(data)
        finally:
            pub.undeclare()


def publish_trajectory(source: str | Path | Scenario | TrajectoryUpdate, run_id: str, timeout_s: float = 5.0, *,
                       session: zenoh.Session | None = None, config: zenoh.Config | None = None
                       ) -> TrajectoryUpdate:
    """Broadcast a new leader trajectory (from a TOML file, a scenario or an update) on
    ``leader/trajectory``, once somebody listens. Unacknowledged: `send_command(run, "trajectory",
    update)` gets the station's answer instead."""
    update = source if isinstance(source, TrajectoryUpdate) else load_trajectory(source)
    _publish_once(run_id, Keys(run_id).trajectory, encode("trajectory", update.body()), "a trajectory",
                  timeout_s, session, config)
    return update


def publish_offsets(source: str | Path | Scenario | OffsetsUpdate, run_id: str, timeout_s: float = 5.0, *,
                    session: zenoh.Session | None = None, config: zenoh.Config | None = None) -> OffsetsUpdate:
    """Broadcast new follower offsets on ``formation/offsets`` (unacknowledged, like
    `publish_trajectory`)."""
    update = source if isinstance(source, OffsetsUpdate) else load_offsets(source)
    _publish_once(run_id, Keys(run_id).offsets, encode("offsets", update.body()), "offsets", timeout_s,
                  session, config)
    return update


def watch_status(run_id: str, *, session: zenoh.Session | None = None, config: zenoh.Config | None = None,
                 count: int | None = None, duration_s: float | None = None, idle_timeout_s: float = 5.0,
                 report: Callable[[str], None] | None = None) -> Iterator[dict[str, Any]]:
    """Yield the station's status payloads (validated dicts) as they come, until `count` of them or
    `duration_s`; BusTimeoutError after idle_timeout_s without one."""
    keys = Keys(run_id)
    rep = Reporter(report, _log)
    got: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()

    def on_status(sample: zenoh.Sample) -> None:
        try:
            got.put(parse_status(sample.payload.to_bytes()))
        except PayloadError as exc:
            rep(f"bus: refused a status payload: {exc}", topic=keys.status)

    end = math.inf if duration_s is None else time.monotonic() + duration_s
    with _session_scope(session, config) as s:
        sub = s.declare_subscriber(keys.status, on_status)
        try:
            n = 0
            while (count is None or n < count) and time.monotonic() < end:
                wait = min(idle_timeout_s, max(end - time.monotonic(), 0.0))
                try:
                    status = got.get(timeout=wait)
                except queue.Empty:
                    if time.monotonic() >= end:
                        return
                    raise BusTimeoutError(f"no status from run {run_id!r} for {idle_timeout_s:g} s") from None
                n += 1
                yield status
        finally:
            sub.undeclare()
