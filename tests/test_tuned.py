"""Issue 8: the tuned mode (`paper-tuned`): blended references, feed-forward, the centimetre claims."""

import itertools
from dataclasses import replace

import numpy as np
import pytest

from gcs_formation.log.metrics import summarize
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.scenario.trajectory import WaypointTrajectory
from gcs_formation.simulate import simulate

PAPER_PATH = ([0.0, 4.0, 8.0, 14.0, 17.0], [[0, 0, 0], [1, 0, 1], [1, 1, 1], [0, 1, 1], [0, 0, 1]])


# paper-tuned's blend (the largest) in the quick subset; the others with the slow tests.
@pytest.mark.parametrize("blend", [pytest.param(0.5, marks=pytest.mark.slow), pytest.param(1.0, marks=pytest.mark.slow),
                                   1.449])
def test_blended_reference_is_continuous_and_passes_near_every_waypoint(blend):
    w = WaypointTrajectory(*PAPER_PATH, blend_s=blend)
    ts = np.arange(-0.5, 20.0, 0.0005)
    samples = [w.sample_acc(t) for t in ts]
    P = np.array([s[0] for s in samples])
    V = np.array([s[1] for s in samples])
    A = np.array([s[2] for s in samples])
    # Continuous velocity: no step anywhere (a corner without blending jumps by ~0.35 m/s).
    assert np.abs(np.diff(V, axis=0)).max() < 2e-3
    # The velocity really is the position's derivative, the acceleration the velocity's.
    np.testing.assert_allclose(np.gradient(P, ts, axis=0)[2:-2], V[2:-2], atol=1e-5)
    np.testing.assert_allclose(np.gradient(V, ts, axis=0)[2:-2], A[2:-2], atol=1e-3)
    # Bounded acceleration: the minimum-jerk peak 1.875 |dv| / blend.
    dv_max = max(np.linalg.norm(np.diff(np.vstack([np.zeros(3), w._vel, np.zeros(3)]), axis=0), axis=1))
    assert np.abs(A).max() <= 1.875 * dv_max / blend + 1e-9
    # Within its stated distance of every waypoint, and that distance is what the formula says.
    dist = [np.linalg.norm(w.sample(t)[0] - p) for t, p in zip(w.times_s, w.points, strict=True)]
    assert max(dist) <= w.corner_deviation_m + 1e-12
    assert w.corner_deviation_m == pytest.approx(max(dist), rel=1e-9)
    # Outside the windows it is the straight path.
    p_lin, v_lin = WaypointTrajectory(*PAPER_PATH).sample(6.0)
    np.testing.assert_allclose(w.sample(6.0)[0], p_lin, atol=1e-12)
    np.testing.assert_allclose(w.sample(6.0)[1], v_lin, atol=1e-12)


def test_no_blend_is_the_papers_path():
    w = WaypointTrajectory(*PAPER_PATH)
    assert w.corner_deviation_m == 0.0
    assert w.sample_acc(4.0)[2].tolist() == [0.0, 0.0, 0.0]


def _worst(summary):
    lead, *fol = summary["vehicles"]
    return max(lead["rms_error_m"]), max(max(v["rms_error_m"]) for v in fol), max(max(v["max_error_m"]) for v in fol)


@pytest.mark.slow
@pytest.mark.parametrize("frame", ["full", "yaw"])
def test_paper_tuned_holds_the_formation_to_the_centimetre(frame):
    s = load_scenario("paper-tuned").with_frame(frame)
    rec, _ = simulate(s)
    summary = summarize(rec, s.name, 0.0, s.metrics_from_s)
    lead_rms, fol_rms, fol_max = _worst(summary)
    assert lead_rms <= 0.01 and fol_rms <= 0.02 and fol_max <= 0.10, (lead_rms, fol_rms, fol_max)
    assert not any(v["saturated"] for v in summary["vehicles"][1:])


@pytest.mark.slow
@pytest.mark.heavy
def test_feedforward_on_and_off_both_fly():
    s = load_scenario("paper-tuned")
    worst = {}
    for ff in (True, False):
        summary = summarize(simulate(replace(s, feedforward=ff))[0], s.name, 0.0, s.metrics_from_s)
        worst[ff] = _worst(summary)
        assert worst[ff][1] < 0.1, (ff, worst[ff])
    assert worst[True][0] < worst[False][0]  # the leader tracks better with its reference fed forward


@pytest.mark.slow
@pytest.mark.parametrize("frame", ["full", "yaw"])
@pytest.mark.heavy
def test_robustness_spread(frame):
    """True mass and inertia +-10 %, wind +-20 % (every corner of the spread): the same result within
    20 % of the nominal run, no follower at a limit, and no follower back on the ground (the floor
    keeps the full-attitude frame's low slots flyable; the height it yields is scored as error)."""
    base = load_scenario("paper-tuned").with_frame(frame)
    nominal = _worst(summarize(simulate(base)[0], base.name, 0.0, base.metrics_from_s))[1]
    for mass, wind in itertools.product((0.9, 1.1), (0.8, 1.2)):  # the spread's four corners
        s = base.varied(mass, wind)
        rec, _ = simulate(s)
        summary = summarize(rec, s.name, 0.0, s.metrics_from_s)
        lead_rms, worst, peak = _worst(summary)
        assert abs(worst / nominal - 1.0) <= 0.2, (frame, mass, wind, worst, nominal)
        assert lead_rms <= 0.01 and peak <= 0.10, (frame, mass, wind, lead_rms, peak)
        assert not any(v["saturated"] for v in summary["vehicles"][1:]), (frame, mass, wind)
        win = rec.t_s >= s.metrics_from_s
        assert not rec.resting[win, 1:].any(), (frame, mass, wind)


def test_assembly_reference_is_exact_and_anchored_in_the_world():
    """The assembly's commanded offset D = R_L L_cmd moves as dL_cmd says (the V_F,d law stays exact),
    its fed-forward velocity and acceleration are derivatives of its blend, and it ends on L_d at
    t = assembly_s; the leader turning (here, yawing at 0.5 rad/s) does not swing the start point."""
    from gcs_formation.control.formation import rotation_zyx
    from gcs_formation.formation_controller import FormationController

    s = load_scenario("paper-tuned").with_frame("yaw")
    ctrl = FormationController(s)
    r = 0.5

    def meas(t):
        m = np.zeros((3, 12))
        m[:, 2] = 1.0  # airborne
        m[0, 0:3] = (0.2 * t, 0.0, 1.0)
        m[0, 3] = 0.2
        m[0, 8], m[0, 11] = r * t, r
        m[1, 0:3], m[2, 0:3] = (0.5, 0.5, 1.0), (1.0, 1.0, 1.0)
        return m

    ctrl.references(0.0, meas(0.0))
    ctrl._updated = True  # the followers are off the ground: their assembly starts now
    h = 1e-4
    D0 = meas(0.0)[0, 0:3] - meas(0.0)[2, 0:3]
    for t in (0.0, 0.6, 1.2, 2.0):
        rows = []
        for tk in (t, t + h, t + 2 * h):
            ctrl.references(tk, meas(tk))
            R = rotation_zyx(0.0, 0.0, r * tk)
            rows.append((R @ ctrl._L_cmd[2], R @ (ctrl._dL_cmd[2] + np.cross([0.0, 0.0, r], ctrl._L_cmd[2])),
                         ctrl._off_ff[2].copy(), R @ ctrl.L_d[2]))
        (D, dD, ff, RLd), (D1, _, ff1, _), _ = rows
        np.testing.assert_allclose((D1 - D) / h, dD, atol=1e-3)
        if t == 0.0:
            np.testing.assert_allclose(D, D0, atol=1e-12)  # anchored where the follower lifted off
        np.testing.assert_allclose((ff1[0:3] - ff[0:3]) / h, ff[3:6], atol=1e-3)
        # off_ff is the blend's part of dD: the rest turns with the leader, s R (w x L_d).
        sb = np.dot(D - D0, RLd - D0) / np.dot(RLd - D0, RLd - D0)
        np.testing.assert_allclose(dD - ff[0:3], sb * np.cross([0.0, 0.0, r], RLd), atol=1e-3)
    ctrl.references(s.assembly_s, meas(s.assembly_s))
    np.testing.assert_allclose(ctrl._L_cmd[2], ctrl.L_d[2], atol=1e-12)
    assert not ctrl._off_ff.any()
