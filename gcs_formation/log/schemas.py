"""The MCAP log's format: its topics, the JSON schemas of its messages (foxglove-compatible where a
viewer has one), and the conversions shared by the writer and the reader.

MCAP run logs: one file per run, written as the run goes, enough to review it without the processes.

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

import json
import zlib
from typing import Any

import numpy as np

FORMAT = "skein-log"

FORMAT_VERSION = "1"

META_RUN = "skein.run"

META_END = "skein.end"

RUN_CHECKSUM = "crc32"
"""The `skein.run` key holding a CRC-32 of its other keys and values: MCAP gives metadata no CRC, and
damage there (the scenario, the system ids) would otherwise read back silently."""

SCHEMA_STEP = "skein.Step"

TOPIC_STEP = "/skein/step"

TOPIC_EVENTS = "/skein/events"

TOPIC_TF = "/tf"

TOPIC_REF_POSE = "/skein/reference/pose"

WORLD_FRAME = "world"

CHUNK_SIZE = 4 << 20
"""Bytes of uncompressed messages per chunk at most; the time-based flush usually closes it first."""

MCAP_MAGIC = b"\x89MCAP0\r\n"


def run_checksum(meta: dict[str, str]) -> str:
    """The CRC-32 (8 hex digits) of a `skein.run` record's keys and values, its own key left out."""
    body = json.dumps({k: v for k, v in meta.items() if k != RUN_CHECKSUM}, sort_keys=True, ensure_ascii=False)
    return f"{zlib.crc32(body.encode('utf-8', 'surrogatepass')):08x}"


def with_run_checksum(meta: dict[str, str]) -> dict[str, str]:
    """`meta` with its checksum added: what the writer records."""
    return {**meta, RUN_CHECKSUM: run_checksum(meta)}


def run_checksum_ok(meta: dict[str, str]) -> bool:
    """Whether a `skein.run` record is intact; True for logs written before the checksum existed."""
    return RUN_CHECKSUM not in meta or meta[RUN_CHECKSUM] == run_checksum(meta)


class LogError(Exception):
    """A log that cannot be written or read; the message is one line naming the file."""


def vehicle_topic(sysid: int) -> str:
    return f"/skein/vehicle/{sysid}"


def frame_id(sysid: int) -> str:
    return f"vehicle_{sysid}"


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
                   "wind_enu": _vec(3, "m/s"),
                   "state": _vec(12, "the true state in the telemetry's layout, where a sensor model stood "
                                     "between (absent: the telemetry is the state)")},
                  "what the plant knows and the controller does not", required=["true_accel", "wind_enu"]),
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


def quaternions(euler: np.ndarray) -> np.ndarray:
    """(N, 3) ZYX Euler angles -> (N, 4) quaternions x, y, z, w of Rz(yaw) Ry(pitch) Rx(roll)."""
    h = 0.5 * np.asarray(euler, dtype=np.float64)
    cr, sr, cp, sp, cy, sy = np.cos(h[:, 0]), np.sin(h[:, 0]), np.cos(h[:, 1]), np.sin(h[:, 1]), np.cos(h[:, 2]), \
        np.sin(h[:, 2])
    return np.stack([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy], axis=1)
