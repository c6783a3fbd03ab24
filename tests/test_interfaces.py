"""Every implementation of a swappable interface conforms to its protocol: the controllers of the
registry, the disturbance estimators, the wind sources, the trajectories. A new implementation is added
to the lists here."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gcs_formation.control.eso import LinearESO
from gcs_formation.control.hosm import SuperTwistingEstimator
from gcs_formation.control.interfaces import Controller, DisturbanceEstimator
from gcs_formation.control.outputs import N_OUT, O_THRUST
from gcs_formation.control.registry import CONTROLLERS
from gcs_formation.formation_controller import FormationController
from gcs_formation.scenario.parse import load_scenario
from gcs_formation.scenario.trajectory import Trajectory, WaypointTrajectory
from sitl_plant.bus.session import open_session, zenoh_config
from sitl_plant.bus.wind_source import ZenohWind
from sitl_plant.physics.wind import NoWind, PaperWind, WindParams, WindSource

PAPER = load_scenario("paper")


def _meas(scenario) -> np.ndarray:
    meas = np.zeros((len(scenario.vehicles), 12))
    for i, v in enumerate(scenario.vehicles):
        meas[i, 0:3] = v.initial.pos_enu_m
        meas[i, 8] = v.initial.yaw_rad
    return meas


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_every_registered_controller_is_a_controller_system(name):
    ctrl = FormationController(replace(PAPER, controller=name))
    assert isinstance(ctrl, Controller) and ctrl.controller == name
    meas = _meas(PAPER)
    first = ctrl.update(0.0, meas).copy()
    assert first.shape == (len(PAPER.vehicles), N_OUT) and np.isfinite(first).all()
    assert (first[:, O_THRUST] >= 0.0).all()
    for k in range(1, 50):
        ctrl.update(k * PAPER.control_period_s, meas)
    ctrl.reset()  # explicit state: after reset the same input gives the same output, bit for bit
    assert np.array_equal(ctrl.update(0.0, meas), first)


@pytest.mark.parametrize("make", [lambda: SuperTwistingEstimator(3, 2.0, 5.0, 0.002),
                                  lambda: LinearESO(3, 20.0, 0.002)], ids=["hosm", "eso"])
def test_every_estimator_is_a_disturbance_estimator(make):
    est = make()
    assert isinstance(est, DisturbanceEstimator)
    s = np.array([0.5, -1.0, 2.0])
    est.reset(s)
    xi1, xi2 = est.update(s, np.zeros(3))
    np.testing.assert_array_equal(xi1, s)  # at rest on s, no disturbance: nothing moves
    np.testing.assert_array_equal(xi2, np.zeros(3))
    # A constant disturbance d in ds/dt = d is found by xi2 (the interface's promise).
    d = np.array([1.0, -2.0, 0.5])
    for k in range(1, 3000):
        xi1, xi2 = est.update(s + d * k * est.h, np.zeros(3))
    np.testing.assert_allclose(xi2, d, atol=1e-3)


def test_every_wind_source_is_a_wind_source():
    pos = np.zeros((2, 3))
    session = open_session(zenoh_config())
    try:
        zw = ZenohWind(session, "interfaces", [1, 2])
        sources = [NoWind(), PaperWind([WindParams(speed_mps=3.0)] * 2, seed=1), zw]
        for src in sources:
            assert isinstance(src, WindSource), type(src).__name__
            w = src.wind_enu(0.5, pos)
            assert w.shape == (2, 3) and np.isfinite(w).all(), type(src).__name__
        assert np.linalg.norm(sources[1].wind_enu(0.5, pos), axis=1).min() > 2.0
        zw.close()
    finally:
        session.close()


def test_every_trajectory_is_a_trajectory():
    for traj in (PAPER.trajectory, WaypointTrajectory([0.0, 2.0, 4.0], [[0, 0, 1], [2, 0, 1], [2, 2, 1]], 0.5),
                 WaypointTrajectory.constant([1.0, 2.0, 3.0])):
        assert isinstance(traj, Trajectory)
        corners = np.asarray(traj.times_s)
        for t in (0.0, 0.7, 1.3, 2.9, 7.1, 100.0):
            p, v = traj.sample(t)
            p2, v2, a = traj.sample_acc(t)
            assert p.shape == v.shape == a.shape == (3,)
            np.testing.assert_allclose(p2, p, atol=1e-12)
            np.testing.assert_allclose(v2, v, atol=1e-12)
            if np.abs(corners - t).min() > 0.6:  # the velocity is the position's derivative, off the corners
                dt = 1e-6
                dp = (traj.sample(t + dt)[0] - traj.sample(t - dt)[0]) / (2 * dt)
                np.testing.assert_allclose(dp, v, atol=1e-4)
