"""The log written by a process of its own: `LogProcess`, the `StepSink` that `fly` logs through.

On the station's control loop a 21-vehicle period's log message cost about 0.5 ms (its JSON and
MCAP record), and every chunk close 30 to 60 ms of compression: in the real-time soak those made
most of the late periods (docs/reliability.md). `LogProcess` hands each row to a child process as
its raw bytes instead (one write of about 11 KB at 21 vehicles), and the child runs the same
`McapLogger`: the file holds the same messages, in the same order, as an in-process log.

The pipe carries frames, each a `<I` length (of what follows) and a kind byte:

- `H`, first: the path, the run's metadata and McapLogger's options (JSON);
- `R`: the record's layout (system ids, roles, leader, frame, estimation; JSON), before its first row;
- `S`: a row: its period (`<q`), then row k of each of `record.ARRAYS` in order, as bytes;
- `E`: an event: time (`<d`), level (`<B`), text (UTF-8);
- `F`: the end (JSON: wall time, summary, status): the child finishes the file and exits.

The child answers on its stdout, a line each: `ok` once the file is open with its metadata on disk,
`done` when it is finished, or `error: <message>` and it exits 1; the station raises that message
as the `LogError` it is, at its next write. A station that dies mid-run closes the pipe: the child
then finishes the file with an error status, so even a killed station leaves a whole log. The child
ignores SIGINT and SIGTERM (a terminal's Ctrl-C reaches the whole process group): the station says
when the log ends.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from gcs_formation.interrupts import whole
from gcs_formation.log.record import ARRAYS, ERROR, INFO, FlightRecord, row_layout
from gcs_formation.log.schemas import LogError
from gcs_formation.log.writer import McapLogger, RunLog
from sitl_plant.common.lifecycle import exit_reason

_HEAD = struct.Struct("<IB")
"""A frame's length (of the kind byte and the body) and kind."""
_PERIOD = struct.Struct("<q")
_EVENT = struct.Struct("<dB")
_PIPE_BYTES = 1 << 20
"""The pipe's capacity asked for (Linux's default limit for an unprivileged process): 90 periods of
21 vehicles."""
BACKLOG_BYTES = 64 << 20
"""What the station keeps in memory while the child catches up (about 12 s of a 21-vehicle flight
at 500 Hz); past it, a write waits for room, which slows the flight rather than lose its log."""
_START_S = 60.0
"""How long the child may take to open the file (a first start imports numpy and mcap)."""
_FINISH_S = 120.0
"""How long it may take to write what is left and close the file."""
NICE = 10
"""The child's niceness: the station and the plants, which have deadlines, come first."""


class LogProcess(RunLog):
    """A `StepSink` whose `McapLogger` runs in a child process (`python -m gcs_formation.log.offload`).
    The same arguments as McapLogger; a context manager the same way."""

    def __init__(self, path: str | Path, meta: dict[str, str], **options: Any) -> None:
        self.path = Path(path)
        self.closed = False
        self.last_t_s = 0.0
        self._rec: FlightRecord | None = None
        self._backlog = bytearray()
        self._ready = False
        opts = {k: getattr(v, "value", v) for k, v in options.items()}  # CompressionType by its name
        try:  # unbuffered (bufsize=0): select sees every line the child writes
            self._proc = subprocess.Popen([sys.executable, "-m", "gcs_formation.log.offload"], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, bufsize=0, close_fds=True)
        except OSError as exc:
            raise LogError(f"{self.path}: cannot start the log writer: {exc.strerror or exc}") from None
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._fd = self._proc.stdin.fileno()
        self._out = self._proc.stdout
        with contextlib.suppress(OSError):  # a smaller pipe only means an earlier backlog
            fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, _PIPE_BYTES)
        os.set_blocking(self._fd, False)
        self._send(b"H", json.dumps({"path": str(self.path), "meta": meta, "options": opts}).encode())

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self._proc.pid

    # StepSink.
    @whole
    def step(self, rec: FlightRecord, k: int) -> None:
        if self.closed:
            return
        if not self._ready:
            self._await("ok", _START_S)
        if rec is not self._rec:
            self._rec = rec
            self._send(b"R", json.dumps({"sysids": list(rec.sysids), "roles": list(rec.roles), "leader": rec.leader,
                                         "frame": rec.frame, "estimation": rec.estimation}).encode())
        row = [getattr(rec, name)[k].tobytes() for name in ARRAYS]
        self._send(b"S", _PERIOD.pack(rec.first_k + k) + b"".join(row))
        self.last_t_s = float(rec.t_s[k])

    @whole
    def event(self, t_s: float, text: str, level: int = INFO) -> None:
        if self.closed:
            return
        self._send(b"E", _EVENT.pack(float(t_s), int(level)) + text.encode())

    def tick(self) -> None:
        """Hand over what waits (cheap: call it often). The child closes chunks on wall time itself."""
        if self._backlog and not self.closed:
            self._drain(block=False)

    @whole
    def finish(self, wall_time_s: float | None = None, summary: dict | None = None, status: str = "ok") -> None:
        """Have the child write the end record and close the file, and wait for it (once)."""
        if self.closed:
            return
        self._send(b"F", json.dumps({"wall_time_s": wall_time_s, "summary": summary, "status": status}).encode())
        self._drain(block=True)
        self._proc.stdin.close()  # type: ignore[union-attr]
        try:
            self._await("done", _FINISH_S)
        finally:
            self.closed = True
            self._reap()

    # The pipe.
    def _send(self, kind: bytes, body: bytes) -> None:
        frame = _HEAD.pack(len(body) + 1, kind[0]) + body
        if not self._backlog:
            try:
                n = os.write(self._fd, frame)
            except BlockingIOError:
                n = 0
            except BrokenPipeError:
                self._failed()
            if n == len(frame):
                return
            frame = frame[n:]
        self._backlog += frame
        self._drain(block=len(self._backlog) > BACKLOG_BYTES)

    def _drain(self, block: bool) -> None:
        while self._backlog:
            try:
                n = os.write(self._fd, self._backlog)
            except BlockingIOError:
                if not block:
                    return
                select.select([], [self._fd], [], 1.0)
                if self._proc.poll() is not None:
                    self._failed()
                continue
            except BrokenPipeError:
                self._failed()
            del self._backlog[:n]

    def _await(self, word: str, timeout_s: float) -> None:
        """Read the child's answers up to `word`; its error, its silence or its death is a LogError."""
        deadline = time.monotonic() + timeout_s
        while True:
            line = self._line(deadline)
            if line == word:
                self._ready = True
                return
            if line != "ok":
                self.closed = True
                self._reap()
                raise LogError(self._why(line, timeout_s))

    def _line(self, deadline: float) -> str | None:
        """The child's next line ('' at its end), or None if none came by the deadline."""
        while not select.select([self._out], [], [], max(deadline - time.monotonic(), 0.0))[0]:
            if time.monotonic() >= deadline:
                return None
        return self._out.readline().decode(errors="replace").strip()

    def _why(self, line: str | None, timeout_s: float) -> str:
        if line is None:
            return f"{self.path}: cannot write the log: its writer (pid {self.pid}) did not answer in {timeout_s:g} s"
        if line.startswith("error: "):
            return line[len("error: "):]
        code = self._proc.poll()
        how = exit_reason(code) if code is not None else "still running"
        return f"{self.path}: cannot write the log: its writer (pid {self.pid}) stopped ({how})"

    def _failed(self) -> None:
        """The child is gone (its end of the pipe closed): what it said, as a LogError."""
        self.closed = True
        self._backlog.clear()
        line = self._line(time.monotonic() + 5.0)
        while line == "ok":
            line = self._line(time.monotonic() + 5.0)
        self._reap()
        raise LogError(self._why(line, 5.0))

    def _reap(self) -> None:
        with contextlib.suppress(OSError):
            self._proc.stdin.close()  # type: ignore[union-attr]
        try:
            self._proc.wait(5.0)
        except subprocess.TimeoutExpired:  # it answered, or failed to: nothing more will come
            self._proc.kill()
            self._proc.wait()
        self._out.close()


# --- the child --------------------------------------------------------------------------------------


def _row_reader(layout: dict) -> tuple[list[tuple[str, np.dtype, tuple[int, ...], int]], dict]:
    """Per array of a row, (name, dtype, shape with the row axis, bytes), and FlightRecord's other fields."""
    n = len(layout["sysids"])
    parts = []
    for name in ARRAYS:
        shape, kind = row_layout(name, n)
        dtype = np.dtype(kind)
        parts.append((name, dtype, (1, *shape), int(np.prod(shape, dtype=np.int64)) * dtype.itemsize))
    fields = {"sysids": layout["sysids"], "roles": layout["roles"], "leader": layout["leader"],
              "frame": layout["frame"], "estimation": layout["estimation"]}
    return parts, fields


def _row(body: bytes, parts: list[tuple[str, np.dtype, tuple[int, ...], int]], fields: dict) -> FlightRecord:
    """A one-row FlightRecord of an `S` frame (its row 0 is the flight's period `first_k`)."""
    (period,) = _PERIOD.unpack_from(body)
    at, arrays = _PERIOD.size, {}
    for name, dtype, shape, size in parts:
        arrays[name] = np.frombuffer(body, dtype, size // dtype.itemsize, at).reshape(shape)
        at += size
    if at != len(body):
        raise ValueError(f"a row of {len(body)} bytes, not {at}")
    return FlightRecord(**fields, **arrays, first_k=period)


def _frames(fd: int, idle: float, on_idle: Any) -> Any:
    """(kind, body) of each frame from fd, to its end; on_idle() whenever nothing came for `idle` s."""
    buf = bytearray()
    at = 0
    while True:
        if not select.select([fd], [], [], idle)[0]:
            on_idle()
            continue
        data = os.read(fd, 1 << 20)
        if not data:
            if at < len(buf):
                raise ValueError(f"the pipe ended inside a frame ({len(buf) - at} bytes)")
            return
        buf += data
        while len(buf) - at >= _HEAD.size:
            size, kind = _HEAD.unpack_from(buf, at)
            if len(buf) - at < 4 + size:
                break
            yield chr(kind), bytes(buf[at + _HEAD.size:at + 4 + size])
            at += 4 + size
        del buf[:at]
        at = 0


def serve(fd: int, answer: Any) -> int:
    """The child's loop: the frames from fd into one McapLogger; answers by `answer(line)`."""
    held: list[McapLogger] = []  # the log, once the head frame has opened it
    parts: list = []
    fields: dict = {}
    path = "the log"

    def idle() -> None:
        for logger in held:
            logger.tick()  # a chunk still closes on wall time while the station is quiet

    try:
        for kind, body in _frames(fd, 0.1, idle):
            if kind == "S":
                held[0].step(_row(body, parts, fields), 0)
            elif kind == "E":
                t_s, level = _EVENT.unpack_from(body)
                held[0].event(t_s, body[_EVENT.size:].decode(), level)
            elif kind == "H":
                head = json.loads(body)
                path = head["path"]
                held.append(McapLogger(path, head["meta"], **_options(head["options"])))
                answer("ok")
            elif kind == "R":
                parts, fields = _row_reader(json.loads(body))
            elif kind == "F":
                end = json.loads(body)
                held[0].finish(end["wall_time_s"], end["summary"], end["status"])
                answer("done")
                return 0
            else:
                raise ValueError(f"a frame of unknown kind {kind!r}")
    except LogError as exc:
        answer(f"error: {exc}")
        return 1
    except Exception as exc:  # a bug here must not lose the log silently: the station says it
        answer(f"error: {path}: cannot write the log: its writer failed: {type(exc).__name__}: {exc}")
        for logger in held:
            with contextlib.suppress(Exception):
                logger.finish(status=f"error: the log writer failed: {type(exc).__name__}")
        return 1
    for logger in held:  # the station is gone without a word: the file is still finished
        logger.event(logger.last_t_s, "run stopped: the station stopped writing the log (its pipe closed)", ERROR)
        logger.finish(status="error: the station stopped writing the log")
    return 0


def _options(opts: dict) -> dict:
    from mcap.writer import CompressionType

    return {k: CompressionType(v) if k == "compression" else v for k, v in opts.items()}


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with contextlib.suppress(OSError):  # behind the control loops: it only has to keep up on average
        os.nice(NICE)
    out = sys.stdout

    def answer(line: str) -> None:
        with contextlib.suppress(OSError):  # a station that is gone hears nothing
            out.write(line + "\n")
            out.flush()

    return serve(sys.stdin.buffer.fileno(), answer)


if __name__ == "__main__":
    sys.exit(main())
