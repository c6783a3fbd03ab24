"""Generated formations for big runs: N followers in a named shape, a given spacing apart.

Offsets are L_d in the leader's frame (formation.py's convention): +x behind the leader, +y to its
right, +z below it. Every shape keeps each follower at least `spacing_m` from the leader and from
every other follower, so that a generated formation is collision-free by construction.

    grid   rows of ceil(sqrt(N)) behind the leader, centred on its track
    vee    two arms trailing back at +-45 degrees, alternating right and left
    line   line abreast with the leader, alternating right and left
    ring   a circle around the leader (radius at least one spacing)
"""

from __future__ import annotations

import math

import numpy as np

SHAPES = ("grid", "vee", "line", "ring")
MAX_FOLLOWERS = 253
"""System ids 1..254 minus the leader's: MAVLink's 255 is the ground station's."""


class ShapeError(ValueError):
    """An impossible generated formation, e.g. an unknown shape or a zero spacing."""


def formation_offsets(shape: str, n: int, spacing_m: float) -> np.ndarray:
    """(n, 3) offsets L_d [m], leader frame, for `n` followers in `shape`."""
    if shape not in SHAPES:
        raise ShapeError(f"unknown shape {shape!r}; choose one of {', '.join(SHAPES)}")
    if not 1 <= n <= MAX_FOLLOWERS:
        raise ShapeError(f"followers: must be 1 to {MAX_FOLLOWERS}, got {n}")
    if not (math.isfinite(spacing_m) and spacing_m > 0.0):
        raise ShapeError(f"spacing: must be a positive number of metres, got {spacing_m}")
    k = np.arange(n)
    out = np.zeros((n, 3))
    if shape == "grid":
        cols = math.ceil(math.sqrt(n))
        out[:, 0] = (k // cols + 1) * spacing_m
        out[:, 1] = (k % cols - (cols - 1) / 2.0) * spacing_m
    elif shape in ("vee", "line"):
        rank = k // 2 + 1  # pairs, one on each side
        side = np.where(k % 2 == 0, 1.0, -1.0)
        if shape == "vee":  # arm step `spacing` along 45-degree arms
            out[:, 0] = rank * spacing_m / math.sqrt(2.0)
            out[:, 1] = side * rank * spacing_m / math.sqrt(2.0)
        else:
            out[:, 1] = side * rank * spacing_m
    else:  # ring: neighbours one spacing apart along the chord, and no closer than that to the leader
        radius = max(spacing_m, spacing_m / (2.0 * math.sin(math.pi / n))) if n > 1 else spacing_m
        a = 2.0 * math.pi * k / n
        out[:, 0] = radius * np.cos(a)
        out[:, 1] = radius * np.sin(a)
    return out


def min_separation_m(offsets: np.ndarray) -> float:
    """The smallest distance between two slots, the leader's (the origin) included."""
    pts = np.vstack([np.zeros((1, 3)), offsets])
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    d[np.diag_indices_from(d)] = np.inf
    return float(d.min())
