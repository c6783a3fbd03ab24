"""A warning (or worse) event closes the log's open chunk at once (gcs_formation/log.py
McapLogger.event): it is readable from the file before the next timed chunk. Lesser events wait for
the timed flush. Both timed flushes are set far away here (100 s), so only the event can close it;
the wall-time flush itself is pinned with an injected clock, and an event's foxglove.Log fields."""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.reader import make_reader

from gcs_formation.control.outputs import N_OUT
from gcs_formation.log import writer
from gcs_formation.log.reader import read_log
from gcs_formation.log.record import DEBUG, ERROR, FATAL, INFO, WARNING, Recorder
from gcs_formation.log.schemas import TOPIC_EVENTS
from gcs_formation.log.writer import McapLogger, run_metadata
from gcs_formation.scenario.parse import load_scenario

SCEN = load_scenario("paper")


def _logger(path):
    logger = McapLogger(path, run_metadata(SCEN, True, "test"), flush_every_s=100.0, flush_wall_s=100.0)
    rec = Recorder([1, 2, 3], ["leader", "follower", "follower"], 0, "full", 8, True, logger)
    for k in range(3):
        rec.append(k * 0.002, np.zeros((3, 12)), np.zeros((3, N_OUT)), None, None, np.zeros(3), np.zeros((3, 3)))
    return logger


@pytest.mark.parametrize("level", [WARNING, ERROR, FATAL])
def test_a_warning_event_is_readable_before_the_next_timed_chunk(tmp_path, level):
    path = tmp_path / "ev.mcap"
    logger = _logger(path)
    assert len(read_log(path).record.t_s) == 0  # the steps are in the open chunk
    logger.event(0.004, "lost link to 2", level)
    seen = read_log(path)
    assert seen.truncated
    assert [(e.t_s, e.text, e.level) for e in seen.events] == [(0.004, "lost link to 2", level)]
    assert len(seen.record.t_s) == 3  # and the steps before it went out with it
    logger.finish()


@pytest.mark.parametrize("level", [DEBUG, INFO])
def test_lesser_events_wait_for_the_timed_chunk(tmp_path, level):
    path = tmp_path / "ev.mcap"
    logger = _logger(path)
    logger.event(0.004, "armed", level)
    seen = read_log(path)
    assert seen.events == [] and len(seen.record.t_s) == 0
    logger.finish()
    done = read_log(path)
    assert not done.truncated and [(e.text, e.level) for e in done.events] == [("armed", level)]


def test_an_info_event_starts_the_wall_clock_of_the_open_chunk(tmp_path):
    path = tmp_path / "ev.mcap"
    logger = McapLogger(path, run_metadata(SCEN, True, "test"), flush_every_s=100.0, flush_wall_s=0.0)
    logger.event(0.0, "first", INFO)  # the chunk is 0 s old at once: tick closes it
    seen = read_log(path)
    assert [e.text for e in seen.events] == ["first"]
    logger.finish()


def test_events_after_finish_are_ignored(tmp_path):
    path = tmp_path / "ev.mcap"
    logger = _logger(path)
    logger.finish()
    logger.event(1.0, "late", ERROR)
    assert [e.text for e in read_log(path).events] == []


def test_an_event_is_a_foxglove_log_message_without_a_source_location(tmp_path):
    """foxglove.Log: timestamp (the run's start plus t_s), level, message, name; file and line are
    a source location, which an event has none of: "" and 0."""
    path = tmp_path / "ev.mcap"
    meta = run_metadata(SCEN, True, "test")
    with McapLogger(path, meta) as logger:
        logger.event(1.25, "lost link to 2", WARNING)
    with open(path, "rb") as f:
        raw = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == TOPIC_EVENTS]
    ns = int(meta["start_time_ns"]) + 1_250_000_000
    assert raw == [{"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9}, "level": WARNING,
                    "message": "lost link to 2", "name": "skein", "file": "", "line": 0}]


def test_the_open_chunk_closes_when_its_oldest_message_is_flush_wall_s_old(tmp_path, monkeypatch):
    """With an injected monotonic clock: `tick` closes the chunk at flush_wall_s after its first
    message (inclusive), not before, and a later message does not restart that age."""
    clock = [100.0]
    monkeypatch.setattr(writer, "time", SimpleNamespace(monotonic=lambda: clock[0], time_ns=time.time_ns))
    path = tmp_path / "ev.mcap"
    logger = McapLogger(path, run_metadata(SCEN, True, "test"), flush_every_s=100.0, flush_wall_s=0.5)
    logger.event(0.0, "armed", INFO)  # the chunk opens at 100.0
    clock[0] = 100.25
    logger.event(0.1, "lift-off", INFO)
    clock[0] = 100.4999
    logger.tick()
    assert read_log(path).events == []
    clock[0] = 100.5  # exactly flush_wall_s after the first message
    logger.tick()
    assert [e.text for e in read_log(path).events] == ["armed", "lift-off"]
    logger.finish()
