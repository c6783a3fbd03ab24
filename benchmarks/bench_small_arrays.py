"""What a small array costs in a compiled kernel: the figures behind the controller's scratch rows
(`backstepping.position_setpoint`, `inner_loops`) and `frames.rotation_zyx`'s element-by-element fill.

    python benchmarks/bench_small_arrays.py [--json]

Each figure is the best of 5 loops of 1,000,000 calls, in ns per call:
- a 3-vector made on the heap (`np.empty(3)`) and filled, against the same writes into one scratch row;
- a 3 x 3 matrix built as `np.array` of nested lists (as `rotation_zyx` did), against `np.empty((3, 3))`
  filled element by element (as it does now), against `rotation_zyx` itself; the angles vary per call.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable

import numpy as np
from numba import njit

from mavlink_dialect.frames import rotation_zyx

N = 1_000_000


@njit
def _heap_vectors(n: int, x: float) -> float:
    s = 0.0
    for i in range(n):
        a = np.empty(3)
        a[0], a[1], a[2] = x + i, x, x
        s += a[0] + a[1]
    return s


@njit
def _scratch_vectors(n: int, x: float) -> float:
    s = 0.0
    a = np.empty(3)
    for i in range(n):
        a[0], a[1], a[2] = x + i, x, x
        s += a[0] + a[1]
    return s


@njit
def _nested(r: float, p: float, y: float) -> np.ndarray:
    cf, sf, ct, st, cp, sp = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
                     [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
                     [-st, ct * sf, ct * cf]])


@njit
def _matrices(make: Callable[[float, float, float], np.ndarray], n: int) -> float:
    """n matrices of `make` (a compiled function, called directly), the angles varying per call."""
    s = 0.0
    for i in range(n):
        s += make(0.1 + i * 1e-9, 0.2 + i * 1e-9, 0.3 + i * 1e-9)[0, 1]
    return s


def _best_ns(run: Callable[[], float]) -> float:
    run()  # compiled, not timed
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return best / N * 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = {"heap_vector_ns": _best_ns(lambda: _heap_vectors(N, 1.0)),
           "scratch_vector_ns": _best_ns(lambda: _scratch_vectors(N, 1.0)),
           "nested_array_matrix_ns": _best_ns(lambda: _matrices(_nested, N)),
           "rotation_zyx_ns": _best_ns(lambda: _matrices(rotation_zyx, N))}
    if args.json:
        print(json.dumps({k: round(v, 1) for k, v in out.items()}))
        return
    print(f"3-vector: heap {out['heap_vector_ns']:.1f} ns, scratch row {out['scratch_vector_ns']:.1f} ns per call; "
          f"3 x 3 rotation: nested np.array {out['nested_array_matrix_ns']:.1f} ns, "
          f"rotation_zyx (filled) {out['rotation_zyx_ns']:.1f} ns per call")


if __name__ == "__main__":
    main()
