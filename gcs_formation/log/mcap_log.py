"""MCAP run logs: one file per run, written as the run goes, enough to review it without the processes.

Layout (JSON messages, every schema declared as JSON Schema):

    /skein/step                    skein.Step               every control period: P_ref, and per vehicle
                                                            telemetry, command, references, errors,
                                                            estimator, truth (one message, all vehicles)
    /skein/events                  foxglove.Log             arming, lift-off, failsafes, lost links, landing
    /tf                            foxglove.FrameTransform  world -> vehicle_{sysid}, every `viz_every` periods
    /skein/vehicle/{sysid}/pose    foxglove.PoseInFrame     the vehicle in "world", decimated likewise
    /skein/vehicle/{sysid}/target  foxglove.PoseInFrame     a follower's desired position, decimated
    /skein/reference/pose          foxglove.PoseInFrame     the leader's reference P_ref, decimated

Metadata records: `skein.run` (written first: the scenario TOML and what the run was) and `skein.end`
(written last: status, wall time, the summary the run printed). The world frame is ENU; log times
are simulation time in ns. Floats are written in their shortest round-trip form (orjson), so the
reader gets the very float64 values back; a non-finite value is written as null and read as NaN.

Chunks are zstd-compressed and closed every `flush_every_s` of simulated time or `flush_wall_s` of
wall time, whichever comes first (0.5 s each by default), and at every warning or error, so a crashed
or killed run's file is readable (`read_log`, truncated=True) up to its last closed chunk: it loses
at most half a second of the run (and a period). The wall-time bound needs the owner to call `tick()`
while it writes nothing (the station does, every control period and while it waits for telemetry).
"""

from __future__ import annotations

import datetime as _dt
import json
import time
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import orjson
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from gcs_formation.interrupts import whole
from gcs_formation.log.record import ERROR, INFO, WARNING, Event, FlightRecord
from gcs_formation.scenario.model import Scenario

FORMAT = "skein-log"
FORMAT_VERSION = "1"
META_RUN = "skein.run"
META_END = "skein.end"
SCHEMA_STEP = "skein.Step"
TOPIC_STEP = "/skein/step"
TOPIC_EVENTS = "/skein/events"
TOPIC_TF = "/tf"
TOPIC_REF_POSE = "/skein/reference/pose"
WORLD_FRAME = "world"
CHUNK_SIZE = 4 << 20
"""Bytes of uncompressed messages per chunk at most; the time-based flush usually closes it first."""
MCAP_MAGIC = b"\x89MCAP0\r\n"


class LogError(Exception):
    """A log that cannot be written or read; the message is one line naming the file."""


def vehicle_topic(sysid: int) -> str:
    return f"/skein/vehicle/{sysid}"


def frame_id(sysid: int) -> str:
    return f"vehicle_{sysid}"


# Schemas. ------------------------------------------------------------------------------------------

def _vec(n: int, what: str) -> dict:
    return {"type": "array", "items": {"type": ["number", "null"]}, "minItems": n, "maxItems": n,
            "description": what}


def _obj(props: dict, desc: str = "", required: list[str] | None = None, title: str | None = None) -> dict:
    o: dict[str, Any] = {"type": "object", "properties": props, "required": required or list(props)}
    if title:
        o["title"] = title
    if desc:
        o["description"] = desc
    return o


_TIME = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0,
                                                                 "maximum": 999_999_999}}, title="time")
_VEC3 = _obj({"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}, title="foxglove.Vector3")
_QUAT = _obj({"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}},
             title="foxglove.Quaternion")

_VEHICLE_STEP = _obj({
    "sysid": {"type": "integer"},
    "telemetry": _obj({"pos_enu": _vec(3, "m, world ENU"), "vel_enu": _vec(3, "m/s, world ENU"),
                       "euler": _vec(3, "roll, pitch, yaw (rad), ZYX, ENU/FLU"),
                       "omega_flu": _vec(3, "body rates (rad/s), FLU")}, "as the controller received it"),
    "command": _obj({"thrust_n": {"type": "number"}, "torque_flu": _vec(3, "N.m, body FLU")},
                    "the wrench sent for the period that follows"),
    "reference": _obj({"L_d": _vec(3, "follower: desired distance to the leader (m, formation frame)"),
                       "v_d": _vec(3, "desired velocity (m/s, ENU)"),
                       "sin_d": _vec(2, "sin(phi_d), sin(theta_d)")},
                      required=["v_d", "sin_d"]),
    "error": _vec(3, "the position loop's error: leader P - P_ref, follower L - L_d (m)"),
    "estimator": _obj({"xi1": _vec(6, "HOSM xi1: x, y, z (m/s), roll, pitch, yaw rates (rad/s)"),
                       "xi2": _vec(6, "HOSM xi2: estimated delta (m/s^2, rad/s^2)"),
                       "f_bar": _vec(6, "nominal model's accelerations")}),
    "truth": _obj({"true_accel": _vec(6, "plant's true accelerations (true delta = true_accel - f_bar)"),
                   "wind_enu": _vec(3, "m/s")}, "what the plant knows and the controller does not"),
    "saturated": {"type": "boolean"},
    "resting": {"type": "boolean"},
}, "One vehicle, one control period.", title="skein.VehicleStep")

SCHEMAS: dict[str, dict] = {
    SCHEMA_STEP: _obj({
        "k": {"type": "integer", "minimum": 0, "description": "control period index"},
        "t_s": {"type": "number", "description": "simulation time (s)"},
        "p_ref": _vec(3, "the leader's reference position (m, ENU)"),
        "vehicles": {"type": "array", "description": "in the scenario's order (skein.run metadata: sysids)",
                     "items": _VEHICLE_STEP}}, "One control period of the whole formation.", title=SCHEMA_STEP),
    "foxglove.FrameTransform": _obj({
        "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": _VEC3, "rotation": _QUAT}, "A transform between two reference frames in 3D space",
        title="foxglove.FrameTransform"),
    "foxglove.PoseInFrame": _obj({
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "pose": _obj({"position": _VEC3, "orientation": _QUAT}, title="foxglove.Pose")},
        "A timestamped pose for an object or reference frame in 3D space", title="foxglove.PoseInFrame"),
    "foxglove.Log": _obj({
        "timestamp": _TIME,
        "level": {"title": "foxglove.LogLevel", "oneOf": [{"title": t, "const": i} for i, t in enumerate(
            ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
        "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0}}, "A log message", title="foxglove.Log"),
}


def _ns(t_s: float) -> int:
    return max(round(t_s * 1e9), 0)


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def quaternions(euler: np.ndarray) -> np.ndarray:
    """(N, 3) ZYX Euler angles -> (N, 4) quaternions x, y, z, w of Rz(yaw) Ry(pitch) Rx(roll)."""
    h = 0.5 * np.asarray(euler, dtype=np.float64)
    cr, sr, cp, sp, cy, sy = np.cos(h[:, 0]), np.sin(h[:, 0]), np.cos(h[:, 1]), np.sin(h[:, 1]), np.cos(h[:, 2]), \
        np.sin(h[:, 2])
    return np.stack([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy], axis=1)


def _rotate(q: list[float], v: list[float]) -> list[float]:
    """v rotated by the unit quaternion q = (x, y, z, w): v + 2w (u x v) + 2 u x (u x v)."""
    x, y, z, w = q
    cx, cy, cz = y * v[2] - z * v[1], z * v[0] - x * v[2], x * v[1] - y * v[0]
    return [v[0] + 2 * (w * cx + y * cz - z * cy), v[1] + 2 * (w * cy + z * cx - x * cz),
            v[2] + 2 * (w * cz + x * cy - y * cx)]


def _pose(position: list[float], q: list[float]) -> dict:
    return {"position": {"x": position[0], "y": position[1], "z": position[2]},
            "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}


def _skein_version() -> str:
    try:
        return version("skein")
    except PackageNotFoundError:
        return "unknown"


# Writer. -------------------------------------------------------------------------------------------

def run_metadata(scenario: Scenario, estimation: bool, command: str, duration_s: float | None = None,
                 extra: dict[str, str] | None = None) -> dict[str, str]:
    """The `skein.run` record: the scenario (its TOML text) and what the run was, as MCAP's strings."""
    vs = scenario.vehicles
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "command": command, "scenario": scenario.name,
        "scenario_toml": scenario.source, "estimation": json.dumps(bool(estimation)), "frame": scenario.frame,
        "feedforward": json.dumps(bool(getattr(scenario, "feedforward", False))),
        "metrics_from_s": repr(float(scenario.metrics_from_s)), "sysids": json.dumps([v.sysid for v in vs]),
        "roles": json.dumps([v.role for v in vs]), "leader": str(scenario.leader_index),
        "control_period_s": repr(float(scenario.control_period_s)),
        "physics_dt_s": repr(float(scenario.physics_dt_s)), "seed": str(scenario.seed),
        "duration_s": repr(float(scenario.duration_s if duration_s is None else duration_s)),
        "world_frame": "ENU", "started_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        **(extra or {}),
    }


def open_log(path: str | Path, scenario: Scenario, estimation: bool, command: str, duration_s: float | None = None,
             **options: Any) -> McapLogger:
    """The run's log (a StepSink); `options` go to McapLogger (viz_every, flush_every_s, flush_wall_s, compression)."""
    return McapLogger(path, run_metadata(scenario, estimation, command, duration_s), **options)


class McapLogger:
    """A `StepSink` that streams a run into one MCAP file. Use it as a context manager: leaving the
    block on an exception notes the error as an event and still closes the file properly, with the
    error as the run's status.

    Its writes are `interrupts.whole`: with `interrupts.handler` for SIGINT and SIGTERM (`fly` and
    `simulate` install it), an interrupt waits for the write in progress, which would otherwise lose
    the chunk being closed (its steps gone, the file still closed properly)."""

    def __init__(self, path: str | Path, meta: dict[str, str], viz_every: int = 10, flush_every_s: float = 0.5,
                 compression: CompressionType = CompressionType.ZSTD, flush_wall_s: float = 0.5) -> None:
        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 (closed by finish)
        except OSError as exc:
            raise LogError(f"{self.path}: cannot write the log: {exc.strerror or exc}") from None
        sysids, roles = json.loads(meta["sysids"]), json.loads(meta["roles"])
        self.viz_every = max(int(viz_every), 1)
        self._flush_every = max(round(flush_every_s / float(meta["control_period_s"])), 1)
        self._last_flush = 0
        self._flush_wall = float(flush_wall_s)
        self._open_since: float | None = None
        """Wall time (monotonic) of the oldest message not yet in a closed chunk; None when all are."""
        self._steps = 0
        self.last_t_s = 0.0
        self.closed = False
        w = self._writer = Writer(self._file, chunk_size=CHUNK_SIZE, compression=compression)
        w.start(profile="", library=f"skein {_skein_version()}; {LIBRARY_IDENTIFIER}")
        w.add_metadata(META_RUN, {**meta, "viz_every": str(self.viz_every)})
        ids = {name: w.register_schema(name, "jsonschema", json.dumps(s).encode()) for name, s in SCHEMAS.items()}
        pose = ids["foxglove.PoseInFrame"]
        self._ch_step = w.register_channel(TOPIC_STEP, "json", ids[SCHEMA_STEP])
        self._ch_pose = [w.register_channel(f"{vehicle_topic(s)}/pose", "json", pose) for s in sysids]
        self._ch_target = {i: w.register_channel(f"{vehicle_topic(s)}/target", "json", pose)
                           for i, (s, role) in enumerate(zip(sysids, roles, strict=True)) if role != "leader"}
        self._ch_tf = w.register_channel(TOPIC_TF, "json", ids["foxglove.FrameTransform"])
        self._ch_ref = w.register_channel(TOPIC_REF_POSE, "json", pose)
        self._ch_events = w.register_channel(TOPIC_EVENTS, "json", ids["foxglove.Log"])
        self._file.flush()  # the run's metadata is on disk before the first step

    # StepSink.
    @whole
    def step(self, rec: FlightRecord, k: int) -> None:
        t = float(rec.t_s[k])
        ns = _ns(t)
        meas, cmd = rec.meas[k].tolist(), rec.cmd[k].tolist()
        xi1, xi2, f_bar = rec.xi1[k].tolist(), rec.xi2[k].tolist(), rec.f_bar[k].tolist()
        acc, wind = rec.true_accel[k].tolist(), rec.wind_enu[k].tolist()
        off, v_d, sin_d = rec.offsets[k].tolist(), rec.v_d[k].tolist(), rec.sin_d[k].tolist()
        err = rec.error[k].tolist()
        sat, rest = rec.saturated[k].tolist(), rec.resting[k].tolist()
        vehicles = []
        for i, sysid in enumerate(rec.sysids):
            m, c = meas[i], cmd[i]
            ref = {"v_d": v_d[i], "sin_d": sin_d[i]}
            if i != rec.leader:
                ref["L_d"] = off[i]
            vehicles.append({
                "sysid": sysid,
                "telemetry": {"pos_enu": m[0:3], "vel_enu": m[3:6], "euler": m[6:9], "omega_flu": m[9:12]},
                "command": {"thrust_n": c[0], "torque_flu": c[1:4]}, "reference": ref, "error": err[i],
                "estimator": {"xi1": xi1[i], "xi2": xi2[i], "f_bar": f_bar[i]},
                "truth": {"true_accel": acc[i], "wind_enu": wind[i]}, "saturated": sat[i], "resting": rest[i]})
        # One message per period for the whole formation: mcap's per-message cost dominates otherwise.
        self._writer.add_message(self._ch_step, ns, orjson.dumps({"k": k, "t_s": t, "p_ref": rec.p_ref[k].tolist(),
                                                                  "vehicles": vehicles}), ns, k)
        if k % self.viz_every == 0:
            self._viz(rec, k, ns)
        self._steps = k + 1
        self.last_t_s = t
        if self._open_since is None:
            self._open_since = time.monotonic()
        if k + 1 - self._last_flush >= self._flush_every:
            self._flush()  # a crash from here on loses at most flush_every_s of simulated time
        else:
            self.tick()  # ... or flush_wall_s of wall time, when the run is slower than real time

    def tick(self) -> None:
        """Close the open chunk if its oldest message is `flush_wall_s` old (wall). Cheap: call it often."""
        if self._open_since is not None and time.monotonic() - self._open_since >= self._flush_wall:
            self._flush()

    @whole
    def _flush(self) -> None:
        if self.closed:
            return
        self._writer.flush()  # closes the chunk and flushes the file to the OS (what SIGKILL cannot undo)
        self._last_flush = self._steps
        self._open_since = None

    def _viz(self, rec: FlightRecord, k: int, ns: int) -> None:
        """The decimated Foxglove channels: what its 3D panel shows when it opens the file."""
        add, stamp, lead = self._writer.add_message, _stamp(ns), rec.leader
        pos = rec.meas[k, :, 0:3].tolist()
        euler = rec.meas[k, :, 6:9]
        form = euler[lead].copy()  # the formation frame: the leader's attitude, or its yaw alone
        if rec.frame == "yaw":
            form[0:2] = 0.0
        q = quaternions(np.vstack([euler, form])).tolist()
        for i, sysid in enumerate(rec.sysids):
            p, qi = pos[i], q[i]
            add(self._ch_tf, ns, orjson.dumps({
                "timestamp": stamp, "parent_frame_id": WORLD_FRAME, "child_frame_id": frame_id(sysid),
                "translation": {"x": p[0], "y": p[1], "z": p[2]},
                "rotation": {"x": qi[0], "y": qi[1], "z": qi[2], "w": qi[3]}}), ns)
            add(self._ch_pose[i], ns, orjson.dumps({"timestamp": stamp, "frame_id": WORLD_FRAME,
                                                    "pose": _pose(p, qi)}), ns)
        add(self._ch_ref, ns, orjson.dumps({"timestamp": stamp, "frame_id": WORLD_FRAME,
                                            "pose": _pose(rec.p_ref[k].tolist(), [0.0, 0.0, 0.0, 1.0])}), ns)
        qf = q[-1]
        for i, ch in self._ch_target.items():
            # L = R^T (P_L - P_F), so the desired position is P_L - R L_d.
            r = _rotate(qf, rec.offsets[k, i].tolist())
            target = [pos[lead][a] - r[a] for a in range(3)]
            add(ch, ns, orjson.dumps({"timestamp": stamp, "frame_id": WORLD_FRAME, "pose": _pose(target, qf)}), ns)

    @whole
    def event(self, t_s: float, text: str, level: int = INFO) -> None:
        if self.closed:
            return
        ns = _ns(float(t_s))
        self._writer.add_message(self._ch_events, ns, orjson.dumps({
            "timestamp": _stamp(ns), "level": int(level), "message": text, "name": "skein", "file": "", "line": 0}),
            ns)
        if self._open_since is None:
            self._open_since = time.monotonic()
        if level >= WARNING:
            self._flush()  # rare, and what one most wants to read after a crash
        else:
            self.tick()

    @whole
    def finish(self, wall_time_s: float | None = None, summary: dict | None = None, status: str = "ok") -> None:
        """Write the end record and close the file (once; later calls do nothing)."""
        if self.closed:
            return
        self._flush()  # the end record comes after every step in the file
        end = {"status": status, "steps": str(self._steps), "last_t_s": repr(self.last_t_s)}
        if wall_time_s is not None:
            end["wall_time_s"] = repr(float(wall_time_s))
        if summary is not None:
            end["summary"] = json.dumps(summary)
        self._writer.add_metadata(META_END, end)
        self._writer.finish()
        self._file.close()
        self.closed = True

    def close(self) -> None:
        self.finish(status="closed")

    def __enter__(self) -> McapLogger:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if kind is None:
            self.finish()
            return
        why = "interrupted" if issubclass(kind, KeyboardInterrupt) else f"{kind.__name__}: {exc}"
        try:
            self.event(self.last_t_s, f"run stopped: {why}", ERROR)
        finally:
            self.finish(status=f"error: {why}")


# Reader. -------------------------------------------------------------------------------------------

@dataclass
class LogContents:
    """What a log holds: the record rebuilt with every array, the scenario, the events."""

    path: Path
    record: FlightRecord
    scenario_name: str
    scenario_source: str
    """The scenario's TOML text (`gcs_formation.scenario.parse_scenario` rebuilds it)."""
    metrics_from_s: float
    command: str
    events: list[Event]
    meta: dict[str, str]
    """The `skein.run` metadata as written."""
    truncated: bool = False
    message: str = ""
    """Why the file could not be read to its end ("" when it could)."""
    status: str | None = None
    """The run's own end status ("ok", "error: ..."), None when the end record is missing."""
    wall_time_s: float | None = None
    summary: dict | None = None
    """The summary the run printed, if it wrote one."""
    channels: dict[str, str] = field(default_factory=dict)
    """topic -> schema name."""


def _bad(path: Path, problem: str) -> LogError:
    return LogError(f"{path}: {problem}")


def read_log(path: str | Path) -> LogContents:
    """Read a Skein log, as far as it goes: a cut or corrupt tail gives truncated=True and the steps
    before it. A missing file, a non-MCAP file or an MCAP file that is not a Skein log raise LogError."""
    path = Path(path)
    if not path.exists():
        raise _bad(path, "no such file")
    if path.is_dir():
        raise _bad(path, "is a directory, not a log file")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            raise _bad(path, "empty file, not an MCAP log" if not head else "not an MCAP file (bad magic bytes)")
        f.seek(0)
        schemas: dict[int, str] = {}
        topics: dict[int, tuple[str, int]] = {}
        step_ch: int | None = None
        steps: list[bytes] = []
        events_raw: list[tuple[int, bytes]] = []
        ev_ch: int | None = None
        run: dict[str, str] | None = None
        end: dict[str, str] | None = None
        truncated, message = False, ""
        it = iter(StreamReader(f, validate_crcs=True).records)
        while True:
            try:
                r = next(it)
            except StopIteration:
                break
            except Exception as exc:  # whatever the cut or damage, keep what came before it
                truncated = True
                if isinstance(exc, EndOfFile):
                    message = (f"the file ends inside a record at byte {f.tell()}: the run did not close its log "
                               "(crashed, killed or still running)")
                else:
                    message = f"damaged near byte {f.tell()} ({type(exc).__name__}: {exc})"
                message += "; read up to the last complete chunk"
                break
            if isinstance(r, Message):
                ch = r.channel_id
                if ch == step_ch:
                    steps.append(r.data)
                elif ch == ev_ch:
                    events_raw.append((r.log_time, r.data))
            elif isinstance(r, Schema):
                schemas[r.id] = r.name
            elif isinstance(r, Channel):
                topics[r.id] = (r.topic, r.schema_id)
                if r.topic == TOPIC_STEP and schemas.get(r.schema_id) == SCHEMA_STEP:
                    step_ch = r.id
                elif r.topic == TOPIC_EVENTS:
                    ev_ch = r.id
            elif isinstance(r, Metadata):
                if r.name == META_RUN:
                    run = dict(r.metadata)
                elif r.name == META_END:
                    end = dict(r.metadata)
    if run is None or run.get("format") != FORMAT:
        cut = " (and the file is cut short)" if truncated else ""
        raise _bad(path, f"an MCAP file, but not a Skein log: no '{META_RUN}' metadata{cut}")
    if run.get("format_version") != FORMAT_VERSION:
        raise _bad(path, f"Skein log format version {run.get('format_version')!r}; this reader reads "
                         f"{FORMAT_VERSION!r}")
    if not truncated and end is None:
        truncated, message = True, "the run's end record is missing"
    if end is not None and end.get("steps", "").isdigit() and int(end["steps"]) != len(steps):
        truncated = True  # never silently: the run wrote periods this file does not hold
        message = f"the run logged {end['steps']} control periods, the file holds {len(steps)}"
    try:
        rec = _rebuild(run, steps)
    except (KeyError, TypeError, ValueError, orjson.JSONDecodeError) as exc:
        raise _bad(path, f"malformed step message ({type(exc).__name__}: {exc})") from None
    events = []
    for ns, data in events_raw:
        e = orjson.loads(data)
        events.append(Event(ns / 1e9, str(e.get("message", "")), int(e.get("level", INFO))))
    summary = json.loads(end["summary"]) if end and "summary" in end else None
    wall = float(end["wall_time_s"]) if end and "wall_time_s" in end else None
    rec.events = list(events)
    rec.meta = {"command": run.get("command", ""), "scenario": run.get("scenario", "")}
    return LogContents(
        path=path, record=rec, scenario_name=run.get("scenario", ""), scenario_source=run.get("scenario_toml", ""),
        metrics_from_s=float(run.get("metrics_from_s", "3.0")), command=run.get("command", ""), events=events,
        meta=run, truncated=truncated, message=message, status=end.get("status") if end else None,
        wall_time_s=wall, summary=summary,
        channels={topic: schemas.get(sid, "") for topic, sid in topics.values()})


_COLUMNS = (("meas", 12), ("cmd", 4), ("xi1", 6), ("xi2", 6), ("f_bar", 6), ("true_accel", 6), ("wind_enu", 3),
            ("offsets", 3), ("sin_d", 2), ("v_d", 3), ("error", 3))
"""The float arrays of a vehicle's row, in the order `_rebuild` flattens them."""


def _rebuild(run: dict[str, str], steps: list[bytes]) -> FlightRecord:
    """The FlightRecord from the step messages, in file order (one per control period)."""
    sysids: list[int] = json.loads(run["sysids"])
    roles: list[str] = json.loads(run["roles"])
    leader = int(run["leader"])
    n, K = len(sysids), len(steps)
    flat: list[list] = []  # one row of every float per vehicle and period: one numpy conversion at the end
    flags: list[list[bool]] = []
    t_s: list[float] = []
    p_ref: list[list[float]] = []
    zero = [0.0, 0.0, 0.0]
    for j, data in enumerate(steps):
        d = orjson.loads(data)
        if d["k"] != j:
            raise ValueError(f"control period {j} missing (found {d['k']})")
        vs = d["vehicles"]
        if [v["sysid"] for v in vs] != sysids:
            raise ValueError(f"control period {j}: vehicles {[v['sysid'] for v in vs]}, expected {sysids}")
        t_s.append(d["t_s"])
        p_ref.append(d["p_ref"])
        for i, v in enumerate(vs):
            tel, c, est, ref, tru = v["telemetry"], v["command"], v["estimator"], v["reference"], v["truth"]
            flat.append(tel["pos_enu"] + tel["vel_enu"] + tel["euler"] + tel["omega_flu"] + [c["thrust_n"]]
                        + c["torque_flu"] + est["xi1"] + est["xi2"] + est["f_bar"] + tru["true_accel"]
                        + tru["wind_enu"] + (zero if i == leader else ref["L_d"]) + ref["sin_d"] + ref["v_d"]
                        + v["error"])
            flags.append([v["saturated"], v["resting"]])
    width = sum(w for _, w in _COLUMNS)
    values = np.array(flat, dtype=np.float64).reshape(K, n, width)  # null -> NaN
    arrays: dict[str, np.ndarray] = {}
    col = 0
    for name, w in _COLUMNS:
        arrays[name] = np.ascontiguousarray(values[:, :, col:col + w])
        col += w
    b = np.array(flags, dtype=bool).reshape(K, n, 2)
    return FlightRecord(sysids=sysids, roles=roles, leader=leader, frame=run["frame"],
                        t_s=np.array(t_s, dtype=np.float64).reshape(K),
                        p_ref=np.array(p_ref, dtype=np.float64).reshape(K, 3),
                        saturated=np.ascontiguousarray(b[:, :, 0]), resting=np.ascontiguousarray(b[:, :, 1]),
                        estimation=bool(json.loads(run["estimation"])), **arrays)
