"""A long flight's record as a window folded into a running summary (`metrics.Summary`,
`record.Recorder(fold=...)`): the summary equals the whole record's, the window keeps the newest
rows exactly, touch-downs are still told, and the station's record stays within its budget."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs_formation.control import outputs as layout
from gcs_formation.log.metrics import Summary, summarize
from gcs_formation.log.record import ARRAYS, FlightRecord, Recorder, StepSink, window_rows
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.simulate import simulate


@pytest.fixture(scope="module")
def flight() -> FlightRecord:
    s = load_scenario("paper")
    return simulate(s, True, duration_s=5.0)[0]


def _close(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    assert a["sim_time_s"] == b["sim_time_s"]
    for va, vb in zip(a["vehicles"], b["vehicles"], strict=True):
        for key in ("rms_error_m", "max_error_m", "final_error_m", "estimator_rms_error"):
            np.testing.assert_allclose(va[key], vb[key], rtol=1e-12, atol=0)
        assert va["peak_tilt_deg"] == pytest.approx(vb["peak_tilt_deg"], rel=1e-12)
        assert va["saturated"] == vb["saturated"]


def test_a_summary_fed_in_slices_equals_the_whole_records(flight: FlightRecord) -> None:
    whole = summarize(flight, "paper", 1.0, 3.0)
    rng = np.random.default_rng(7)
    cuts = np.sort(rng.choice(np.arange(1, len(flight.t_s)), 9, replace=False))
    acc = Summary(3.0)
    lo = 0
    for hi in cuts:
        acc.add(flight, lo, int(hi))
        lo = int(hi)
    acc.add(flight, lo)
    _close(acc.result(flight, "paper", 1.0), whole)
    assert acc.rows == len(flight.t_s)
    # One slice is the same computation as before: bit for bit.
    assert Summary(3.0).result(flight, "p", 0.0)["vehicles"][0]["rms_error_m"] != whole["vehicles"][0]["rms_error_m"]
    one = Summary(3.0)
    one.add(flight)
    assert one.result(flight, "paper", 1.0) == whole


def test_summarize_refuses_a_summary_folded_from_another_time(flight: FlightRecord) -> None:
    with pytest.raises(ValueError, match="folded from 2 s"):
        summarize(flight, "paper", 0.0, 3.0, earlier=Summary(2.0))


def _replay(flight: FlightRecord, capacity: int, fold: Summary | None,
            sink: StepSink | None = None) -> tuple[FlightRecord, int]:
    """Row by row through a Recorder, as the station writes them; returns (record, largest length)."""
    n = flight.n_vehicles
    rec = Recorder(flight.sysids, flight.roles, flight.leader, flight.frame, capacity, flight.estimation,
                   sink=sink, fold=None if fold is None else fold.add)
    longest = 0
    out = np.zeros((n, layout.N_OUT))
    for k in range(len(flight.t_s)):
        out[:, layout.O_THRUST:layout.O_THRUST + 4] = flight.cmd[k]
        out[:, layout.O_XI1:layout.O_XI1 + 6] = flight.xi1[k]
        out[:, layout.O_XI2:layout.O_XI2 + 6] = flight.xi2[k]
        out[:, layout.O_FBAR:layout.O_FBAR + 6] = flight.f_bar[k]
        out[:, layout.O_SIN_D:layout.O_SIN_D + 2] = flight.sin_d[k]
        out[:, layout.O_VD:layout.O_VD + 3] = flight.v_d[k]
        out[:, layout.O_E:layout.O_E + 3] = flight.error[k]
        out[:, layout.O_SAT] = flight.saturated[k]
        out[:, layout.O_REST] = flight.resting[k]
        # Every other row without truth or wind: a reused window row must not keep an old one.
        odd = k % 2 == 1
        rec.append(flight.t_s[k], flight.meas[k], out, None if odd else flight.true_accel[k],
                   None if odd else flight.wind_enu[k], flight.p_ref[k], flight.offsets[k])
        longest = max(longest, len(rec._rec.t_s))
    return rec.finish(), longest


def test_a_windowed_recorder_keeps_the_newest_rows_and_sums_up_the_whole(flight: FlightRecord) -> None:
    full, _ = _replay(flight, len(flight.t_s), None)
    acc = Summary(3.0)
    tail, longest = _replay(flight, 97, acc)
    assert longest == 97  # never grew
    k = len(tail.t_s)
    assert 1 <= k <= 97
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(tail, name), getattr(full, name)[-k:], err_msg=name)
    _close(summarize(tail, "paper", 0.0, 3.0, earlier=acc), summarize(full, "paper", 0.0, 3.0))
    assert acc.rows + k == len(flight.t_s)


def test_a_windowed_record_logs_every_period(flight: FlightRecord, tmp_path: Path) -> None:
    from gcs_formation.log.reader import read_log
    from gcs_formation.log.writer import McapLogger, run_metadata

    full, _ = _replay(flight, len(flight.t_s), None)
    path = tmp_path / "windowed.mcap"
    with McapLogger(path, run_metadata(load_scenario("paper"), True, "test")) as logger:
        tail, _ = _replay(flight, 97, Summary(3.0), logger)
        logger.finish(0.0, {})
    assert tail.first_k == len(flight.t_s) - len(tail.t_s)
    logged = read_log(path).record
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(logged, name), getattr(full, name), err_msg=name)


def test_touch_down_and_lift_off_are_told_across_a_window_boundary() -> None:
    n, rows = 2, 10
    events = []
    for capacity, fold in ((rows + 1, None), (3, Summary(0.0))):
        rec = Recorder([1, 2], ["leader", "follower"], 0, "full", capacity, True,
                       fold=None if fold is None else fold.add)
        out = np.zeros((n, layout.N_OUT))
        for k in range(rows):
            out[:, layout.O_REST] = [k < 4 or k >= 7, k < 3]  # vehicle 1 lifts off at 4, lands at 7
            rec.append(0.1 * k, np.zeros((n, 12)), out, None, None, np.zeros(3), np.zeros((n, 3)))
        events.append([(e.t_s, e.text) for e in rec.finish().events])
    assert events[0] == events[1]
    assert [t for t, _ in events[0]] == pytest.approx([0.3, 0.4, 0.7])


def test_window_rows_match_the_recorders_arrays() -> None:
    for n in (1, 3, 21):
        rec = Recorder(list(range(n)), ["f"] * n, 0, "full", 50, True)
        nbytes = sum(getattr(rec._rec, name).nbytes for name in ARRAYS)
        assert window_rows(n, nbytes) == 50
        assert window_rows(n, nbytes - 1) == 49
    assert window_rows(21, 0) == 2


def test_deadline_percentiles_from_the_histogram_are_within_a_microsecond_of_the_exact_ones() -> None:
    from gcs_formation.station.timing import LATENCY_BINS, DeadlineStats

    rng = np.random.default_rng(1)
    d = DeadlineStats()
    lat = rng.gamma(2.0, 0.0005, (5000, 21))
    lat[17, 3] = 0.25  # beyond the histogram: still the exact largest
    for row in lat:
        d.add(10.0, 10.0 - row, True, 0.002)
    d.add(10.0, np.array([9.0]), False, 0.002)  # stale: counted, its latency not
    s = d.summary()
    assert s["periods"] == 5001 and s["stale_periods"] == 1
    for q, key in ((50, "p50_latency_ms"), (99, "p99_latency_ms")):
        assert s[key] == pytest.approx(1e3 * np.percentile(lat, q), abs=1e-3)
    assert s["max_latency_ms"] == pytest.approx(250.0, abs=1e-9)
    assert d._hist.size == LATENCY_BINS + 1  # flat: the same however many periods
    assert np.isnan(DeadlineStats().summary()["p99_latency_ms"])
