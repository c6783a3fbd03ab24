"""MCAP run logs: exact round trip, metadata and events, Foxglove channels, chunking, truncation, errors."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from gcs_formation.log.reader import read_log
from gcs_formation.log.record import ARRAYS, WARNING, FlightRecord, Recorder
from gcs_formation.log.schemas import (
    META_END,
    META_RUN,
    SCHEMA_STEP,
    TOPIC_EVENTS,
    TOPIC_STEP,
    TOPIC_TF,
    LogError,
    quaternions,
)
from gcs_formation.log.writer import McapLogger, open_log, run_metadata
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate
from mavlink_dialect.frames import rotation_body_to_world

DURATION = 4.0


class Probe:
    """A sink in front of the logger that reads the file while the run is still going."""

    def __init__(self, logger: McapLogger, at_k: int) -> None:
        self.logger, self.at_k, self.seen = logger, at_k, None

    def step(self, rec: FlightRecord, k: int) -> None:
        self.logger.step(rec, k)
        if k == self.at_k:
            self.seen = read_log(self.logger.path)

    def event(self, t_s: float, text: str, level: int = 2) -> None:
        self.logger.event(t_s, text, level)

    def close(self) -> None:
        self.logger.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    s = load_scenario("paper")
    path = tmp_path_factory.mktemp("log") / "paper.mcap"
    with McapLogger(path, run_metadata(s, True, "simulate", duration_s=DURATION)) as logger:
        probe = Probe(logger, at_k=600)
        rec, wall = simulate(s, True, duration_s=DURATION, sink=probe)
        logger.event(rec.t_s[-1], "a warning for the test", WARNING)
        logger.finish(wall, {"scenario": s.name})
    return s, rec, path, probe.seen


def assert_same_record(a: FlightRecord, b: FlightRecord, upto: int | None = None) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        if upto is not None:
            x = x[:upto]
        assert x.shape == y.shape, name
        assert x.dtype == y.dtype, name
        assert np.array_equal(x, y, equal_nan=True), name  # exactly: not to a tolerance
    assert (a.sysids, a.roles, a.leader, a.frame, a.estimation) == (b.sysids, b.roles, b.leader, b.frame,
                                                                     b.estimation)


def test_every_array_round_trips_exactly(run):
    _, rec, path, _ = run
    log = read_log(path)
    assert not log.truncated and log.message == "" and log.status == "ok"
    assert len(log.record.t_s) == round(DURATION / 0.002) + 1
    assert_same_record(rec, log.record)
    # The run really flew: an all-zero record would also "round-trip".
    assert log.record.meas[-1, log.record.leader, 2] > 0.9
    assert np.isfinite(log.record.true_accel).all() and np.abs(log.record.xi2).max() > 0.1


def test_metadata_and_events(run):
    s, rec, path, _ = run
    log = read_log(path)
    assert log.scenario_source == s.source and "[[vehicles]]" in log.scenario_source
    assert log.scenario_name == "paper" and log.command == "simulate"
    assert log.metrics_from_s == s.metrics_from_s
    assert log.meta["frame"] == "full" and json.loads(log.meta["estimation"]) is True
    assert json.loads(log.meta["sysids"]) == [1, 2, 3]
    assert json.loads(log.meta["roles"]) == ["leader", "follower", "follower"]
    assert log.meta["leader"] == "0" and float(log.meta["duration_s"]) == DURATION
    assert log.summary == {"scenario": "paper"} and log.wall_time_s is not None and log.wall_time_s > 0
    texts = [e.text for e in log.events]
    # Every event the recorder noted (start, lift-offs) is in the log, in order, at its time.
    assert [(e.text, e.level) for e in rec.events] == [(e.text, e.level) for e in log.events[:len(rec.events)]]
    assert all(abs(a.t_s - b.t_s) < 1e-9 for a, b in zip(rec.events, log.events, strict=False))
    assert sum("lift-off" in t for t in texts) == 3
    assert log.events[-1].text == "a warning for the test" and log.events[-1].level == WARNING


def test_foxglove_channels_schemas_chunks_compression(run):
    _, rec, path, _ = run
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {sid: sc for sid, sc in summary.schemas.items()}
        by_topic = {ch.topic: (schemas[ch.schema_id], ch) for ch in summary.channels.values()}
        assert by_topic[TOPIC_STEP][0].name == SCHEMA_STEP
        assert by_topic[TOPIC_TF][0].name == "foxglove.FrameTransform"
        assert by_topic[TOPIC_EVENTS][0].name == "foxglove.Log"
        for sysid in (1, 2, 3):
            assert by_topic[f"/skein/vehicle/{sysid}/pose"][0].name == "foxglove.PoseInFrame"
        assert by_topic["/skein/reference/pose"][0].name == "foxglove.PoseInFrame"
        for sc, ch in by_topic.values():
            assert sc.encoding == "jsonschema" and ch.message_encoding == "json"
            assert json.loads(sc.data)["type"] == "object"
        # Chunked (closed every 0.5 s of simulated time), zstd-compressed, and it does compress.
        chunks = summary.chunk_indexes
        assert len(chunks) >= DURATION / 0.5
        assert {c.compression for c in chunks} == {"zstd"}
        assert sum(c.compressed_size for c in chunks) < 0.6 * sum(c.uncompressed_size for c in chunks)
        assert [m.name for m in reader.iter_metadata()] == [META_RUN, META_END]
        first: dict[str, dict] = {}
        counts: dict[str, int] = {}
        for sc, ch, msg in reader.iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            first.setdefault(ch.topic, {"schema": json.loads(sc.data), "msg": orjson.loads(msg.data),
                                        "t": msg.log_time})
    n = len(rec.t_s)
    assert counts[TOPIC_STEP] == n
    assert counts[TOPIC_TF] == 3 * len(range(0, n, 10))  # decimated: every 10th period, one per vehicle
    for topic, item in first.items():
        _check_required(item["schema"], item["msg"], topic)
    tf = first[TOPIC_TF]["msg"]
    assert tf["parent_frame_id"] == "world" and tf["child_frame_id"] == "vehicle_1"
    assert tf["translation"] == dict(zip("xyz", rec.meas[0, 0, 0:3].tolist(), strict=True))


def _check_required(schema: dict, value: object, where: str) -> None:
    """Every field a schema requires is there, with the declared type, all the way down."""
    kind = schema.get("type")
    if kind == "object":
        assert isinstance(value, dict), where
        for key in schema.get("required", []):
            assert key in value, f"{where}.{key} missing"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                _check_required(sub, value[key], f"{where}.{key}")
    elif kind == "array":
        assert isinstance(value, list), where
        if "minItems" in schema:
            assert schema["minItems"] <= len(value) <= schema["maxItems"], where
        for i, item in enumerate(value):
            _check_required(schema["items"], item, f"{where}[{i}]")
    elif kind == "number":
        assert isinstance(value, int | float) and not isinstance(value, bool), where
    elif kind == "integer":
        assert isinstance(value, int) and not isinstance(value, bool), where
    elif kind == "string":
        assert isinstance(value, str), where
    elif kind == "boolean":
        assert isinstance(value, bool), where


def test_quaternions_match_the_project_rotation():
    rng = np.random.default_rng(3)
    euler = rng.uniform(-3, 3, (50, 3))
    q = quaternions(euler)
    x, y, z, w = q.T
    R = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                  np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                  np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)
    np.testing.assert_allclose(R, rotation_body_to_world(euler[:, 0], euler[:, 1], euler[:, 2]), atol=1e-12)


def test_the_log_is_readable_while_the_run_goes(run):
    _, rec, _, seen = run
    # Read at period 600 (1.2 s): a chunk closes at most 0.5 s of simulated time (250 periods) after
    # the one before, which may have closed on wall time (a loaded machine), so at least 350 periods
    # must already be on disk.
    assert seen is not None and seen.truncated and seen.status is None
    assert 600 - 250 <= len(seen.record.t_s) <= 601
    assert_same_record(rec, seen.record, upto=len(seen.record.t_s))


def test_a_cut_file_reads_up_to_its_last_complete_chunk(run, tmp_path):
    _, rec, path, _ = run
    data = path.read_bytes()
    full = len(rec.t_s)
    previous = 0
    for frac in (0.3, 0.5, 0.8):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[:int(len(data) * frac)])
        log = read_log(cut)
        K = len(log.record.t_s)
        assert log.truncated and log.message and log.status is None
        assert previous < K < full
        previous = K
        assert_same_record(rec, log.record, upto=K)  # consistent: every array has the same K periods
        assert log.scenario_name == "paper"
    # Damage (not a cut) in the middle of the chunk at the file's middle: also read up to that chunk.
    # (Found by walking the records: where chunks close depends on wall time, so the file's middle
    # byte may fall in a message index, which holds no data.)
    mid = len(data) // 2
    start, _, length = [r for r in _records(data) if r[1] == CHUNK and r[0] <= mid][-1]
    log = _damaged(data, start + 9 + length // 2, tmp_path)
    assert log.truncated and 0 < len(log.record.t_s) < full
    assert_same_record(rec, log.record, upto=len(log.record.t_s))


CHUNK, MESSAGE_INDEX = 0x06, 0x07


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, body length) of every top-level MCAP record: magic, then opcode u8, length u64."""
    out, pos = [], 8
    while pos < len(data) - 8:
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        out.append((pos, data[pos], length))
        pos += 9 + length
    return out


def _damaged(data: bytes, at: int, tmp_path: Path):
    """read_log of `data` with 64 zero bytes at `at`: its LogContents, or the LogError it raised."""
    bad = bytearray(data)
    bad[at:at + 64] = bytes(64)
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(bad))
    try:
        return read_log(path)
    except LogError as exc:
        return exc


def test_damage_anywhere_reads_a_true_prefix_or_one_clear_error(run, tmp_path):
    """64 zero bytes at the start, in the header fields and in the middle of one record of each kind (and of
    the first, middle and last chunk): never a traceback or a wrong number. Damage in data reads up to the
    damaged chunk and says so; damage in the run's metadata is a one-line error; damage in an index or
    the summary, which the reader does not use, loses nothing."""
    _, rec, path, _ = run
    data = path.read_bytes()
    full = len(rec.t_s)
    records = _records(data)
    chunks = [r for r in records if r[1] == CHUNK]
    with open(path, "rb") as f:  # which chunks hold steps (where chunks close depends on wall time)
        summary = make_reader(f).get_summary()
    topic_of = {c.id: c.topic for c in summary.channels.values()}
    held = {c.chunk_start_offset: {topic_of[i] for i in c.message_index_offsets} for c in summary.chunk_indexes}
    with_steps = {at for at, topics in held.items() if TOPIC_STEP in topics}
    assert chunks[0][0] in with_steps and chunks[len(chunks) // 2][0] in with_steps
    picked = {r[1]: r for r in records if r[1] != CHUNK}  # one of each other kind
    for start, op, length in [chunks[0], chunks[len(chunks) // 2], chunks[-1], *picked.values()]:
        for where in (0, 9, 9 + length // 2):
            got = _damaged(data, start + where, tmp_path)
            if isinstance(got, LogError):
                assert str(got).startswith(str(tmp_path / "bad.mcap")) and "\n" not in str(got)
                continue
            n_read = len(got.record.t_s)
            assert_same_record(rec, got.record, upto=n_read)  # whatever is read is exactly the run's
            if op == CHUNK:  # read up to it, and said: it held periods, or events (the count in the end record)
                assert got.truncated and got.message, (start, where, held[start])
                assert n_read < full if start in with_steps else n_read <= full, (start, where)
            elif op == MESSAGE_INDEX:
                assert n_read == full, (start, where)
    # The run's metadata has no CRC of MCAP's own: its checksum catches damage inside it.
    meta = next(r for r in records if r[1] == 0x0C)
    got = _damaged(data, meta[0] + 9 + meta[2] // 2, tmp_path)
    assert isinstance(got, LogError) and "checksum" in str(got)


def test_non_finite_and_extreme_floats_round_trip(tmp_path):
    """Synthetic rows: subnormals, huge values, negative zero exactly; unknown truth (None) as NaN."""
    from gcs_formation.control.outputs import N_OUT

    s = load_scenario("paper")
    rng = np.random.default_rng(7)
    path = tmp_path / "synthetic.mcap"
    with McapLogger(path, run_metadata(s, False, "test")) as logger:
        r = Recorder([1, 2, 3], ["leader", "follower", "follower"], 0, "full", 4, False, logger)
        for k in range(7):
            meas = rng.normal(size=(3, 12)) * 10.0 ** rng.integers(-300, 300, size=(3, 12))
            meas[0, 0] = 5e-324
            meas[1, 1] = -0.0
            out = rng.normal(size=(3, N_OUT))
            r.append(k * 0.002, meas, out, None if k % 2 else rng.normal(size=(3, 6)), None, rng.normal(size=3),
                     np.vstack([np.zeros(3), rng.normal(size=(2, 3))]))
        rec = r.finish()
        logger.finish()
    log = read_log(path)
    assert_same_record(rec, log.record)
    assert np.isnan(log.record.true_accel[1]).all() and np.signbit(log.record.meas[0, 1, 1])
    assert log.record.estimation is False


def test_missing_foreign_and_non_skein_files_raise_one_line_errors(tmp_path):
    def error(p: Path) -> str:
        with pytest.raises(LogError) as exc:
            read_log(p)
        msg = str(exc.value)
        assert str(p) in msg and "\n" not in msg
        return msg

    assert "no such file" in error(tmp_path / "absent.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(4096))
    assert "not an MCAP file" in error(junk)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert "empty" in error(empty)
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        ch = w.register_channel("/x", "json", sid)
        w.add_message(ch, 0, b"{}", 0)
        w.add_metadata("something", {"a": "b"})
        w.finish()
    assert "not a Skein log" in error(other)
    with pytest.raises(LogError, match="cannot write"):
        open_log(tmp_path / "no" / "such" / "dir.mcap", load_scenario("paper"), True, "simulate")


@pytest.mark.slow
@pytest.mark.heavy
def test_fly_streams_the_sitl_flight_and_its_events(tmp_path):
    """The station's path: the same Recorder hook, plus the events only the SITL has."""
    from gcs_formation.formation_controller import FormationController
    from gcs_formation.station.flight import Station
    from tests.sitl_helpers import plant_process

    s = load_scenario("paper")
    path = tmp_path / "fly.mcap"
    with plant_process([1, 2, 3]) as addresses, open_log(path, s, True, "fly", duration_s=1.0) as logger:
        station = Station(s, addresses, sink=logger)
        try:
            station.connect(10.0)
            station.configure()
            station.arm()
            rec = station.fly(FormationController(s), lockstep=True, duration_s=1.0)
        finally:
            station.close()
        logger.finish(1.0)
    log = read_log(path)
    assert log.command == "fly" and log.status == "ok" and not log.truncated
    assert_same_record(rec, log.record)
    texts = [e.text for e in log.events]
    for expected in ("connected to system ids 1, 2, 3", "armed", "scenario done: landing", "disarmed"):
        assert expected in texts, expected
    assert texts.index("armed") < texts.index("scenario done: landing") < texts.index("disarmed")
    assert any(t.startswith("system id 1: ") for t in texts)  # the vehicles' own STATUSTEXT


@pytest.mark.slow
def test_a_killed_run_leaves_a_log_readable_up_to_its_last_chunk(run, tmp_path):
    """SIGKILL in the middle of a logged run (no exception handler runs): at most 0.5 s is lost."""
    import signal
    import subprocess
    import sys

    path = tmp_path / "killed.mcap"
    code = f"""
import os, signal
from gcs_formation.log.writer import open_log
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate

class Kill:
    def __init__(self, log):
        self.log = log
    def step(self, rec, k):
        self.log.step(rec, k)
        if k == 1200:
            os.kill(os.getpid(), signal.SIGKILL)
    def event(self, *a):
        self.log.event(*a)
    def close(self):
        self.log.close()

s = load_scenario("paper")
with open_log({str(path)!r}, s, True, "simulate", duration_s={DURATION}) as log:
    simulate(s, True, duration_s={DURATION}, sink=Kill(log))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == -signal.SIGKILL, r.stderr
    log = read_log(path)
    assert log.truncated and "did not close its log" in log.message and log.status is None
    K = len(log.record.t_s)
    assert 1000 <= K <= 1201  # chunks close every 250 periods (0.5 s)
    assert_same_record(run[1], log.record, upto=K)  # the same deterministic flight as the module's run


def test_a_chunk_closes_after_half_a_second_of_wall_time_even_when_nothing_more_is_written(tmp_path):
    """A run slower than real time (or one that waits): `tick` closes the chunk on wall time."""

    from gcs_formation.control.outputs import N_OUT

    s = load_scenario("paper")
    path = tmp_path / "slow.mcap"
    with McapLogger(path, run_metadata(s, True, "test"), flush_every_s=100.0, flush_wall_s=0.3) as logger:
        r = Recorder([1, 2, 3], ["leader", "follower", "follower"], 0, "full", 8, True, logger)
        for k in range(5):
            r.append(k * 0.002, np.zeros((3, 12)), np.zeros((3, N_OUT)), None, None, np.zeros(3), np.zeros((3, 3)))
        logger.event(0.008, "an info event")
        logger.tick()
        assert len(read_log(path).record.t_s) == 0  # still in the open chunk
        time.sleep(0.35)
        logger.tick()  # nothing new written, but the chunk is 0.3 s old: closed
        seen = read_log(path)
        assert seen.truncated and len(seen.record.t_s) == 5 and seen.events[-1].text == "an info event"
        logger.finish()


KILL_AT_S = 3.0
"""Simulated time at which the `fly` process is killed."""


@pytest.mark.slow
@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
@pytest.mark.alone
def test_a_fly_process_killed_mid_flight_still_leaves_a_whole_log(tmp_path, lockstep):
    """SIGKILL a real `gcs-formation fly` (the recorder) in flight: its log's own process (`offload`)
    finishes the file, which holds every period the station recorded: at least up to its last progress
    line (one every 0.1 s of simulated time, written after the period's row), at most to the kill."""
    import signal
    import subprocess
    import sys

    from tests.sitl_helpers import plant_process

    path = tmp_path / "killed-fly.mcap"
    with plant_process([1, 2, 3], lockstep=lockstep) as addresses:
        args = [sys.executable, "-m", "gcs_formation.cli", "fly", "--scenario", "paper", "--log", str(path),
                "--progress", "--json", "--connect-timeout", "20", *(["--lockstep"] if lockstep else [])]
        for sysid, (host, port) in addresses.items():
            args += ["--vehicle", f"{sysid}={host}:{port}"]
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        progress: list[float] = []
        try:
            assert proc.stderr is not None
            for line in proc.stderr:  # bounded: the flight lasts 20 s of simulated time at most
                if line.startswith("{"):
                    progress.append(json.loads(line)["t_s"])
                    if progress[-1] >= KILL_AT_S:
                        proc.send_signal(signal.SIGKILL)
                        break
            _, rest = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL and progress and progress[-1] >= KILL_AT_S
    progress += [json.loads(ln)["t_s"] for ln in rest.splitlines() if ln.startswith("{")]
    killed_before_s = max(progress) + 0.1 + 0.002  # the next progress line (and its period) never came out
    deadline = time.monotonic() + 30.0
    while (log := read_log(path)).truncated and time.monotonic() < deadline:  # the writer finishes on its own
        time.sleep(0.1)
    assert not log.truncated and log.status == "error: the station stopped writing the log"
    assert max(progress) - 1e-9 <= float(log.record.t_s[-1]) < killed_before_s
    assert "armed" in [e.text for e in log.events]  # the events before the flight are there too
    assert log.events[-1].text == "run stopped: the station stopped writing the log (its pipe closed)"


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


@pytest.mark.parametrize("deferred", [True, False], ids=["interrupts-handler", "plain-handler"])
def test_an_interrupt_while_a_chunk_is_written_loses_no_step(run, tmp_path, monkeypatch, deferred):
    """SIGTERM (or Ctrl-C) while the writer compresses a chunk, where it is most likely to come: the
    writer has taken the chunk's bytes and writes them only after the compression, where Python runs
    the handler. With `interrupts.handler` (what `fly` and `simulate` install) the interrupt waits for
    the write and every step is in the file, exactly; with a plain one the chunk is lost, and the
    reader says so (the end record's count) instead of a clean, closed, empty log."""
    import signal

    import mcap.writer

    from gcs_formation import interrupts

    compress, calls = mcap.writer.zstandard.compress, []

    def compress_then_signal(data, *args):
        calls.append(len(data))
        if len(calls) == 2:  # the first chunk of steps (the first holds the channels and one event)
            os.kill(os.getpid(), signal.SIGTERM)  # delivered now: handled right after this call
        return compress(data, *args)

    monkeypatch.setattr(mcap.writer.zstandard, "compress", compress_then_signal)
    s, path = load_scenario("paper"), tmp_path / "interrupted.mcap"
    old = signal.signal(signal.SIGTERM, interrupts.handler if deferred else _raise_interrupt)
    try:
        with pytest.raises(KeyboardInterrupt), McapLogger(path, run_metadata(s, True, "simulate")) as logger:
            logger.event(0.0, "before the flight")
            logger._flush()
            simulate(s, True, duration_s=DURATION, sink=logger)
    finally:
        signal.signal(signal.SIGTERM, old)
    log = read_log(path)
    assert len(calls) >= 2 and log.status == "error: interrupted" and logger._steps >= 200
    assert log.events[-1].text == "run stopped: interrupted"
    if deferred:
        assert not log.truncated and len(log.record.t_s) == logger._steps
        assert_same_record(run[1], log.record, upto=logger._steps)  # every step, exactly
    else:
        assert log.truncated and len(log.record.t_s) < logger._steps
        assert f"the run logged {logger._steps} control periods, the file holds 0" in log.message
