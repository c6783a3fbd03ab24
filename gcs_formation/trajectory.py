"""Timed-waypoint references: straight segments at constant speed, holding after the last point.

Used for the leader's path (SPEC 6) and for time-varying formation offsets (Assumption 2).
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence

import numpy as np


class WaypointTrajectory:
    """Piecewise-linear P(t) through (t_k, p_k); dP/dt is the segment's constant velocity."""

    def __init__(self, times_s: Sequence[float], points: Sequence[Sequence[float]]) -> None:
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
        self.times_s = t
        self.points = p
        dt = np.diff(np.asarray(t))
        self._vel = np.diff(p, axis=0) / dt[:, None] if len(t) > 1 else np.zeros((0, 3))

    @classmethod
    def constant(cls, point: Sequence[float]) -> WaypointTrajectory:
        return cls([0.0], [point])

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at time t_s (before the first waypoint: held at the first)."""
        t = self.times_s
        if t_s <= t[0] or len(t) == 1:
            return self.points[0].copy(), np.zeros(3)
        if t_s >= t[-1]:
            return self.points[-1].copy(), np.zeros(3)
        k = bisect.bisect_right(t, t_s) - 1
        v = self._vel[k]
        return self.points[k] + v * (t_s - t[k]), v.copy()

    def as_dict(self) -> dict[str, list]:
        return {"times_s": list(self.times_s), "points": self.points.tolist()}
