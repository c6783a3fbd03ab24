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


def _flight_record(t_s: np.ndarray, meas: np.ndarray, offsets: np.ndarray, *, p_ref: np.ndarray | None = None,
                   leader: int = 0, frame: str = "full", xi2: np.ndarray | None = None,
                   true_accel: np.ndarray | None = None, f_bar: np.ndarray | None = None,
                   saturated: np.ndarray | None = None, estimation: bool = True) -> FlightRecord:
    """A FlightRecord of these samples (K = len(t_s), N = meas.shape[1]); what is not given is zero."""
    k, n = meas.shape[0], meas.shape[1]

    def zeros(*shape: int) -> np.ndarray:
        return np.zeros((k, *shape))

    return FlightRecord(sysids=list(range(1, n + 1)), roles=["leader" if i == leader else "follower" for i in range(n)],
                        leader=leader, frame=frame, t_s=t_s, meas=meas, cmd=zeros(n, 4), xi1=zeros(n, 6),
                        xi2=zeros(n, 6) if xi2 is None else xi2,
                        f_bar=zeros(n, 6) if f_bar is None else f_bar,
                        true_accel=zeros(n, 6) if true_accel is None else true_accel,
                        wind_enu=zeros(n, 3), p_ref=zeros(3) if p_ref is None else p_ref, offsets=offsets,
                        sin_d=zeros(n, 2), v_d=zeros(n, 3), error=zeros(n, 3),
                        saturated=np.zeros((k, n), dtype=bool) if saturated is None else saturated,
                        resting=np.zeros((k, n), dtype=bool), estimation=estimation)


def _record(estimation: bool = True, frame: str = "full") -> FlightRecord:
    meas = np.zeros((K, N, 12))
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
    xi2[:, :, 0] = np.where(T[:, None] < 3.0 - 1e-12, 99.0, 0.3)  # estimate error 0.3 in x in the window
    true_accel = np.zeros((K, N, 6))
    true_accel[-1, 1, 1] = np.nan  # one unknown truth: that sample is left out of vehicle 1's estimator RMS
    saturated = np.zeros((K, N), dtype=bool)
    saturated[2, 0] = True  # before the window: not counted
    saturated[-1, 1] = True
    return _flight_record(T, meas, offsets, frame=frame, xi2=xi2, true_accel=true_accel, saturated=saturated,
                          estimation=estimation)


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


def _rot(axis: int, a: float) -> np.ndarray:
    """The elementary rotation by a about world axis 0, 1 or 2 (x, y, z), written out."""
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


# A tilted, turned leader at index 1 and a follower at index 0: four samples, each with its own
# attitude (roll, pitch, yaw all different, so no angle can stand in for another), non-zero velocities
# and rates in the columns next to the angles, a non-zero reference and a non-zero estimator truth.
ATT = np.array([[0.3, -0.4, 1.1], [-0.2, 0.25, -2.0], [0.5, 0.1, 0.4], [-0.35, -0.3, 2.9]])
L_TRUE = np.array([[1.0, -2.0, 0.5], [0.3, 1.5, -0.7], [-1.2, 0.4, 0.2], [2.0, 0.1, -0.3]])
L_D = np.array([0.9, -1.8, 0.4])


def _formation(frame: str) -> tuple[FlightRecord, np.ndarray]:
    """The record, and the follower's formation-frame error L - L_d it was built from: P_F = P_L - R L,
    R = Rz(yaw) Ry(pitch) Rx(roll) for the full frame, Rz(yaw) for the yaw-only one."""
    k = len(ATT)
    rng = np.random.default_rng(7)
    meas = rng.uniform(-3.0, 3.0, (k, 2, 12))  # velocities and rates: whatever, non-zero
    meas[:, 1, 6:9] = ATT
    for j, (roll, pitch, yaw) in enumerate(ATT):
        r = _rot(2, yaw) if frame == "yaw" else _rot(2, yaw) @ _rot(1, pitch) @ _rot(0, roll)
        meas[j, 0, 0:3] = meas[j, 1, 0:3] - r @ L_TRUE[j]
    offsets = np.zeros((k, 2, 3))
    offsets[:, 0] = L_D
    p_ref = rng.uniform(-5.0, 5.0, (k, 3))
    xi2, true_accel, f_bar = (rng.uniform(-2.0, 2.0, (k, 2, 6)) for _ in range(3))
    rec = _flight_record(np.arange(k) * 1.0, meas, offsets, p_ref=p_ref, leader=1, frame=frame, xi2=xi2,
                         true_accel=true_accel, f_bar=f_bar)
    return rec, L_TRUE - L_D


@pytest.mark.parametrize("frame", ["full", "yaw"])
def test_formation_errors_are_in_the_leaders_frame(frame):
    rec, expected = _formation(frame)
    err = tracking_errors(rec)
    np.testing.assert_allclose(err[:, 0], expected, rtol=0, atol=1e-12)  # the follower, before the leader
    np.testing.assert_allclose(err[:, 1], rec.meas[:, 1, 0:3] - rec.p_ref, rtol=0, atol=1e-12)  # P_L - P_ref


def test_estimator_error_is_the_estimate_minus_the_true_delta():
    rec, _ = _formation("full")
    s = summarize(rec, "s", 0.0, metrics_from_s=0.0)
    for i, v in enumerate(s["vehicles"]):
        de = rec.xi2[:, i, 0:3] - (rec.true_accel[:, i, 0:3] - rec.f_bar[:, i, 0:3])  # xi2 - (a - f_bar)
        assert v["estimator_rms_error"] == pytest.approx(np.sqrt(np.mean(de**2, axis=0)), rel=1e-12)


def test_peak_tilt_of_an_upturned_vehicle_is_beyond_90_degrees():
    rec, _ = _formation("full")
    rec.meas[:, 0, 6:8] = (2.5, 0.3)  # roll 2.5 rad: the body z axis points down
    tilt = summarize(rec, "s", 0.0, metrics_from_s=0.0)["vehicles"][0]["peak_tilt_deg"]
    assert tilt == pytest.approx(math.degrees(math.acos(math.cos(2.5) * math.cos(0.3))), rel=1e-12)
    assert tilt > 90.0


def test_an_empty_record_gives_three_nans_per_metric():
    rec = _flight_record(np.zeros(0), np.zeros((0, 2, 12)), np.zeros((0, 2, 3)))
    s = summarize(rec, "s", 0.0)
    assert s["sim_time_s"] == 0.0
    for v in s["vehicles"]:
        for key in ("rms_error_m", "max_error_m", "final_error_m"):
            assert len(v[key]) == 3 and all(math.isnan(x) for x in v[key]), key
        assert math.isnan(v["peak_tilt_deg"]) and v["estimator_rms_error"] is None and v["saturated"] is False
