"""What calling a compiled kernel from Python costs, apart from its work: the figures behind issue 16's
small-fleet periods, where a lockstep turn is a dozen such calls on a few vehicles' numbers.

    python benchmarks/bench_kernel_calls.py [--json]

Each figure is the best of 5 loops of 100,000 calls, in microseconds per call, of kernels that do
nothing with their arguments:
- one array argument, then ten (numba's dispatcher types and unboxes each);
- returning nothing, a scalar, one new array, six new arrays (each is allocated and boxed into a
  NumPy array object), and six slices of one preallocated array;
- for scale: `np.empty(3)` from Python.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np
from numba import njit

N = 100_000


@njit(cache=True)
def _one(a):  # type: ignore[no-untyped-def]
    return None


@njit(cache=True)
def _ten(a, b, c, d, e, f, g, h, i, j):  # type: ignore[no-untyped-def]
    return None


@njit(cache=True)
def _scalar(a):  # type: ignore[no-untyped-def]
    return a.size


@njit(cache=True)
def _new1(a):  # type: ignore[no-untyped-def]
    return np.empty(3)


@njit(cache=True)
def _new6(a):  # type: ignore[no-untyped-def]
    return np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)


@njit(cache=True)
def _views6(a):  # type: ignore[no-untyped-def]
    return a[0:3], a[3:6], a[6:9], a[9:12], a[12:15], a[15:18]


def best_us(call: Callable[[], object]) -> float:
    call()  # compiled or loaded from the cache, outside the loops
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(N):
            call()
        best = min(best, time.perf_counter() - t)
    return round(best / N * 1e6, 3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args()
    x = np.zeros(18)
    figures = {
        "one_array_argument_us": best_us(lambda: _one(x)),
        "ten_array_arguments_us": best_us(lambda: _ten(x, x, x, x, x, x, x, x, x, x)),
        "returns_a_scalar_us": best_us(lambda: _scalar(x)),
        "returns_one_new_array_us": best_us(lambda: _new1(x)),
        "returns_six_new_arrays_us": best_us(lambda: _new6(x)),
        "returns_six_views_us": best_us(lambda: _views6(x)),
        "python_np_empty_3_us": best_us(lambda: np.empty(3)),
    }
    if args.json:
        print(json.dumps(figures))
        return
    print("| call | µs |")
    print("| --- | --- |")
    for name, us in figures.items():
        print(f"| {name.removesuffix('_us').replace('_', ' ')} | {us} |")


if __name__ == "__main__":
    main()
