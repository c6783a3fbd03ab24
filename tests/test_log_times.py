"""MCAP log times are the run's real start time plus simulated time, so that viewers show when the run
flew; the reader gives simulated time back, and a malformed start time is a clear error."""

from __future__ import annotations

import time

import pytest
from mcap.reader import make_reader

from gcs_formation.log.reader import LogError, read_log
from gcs_formation.log.schemas import RUN_CHECKSUM, TOPIC_EVENTS, TOPIC_STEP, run_checksum
from gcs_formation.log.writer import open_log
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate

PAPER = load_scenario("paper")


def test_log_times_are_the_real_start_plus_simulated_time(tmp_path):
    path = tmp_path / "run.mcap"
    before = time.time_ns()
    with open_log(path, PAPER, True, "simulate", duration_s=0.2) as sink:
        rec, wall = simulate(PAPER, True, duration_s=0.2, sink=sink)
        sink.finish(wall)
    after = time.time_ns()
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = next(m for m in reader.iter_metadata() if m.name == "skein.run").metadata
        start = int(meta["start_time_ns"])
        assert before <= start <= after
        steps = [(m.log_time, m.publish_time) for _, ch, m in reader.iter_messages(topics=[TOPIC_STEP])]
        events = [m.log_time for _, ch, m in reader.iter_messages(topics=[TOPIC_EVENTS])]
    assert len(steps) == len(rec.t_s) and events
    for (log_t, pub_t), t_s in zip(steps, rec.t_s, strict=True):
        assert log_t == pub_t == start + round(t_s * 1e9)
    assert all(e >= start for e in events)
    back = read_log(path)
    assert [e.t_s for e in back.events] == [round(e.t_s * 1e9) / 1e9 for e in rec.events]  # simulated time (ns)
    assert back.events[0].t_s == 0.0


def test_a_malformed_start_time_is_a_clear_error(tmp_path):
    path = tmp_path / "run.mcap"
    with open_log(path, PAPER, True, "simulate", duration_s=0.1) as sink:
        sink.event(0.5, "hello")
        sink.finish()
    data = path.read_bytes()
    with open(path, "rb") as f:
        meta = next(m for m in make_reader(f).iter_metadata() if m.name == "skein.run").metadata
    start, crc = meta["start_time_ns"], meta[RUN_CHECKSUM]
    assert data.count(start.encode()) == 1 and data.count(crc.encode()) == 1
    # Same lengths: the file stays well formed. With its checksum redone, as a writer with that bug would make
    # it (the damaged checksum alone is its own error).
    redone = run_checksum({**meta, "start_time_ns": "x" * len(start)})
    damaged = data.replace(start.encode(), b"x" * len(start))
    path.write_bytes(damaged)
    with pytest.raises(LogError, match="metadata is damaged"):
        read_log(path)
    path.write_bytes(damaged.replace(crc.encode(), redone.encode()))
    with pytest.raises(LogError, match="malformed start_time_ns 'xxx"):
        read_log(path)
