"""Timed-waypoint references: straight segments at constant speed, holding after the last point.

Used for the leader's path (SPEC 6) and for time-varying formation offsets (Assumption 2).

With `blend_s > 0` every velocity change (the corners, the start from rest and the stop at the
last point) is spread over a window of blend_s centred on the waypoint's time with a minimum-jerk
profile, s(u) = 10u^3 - 15u^4 + 6u^5: the velocity is continuous, the acceleration and jerk are
bounded, and the path rejoins the straight segments outside the windows. At a corner the blended
path passes 0.078125 * blend * |v_out - v_in| from the waypoint (`corner_deviation_m`).
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

_S_HALF = 0.078125
"""Integral of s(u) over [0, 1/2]: the corner cut, per unit of blend time and velocity change."""


def _blend(u: float) -> tuple[float, float, float]:
    """Minimum-jerk step: S(u) = integral of s, s(u), s'(u), for u in [0, 1]."""
    u2 = u * u
    u3 = u2 * u
    big_s = u3 * u * (2.5 - 3.0 * u + u2)
    s = u3 * (10.0 - 15.0 * u + 6.0 * u2)
    ds = 30.0 * u2 * (1.0 - 2.0 * u + u2)
    return big_s, s, ds


@runtime_checkable
class Trajectory(Protocol):
    """A reference in time (world ENU, m, m/s, m/s^2): what the leader tracks, what an offset follows.

    Implementation: `WaypointTrajectory`; `tests/test_interfaces.py` holds implementations to it."""

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) at t_s."""
        ...

    def sample_acc(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) at t_s."""
        ...


class WaypointTrajectory:
    """Piecewise-linear P(t) through (t_k, p_k), optionally with minimum-jerk corner blends."""

    def __init__(self, times_s: Sequence[float], points: Sequence[Sequence[float]], blend_s: float = 0.0) -> None:
        if len(times_s) == 0 or len(times_s) != len(points):
            raise ValueError("a trajectory needs one or more waypoints, one time per point")
        t = [float(x) for x in times_s]
        if not all(math.isfinite(x) for x in t):
            raise ValueError("waypoint times must be finite")
        if any(b <= a for a, b in itertools.pairwise(t)):
            raise ValueError(f"waypoint times must increase strictly, got {t}")
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
            raise ValueError("each waypoint needs 3 finite coordinates")
        if not (math.isfinite(blend_s) and blend_s >= 0.0):
            raise ValueError(f"blend_s must be >= 0, got {blend_s}")
        self.times_s = t
        self.points = p
        self.blend_s = float(blend_s)
        dt = np.diff(np.asarray(t))
        self._vel = np.diff(p, axis=0) / dt[:, None] if len(t) > 1 else np.zeros((0, 3))
        # Velocity before waypoint k and after it (at rest before the first and after the last).
        zero = np.zeros((1, 3))
        self._v_in = np.concatenate([zero, self._vel])
        self._v_out = np.concatenate([self._vel, zero])
        # Blend windows, never wider than the segments on either side (so that they never overlap).
        seg = np.concatenate([[np.inf], dt, [np.inf]])
        self._tau = np.minimum(self.blend_s, np.minimum(seg[:-1], seg[1:])) if self.blend_s > 0 else np.zeros(len(t))

    @classmethod
    def constant(cls, point: Sequence[float]) -> WaypointTrajectory:
        return cls([0.0], [point])

    def _linear(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        t = self.times_s
        if t_s <= t[0] or len(t) == 1:
            return self.points[0].copy(), np.zeros(3)
        if t_s >= t[-1]:
            return self.points[-1].copy(), np.zeros(3)
        k = bisect.bisect_right(t, t_s) - 1
        v = self._vel[k]
        return self.points[k] + v * (t_s - t[k]), v.copy()

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at time t_s (before the first waypoint: held at the first)."""
        p, v, _ = self.sample_acc(t_s)
        return p, v

    def sample_acc(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration at t_s."""
        if self.blend_s <= 0.0:
            p, v = self._linear(t_s)
            return p, v, np.zeros(3)
        k = min(range(len(self.times_s)), key=lambda i: abs(self.times_s[i] - t_s))
        tau = self._tau[k]
        t_a = self.times_s[k] - 0.5 * tau
        if tau <= 0.0 or not t_a <= t_s <= t_a + tau:
            if k == 0 and t_s < self.times_s[0]:
                return self.points[0].copy(), np.zeros(3), np.zeros(3)
            p, v = self._linear(t_s)
            return p, v, np.zeros(3)
        u = (t_s - t_a) / tau
        v_in, dv = self._v_in[k], self._v_out[k] - self._v_in[k]
        big_s, s, ds = _blend(u)
        p_a = self.points[k] - 0.5 * tau * v_in
        return p_a + v_in * (t_s - t_a) + dv * tau * big_s, v_in + dv * s, dv * ds / tau

    @property
    def corner_deviation_m(self) -> float:
        """Largest distance between the blended path and a waypoint (0 without blending)."""
        if self.blend_s <= 0.0:
            return 0.0
        dev = _S_HALF * self._tau * np.linalg.norm(self._v_out - self._v_in, axis=1)
        return float(dev.max())

    def as_dict(self) -> dict[str, object]:
        return {"times_s": list(self.times_s), "points": self.points.tolist(), "blend_s": self.blend_s}
