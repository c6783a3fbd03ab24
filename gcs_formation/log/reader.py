"""The MCAP log reader: a run's `FlightRecord`, events and metadata from its log alone, with a clear
error (`LogError`) for a missing, truncated or corrupt file."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from gcs_formation.log.record import INFO, Event, FlightRecord
from gcs_formation.log.schemas import (
    FORMAT,
    FORMAT_VERSION,
    MCAP_MAGIC,
    META_END,
    META_RUN,
    SCHEMA_STEP,
    TOPIC_EVENTS,
    TOPIC_STEP,
    LogError,
    run_checksum_ok,
)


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
    if not run_checksum_ok(run):
        raise _bad(path, f"the '{META_RUN}' metadata is damaged (its checksum does not match)")
    if not truncated and end is None:
        truncated, message = True, "the run's end record is missing"
    try:
        rec, gap = _rebuild(run, steps)
    except (KeyError, TypeError, ValueError, orjson.JSONDecodeError) as exc:
        raise _bad(path, f"malformed step message ({type(exc).__name__}: {exc})") from None
    if gap is not None:  # a damaged chunk the stream reader skipped whole: keep the periods before it
        truncated = True
        message = (f"damaged: control period {len(rec.t_s)} is missing (the next one in the file is {gap}); "
                   "read up to it")
    elif end is not None and end.get("steps", "").isdigit() and int(end["steps"]) != len(steps):
        truncated = True  # never silently: the run wrote periods this file does not hold
        message = f"the run logged {end['steps']} control periods, the file holds {len(steps)}"
    elif end is not None and end.get("events", "").isdigit() and int(end["events"]) != len(events_raw):
        truncated = True  # nor events (logs before the count have none to compare)
        message = f"the run logged {end['events']} events, the file holds {len(events_raw)}"
    events = []
    try:
        epoch_ns = int(run.get("start_time_ns", "0"))  # logs before it: simulated time from 0
    except ValueError:
        raise _bad(path, f"malformed start_time_ns {run.get('start_time_ns')!r:.40}") from None
    for ns, data in events_raw:
        e = orjson.loads(data)
        events.append(Event((ns - epoch_ns) / 1e9, str(e.get("message", "")), int(e.get("level", INFO))))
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
            ("offsets", 3), ("sin_d", 2), ("v_d", 3), ("error", 3), ("true_state", 12))
"""The float arrays of a vehicle's row, in the order `_rebuild` flattens them."""


def _rebuild(run: dict[str, str], steps: list[bytes]) -> tuple[FlightRecord, int | None]:
    """The FlightRecord from the step messages, in file order (one per control period), up to the first
    missing period; with the period found in its place (None when none is missing)."""
    sysids: list[int] = json.loads(run["sysids"])
    roles: list[str] = json.loads(run["roles"])
    leader = int(run["leader"])
    n = len(sysids)
    flat: list[list] = []  # one row of every float per vehicle and period: one numpy conversion at the end
    flags: list[list[bool]] = []
    t_s: list[float] = []
    p_ref: list[list[float]] = []
    zero = [0.0, 0.0, 0.0]
    nan12 = [None] * 12  # no true state beside the telemetry: NaN, as the record that wrote it
    gap: int | None = None
    for j, data in enumerate(steps):
        d = orjson.loads(data)
        if d["k"] != j:
            gap = int(d["k"])
            break
        vs = d["vehicles"]
        if [v["sysid"] for v in vs] != sysids:
            raise ValueError(f"control period {j}: vehicles {[v['sysid'] for v in vs]}, expected {sysids}")
        t_s.append(d["t_s"])
        p_ref.append(d["p_ref"])
        for i, v in enumerate(vs):
            tel, c, est, ref, tru = v["telemetry"], v["command"], v["estimator"], v["reference"], v["truth"]
            measured = tel["pos_enu"] + tel["vel_enu"] + tel["euler"] + tel["omega_flu"]
            flat.append(measured + [c["thrust_n"]]
                        + c["torque_flu"] + est["xi1"] + est["xi2"] + est["f_bar"] + tru["true_accel"]
                        + tru["wind_enu"] + (zero if i == leader else ref["L_d"]) + ref["sin_d"] + ref["v_d"]
                        + v["error"] + tru.get("state", nan12))
            flags.append([v["saturated"], v["resting"]])
    K = len(t_s)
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
                        estimation=bool(json.loads(run["estimation"])), **arrays), gap
