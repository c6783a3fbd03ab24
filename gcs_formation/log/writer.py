"""The MCAP log writer: one file per run, written as the run goes (`McapLogger`, a `StepSink`)."""

from __future__ import annotations

import contextlib
import datetime as _dt
import functools
import json
import time
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import Any, Concatenate, ParamSpec, Self, TypeVar

import numpy as np
import orjson
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from gcs_formation.interrupts import whole
from gcs_formation.log.record import ERROR, INFO, WARNING, FlightRecord
from gcs_formation.log.schemas import (
    CHUNK_SIZE,
    FORMAT,
    FORMAT_VERSION,
    META_END,
    META_RUN,
    SCHEMA_STEP,
    SCHEMAS,
    TOPIC_EVENTS,
    TOPIC_REF_POSE,
    TOPIC_STEP,
    TOPIC_TF,
    WORLD_FRAME,
    LogError,
    frame_id,
    quaternions,
    vehicle_topic,
    with_run_checksum,
)
from gcs_formation.scenario.model import Scenario


def _ns(t_s: float, epoch_ns: int = 0) -> int:
    """MCAP time of simulated time t_s: the run's real start (epoch_ns) plus t_s, so that viewers show
    when the run flew, not 1970."""
    return epoch_ns + max(round(t_s * 1e9), 0)


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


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


def run_metadata(scenario: Scenario, estimation: bool, command: str, duration_s: float | None = None,
                 extra: dict[str, str] | None = None) -> dict[str, str]:
    """The `skein.run` record: the scenario (its TOML text) and what the run was, as MCAP's strings."""
    vs = scenario.vehicles
    start_ns = time.time_ns()
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "command": command, "scenario": scenario.name,
        "scenario_toml": scenario.source, "estimation": json.dumps(bool(estimation)), "frame": scenario.frame,
        "feedforward": json.dumps(bool(getattr(scenario, "feedforward", False))),
        "metrics_from_s": repr(float(scenario.metrics_from_s)), "sysids": json.dumps([v.sysid for v in vs]),
        "roles": json.dumps([v.role for v in vs]), "leader": str(scenario.leader_index),
        "control_period_s": repr(float(scenario.control_period_s)),
        "physics_dt_s": repr(float(scenario.physics_dt_s)), "seed": str(scenario.seed),
        "duration_s": repr(float(scenario.duration_s if duration_s is None else duration_s)),
        "world_frame": "ENU", "started_utc": _dt.datetime.fromtimestamp(start_ns / 1e9, _dt.UTC).isoformat(
            timespec="seconds"),
        "start_time_ns": str(start_ns),
        **(extra or {}),
    }


def open_log(path: str | Path, scenario: Scenario, estimation: bool, command: str, duration_s: float | None = None,
             writer: Callable[..., RunLog] | None = None, **options: Any) -> RunLog:
    """The run's log (a StepSink): a McapLogger, or what `writer` makes of the same arguments (e.g.
    `offload.LogProcess`); `options` go to McapLogger (viz_every, flush_every_s, flush_wall_s, compression)."""
    return (writer or McapLogger)(path, run_metadata(scenario, estimation, command, duration_s), **options)


P = ParamSpec("P")
R = TypeVar("R")


def _on_disk(method: Callable[Concatenate[McapLogger, P], R]) -> Callable[Concatenate[McapLogger, P], R]:
    """A write the disk refuses (full, gone) is a LogError naming the file, and the logger closes: the
    run stops on it instead of flying on without its log, and later calls do nothing."""

    @functools.wraps(method)
    def call(self: McapLogger, *args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return method(self, *args, **kwargs)
        except OSError as exc:
            self.closed = True
            with contextlib.suppress(OSError):  # the buffer's own flush fails as the write did
                self._file.close()
            raise LogError(f"{self.path}: cannot write the log: {exc.strerror or exc}") from None

    return call


class RunLog:
    """What a run's log does as a context manager (`McapLogger`, `offload.LogProcess`): leaving the
    block on an exception notes the error as an event and still closes the file properly, with the
    error as the run's status. A subclass has `event`, `finish` and `last_t_s`."""

    last_t_s: float

    def event(self, t_s: float, text: str, level: int = INFO) -> None:
        raise NotImplementedError

    def finish(self, wall_time_s: float | None = None, summary: dict | None = None, status: str = "ok") -> None:
        raise NotImplementedError

    def close(self) -> None:
        self.finish(status="closed")

    def __enter__(self) -> Self:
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


class McapLogger(RunLog):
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
        self._events = 0
        """Events written (the end record has the count: the reader notices one lost)."""
        self._epoch_ns = int(meta.get("start_time_ns", 0))
        """MCAP log and publish times are this (the run's real start, ns since 1970) plus simulated time."""
        self.last_t_s = 0.0
        self.closed = False
        w = self._writer = Writer(self._file, chunk_size=CHUNK_SIZE, compression=compression)
        w.start(profile="", library=f"skein {_skein_version()}; {LIBRARY_IDENTIFIER}")
        w.add_metadata(META_RUN, with_run_checksum({**meta, "viz_every": str(self.viz_every)}))
        ids = {name: w.register_schema(name, "jsonschema", json.dumps(s).encode()) for name, s in SCHEMAS.items()}
        pose = ids["foxglove.PoseInFrame"]
        self._ch_step = w.register_channel(TOPIC_STEP, "json", ids[SCHEMA_STEP])
        self._ch_pose = [w.register_channel(f"{vehicle_topic(s)}/pose", "json", pose) for s in sysids]
        self._ch_target = {i: w.register_channel(f"{vehicle_topic(s)}/target", "json", pose)
                           for i, (s, role) in enumerate(zip(sysids, roles, strict=True)) if role != "leader"}
        self._ch_tf = w.register_channel(TOPIC_TF, "json", ids["foxglove.FrameTransform"])
        self._ch_ref = w.register_channel(TOPIC_REF_POSE, "json", pose)
        self._ch_events = w.register_channel(TOPIC_EVENTS, "json", ids["foxglove.Log"])
        self._head()  # the run's metadata is on disk before the first step

    @_on_disk
    def _head(self) -> None:
        self._file.flush()

    # StepSink.
    @whole
    @_on_disk
    def step(self, rec: FlightRecord, k: int) -> None:
        t = float(rec.t_s[k])
        ns = _ns(t, self._epoch_ns)
        meas, cmd = rec.meas[k].tolist(), rec.cmd[k].tolist()
        xi1, xi2, f_bar = rec.xi1[k].tolist(), rec.xi2[k].tolist(), rec.f_bar[k].tolist()
        acc, wind = rec.true_accel[k].tolist(), rec.wind_enu[k].tolist()
        off, v_d, sin_d = rec.offsets[k].tolist(), rec.v_d[k].tolist(), rec.sin_d[k].tolist()
        err = rec.error[k].tolist()
        sat, rest = rec.saturated[k].tolist(), rec.resting[k].tolist()
        # The true state only where a sensor model stood between (absent: the telemetry is the state).
        sensed = np.isfinite(rec.true_state[k, :, 0])
        true_state = rec.true_state[k].tolist() if sensed.any() else None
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
            if true_state is not None and sensed[i]:
                vehicles[-1]["truth"]["state"] = true_state[i]
        # One message per period for the whole formation: mcap's per-message cost dominates otherwise.
        period = rec.first_k + k  # the flight's period: row k of a window is period first_k + k
        self._writer.add_message(self._ch_step, ns, orjson.dumps({"k": period, "t_s": t, "p_ref": rec.p_ref[k].tolist(),
                                                                  "vehicles": vehicles}), ns, period)
        if period % self.viz_every == 0:
            self._viz(rec, k, ns)
        self._steps = period + 1
        self.last_t_s = t
        if self._open_since is None:
            self._open_since = time.monotonic()
        if period + 1 - self._last_flush >= self._flush_every:
            self._flush()  # a crash from here on loses at most flush_every_s of simulated time
        else:
            self.tick()  # ... or flush_wall_s of wall time, when the run is slower than real time

    def tick(self) -> None:
        """Close the open chunk if its oldest message is `flush_wall_s` old (wall). Cheap: call it often."""
        if self._open_since is not None and time.monotonic() - self._open_since >= self._flush_wall:
            self._flush()

    @whole
    @_on_disk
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
    @_on_disk
    def event(self, t_s: float, text: str, level: int = INFO) -> None:
        if self.closed:
            return
        ns = _ns(float(t_s), self._epoch_ns)
        self._writer.add_message(self._ch_events, ns, orjson.dumps({
            "timestamp": _stamp(ns), "level": int(level), "message": text, "name": "skein", "file": "", "line": 0}),
            ns)
        self._events += 1
        if self._open_since is None:
            self._open_since = time.monotonic()
        if level >= WARNING:
            self._flush()  # rare, and what one most wants to read after a crash
        else:
            self.tick()

    @whole
    @_on_disk
    def finish(self, wall_time_s: float | None = None, summary: dict | None = None, status: str = "ok") -> None:
        """Write the end record and close the file (once; later calls do nothing)."""
        if self.closed:
            return
        self._flush()  # the end record comes after every step in the file
        end = {"status": status, "steps": str(self._steps), "events": str(self._events),
               "last_t_s": repr(self.last_t_s)}
        if wall_time_s is not None:
            end["wall_time_s"] = repr(float(wall_time_s))
        if summary is not None:
            end["summary"] = json.dumps(summary)
        self._writer.add_metadata(META_END, end)
        self._writer.finish()
        self._file.close()
        self.closed = True

