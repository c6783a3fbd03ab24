"""The summary's metrics window (gcs_formation/metrics.py summarize, metrics_from_s) on a synthetic
record whose errors are known in closed form: before the window they are huge, inside it small and
exact, so a metric computed over the wrong samples cannot match."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs_formation.log.metrics import summarize, tracking_errors
from gcs_formation.log.record import FlightRecord

K, N = 11, 2  # t = 0, 0.5, ..., 5 s
T = np.arange(K) * 0.5


def _record(estimation: bool = True, frame: str = "full") -> FlightRecord:
    meas = np.zeros((K, N, 12))
    p_ref = np.zeros((K, 3))
    # Leader (vehicle 0) error P_L - P_ref: 100 m before t = 3, then (k, -2k, 0.5) cm-scale values.
    lead_err = np.where(T[:, None] < 3.0 - 1e-12, 100.0, 0.01 * np.stack([T, -2 * T, 0.5 + 0 * T], axis=1))
    meas[:, 0, 0:3] = lead_err
    meas[:, 0, 8] = 0.0  # leader level, yaw 0: the formation frame is the world frame
    offsets = np.zeros((K, N, 3))
    offsets[:, 1] = (1.0, 0.0, 0.0)
    # Follower: L = P_L - P_F (world = formation frame), error L - L_d = 0.02 in y from t = 3, 50 m before.
    f_err = np.where(T[:, None] < 3.0 - 1e-12, 50.0, np.array([0.0, 0.02, 0.0]))
    meas[:, 1, 0:3] = meas[:, 0, 0:3] - (offsets[:, 1] + f_err)
    meas[:, 1, 6] = np.where(T < 3.0 - 1e-12, 1.2, 0.1)  # roll: 0.1 rad in the window
    meas[:, 1, 7] = np.where(T < 3.0 - 1e-12, 1.2, -0.2)
    xi2 = np.zeros((K, N, 6))
    true_accel = np.zeros((K, N, 6))
    f_bar = np.zeros((K, N, 6))
    xi2[:, :, 0] = np.where(T[:, None] < 3.0 - 1e-12, 99.0, 0.3)  # estimate error 0.3 in x in the window
    true_accel[-1, 1, 1] = np.nan  # one unknown truth: that sample is left out of vehicle 1's estimator RMS
    saturated = np.zeros((K, N), dtype=bool)
    saturated[2, 0] = True  # before the window: not counted
    saturated[-1, 1] = True
    return FlightRecord(sysids=[1, 2], roles=["leader", "follower"], leader=0, frame=frame, t_s=T, meas=meas,
                        cmd=np.zeros((K, N, 4)), xi1=np.zeros((K, N, 6)), xi2=xi2, f_bar=f_bar,
                        true_accel=true_accel, wind_enu=np.zeros((K, N, 3)), p_ref=p_ref, offsets=offsets,
                        sin_d=np.zeros((K, N, 2)), v_d=np.zeros((K, N, 3)), error=np.zeros((K, N, 3)),
                        saturated=saturated, resting=np.zeros((K, N), dtype=bool), estimation=estimation)


def test_tracking_errors_are_the_leaders_and_the_formation_errors():
    err = tracking_errors(_record())
    assert err[-1, 0] == pytest.approx([0.05, -0.1, 0.005])
    assert err[-1, 1] == pytest.approx([0.0, 0.02, 0.0], abs=1e-12)
    assert err[0, 1] == pytest.approx([50.0, 50.0, 50.0])


def test_summary_over_the_window_only():
    s = summarize(_record(), "synthetic", 1.25, metrics_from_s=3.0)
    assert s["metrics_from_s"] == 3.0 and s["sim_time_s"] == 5.0 and s["wall_time_s"] == 1.25
    assert s["scenario"] == "synthetic" and s["estimation"] is True
    lead, fol = s["vehicles"]
    w = T[T >= 3.0]  # 3, 3.5, 4, 4.5, 5: five samples
    assert len(w) == 5
    rms = [math.sqrt(np.mean((0.01 * w) ** 2)), math.sqrt(np.mean((0.02 * w) ** 2)), 0.005]
    assert lead["rms_error_m"] == pytest.approx(rms, rel=1e-12)
    assert lead["max_error_m"] == pytest.approx([0.05, 0.1, 0.005], rel=1e-12)  # absolute values
    assert lead["final_error_m"] == pytest.approx([0.05, -0.1, 0.005], rel=1e-12)
    assert lead["saturated"] is False and fol["saturated"] is True
    assert fol["rms_error_m"] == pytest.approx([0.0, 0.02, 0.0], abs=1e-12)
    assert fol["max_error_m"] == pytest.approx([0.0, 0.02, 0.0], abs=1e-12)
    tilt = math.degrees(math.acos(math.cos(0.1) * math.cos(-0.2)))
    assert fol["peak_tilt_deg"] == pytest.approx(tilt, rel=1e-12)
    assert lead["peak_tilt_deg"] == 0.0
    assert lead["estimator_rms_error"] == pytest.approx([0.3, 0.0, 0.0], rel=1e-12)
    assert fol["estimator_rms_error"] == pytest.approx([0.3, 0.0, 0.0], rel=1e-12)  # the NaN row left out
    assert (lead["sysid"], lead["role"], fol["sysid"], fol["role"]) == (1, "leader", 2, "follower")
    assert "realtime" not in s


def test_the_window_starts_at_metrics_from_s_inclusive():
    # From 4.5 s: samples 4.5 and 5 only.
    lead = summarize(_record(), "s", 0.0, metrics_from_s=4.5)["vehicles"][0]
    assert lead["rms_error_m"][0] == pytest.approx(math.sqrt((0.045**2 + 0.05**2) / 2), rel=1e-12)
    # A start just past a sample leaves it out; within 1e-9 s before, it is in.
    assert summarize(_record(), "s", 0.0, metrics_from_s=4.5 + 1e-6)["vehicles"][0]["rms_error_m"][0] == \
        pytest.approx(0.05, rel=1e-12)
    assert summarize(_record(), "s", 0.0, metrics_from_s=4.5 + 1e-10)["vehicles"][0]["rms_error_m"][0] == \
        pytest.approx(math.sqrt((0.045**2 + 0.05**2) / 2), rel=1e-12)
    # From 0: the large errors before 3 s dominate.
    assert summarize(_record(), "s", 0.0, metrics_from_s=0.0)["vehicles"][0]["max_error_m"] == [100.0] * 3
    assert summarize(_record(), "s", 0.0, metrics_from_s=0.0)["vehicles"][0]["saturated"] is True


def test_default_window_is_three_seconds_and_an_empty_window_gives_nan():
    assert summarize(_record(), "s", 0.0) == summarize(_record(), "s", 0.0, metrics_from_s=3.0)
    v = summarize(_record(), "s", 0.0, metrics_from_s=10.0)["vehicles"][0]
    assert all(math.isnan(x) for x in v["rms_error_m"] + v["max_error_m"]) and math.isnan(v["peak_tilt_deg"])
    assert v["final_error_m"] == pytest.approx([0.05, -0.1, 0.005])  # the last sample, whatever the window
    assert v["estimator_rms_error"] is None and v["saturated"] is False


def test_no_estimator_metrics_without_estimation():
    for v in summarize(_record(estimation=False), "s", 0.0)["vehicles"]:
        assert v["estimator_rms_error"] is None


def test_realtime_block_is_passed_through():
    rec = _record()
    rec.meta["realtime"] = {"deadlines_met": 1.0}
    assert summarize(rec, "s", 0.0)["realtime"] == {"deadlines_met": 1.0}
