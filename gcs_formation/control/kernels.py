"""Small compiled helpers the controllers share: integrators with hold, clamps and norm limits, and the
3-vector products of the formation law without a BLAS call.

These helpers are plain compiled functions, and LLVM inlines them into their callers by itself: with
numba's `inline="always"` on them (and on the filters', the estimators' and the formation law's pieces)
a vehicle's update cost the same (`benchmarks/bench_controller.py`, one after the other, 2026-12-18),
while numba's own inlining copies a callee's IR at every call site: the in-process backstepping path's
cold compile took 60.6 and 63.2 s of CPU against 56.3 and 54.5 s without (`python
benchmarks/bench_compile.py --paths simulate:backstepping-hosm`, by turns). The backstepping loops
keep it (`backstepping.py`): without, the update cost 5 % to 20 % more."""

from __future__ import annotations

import math

import numpy as np
from numba import types
from numba.extending import intrinsic

from gcs_formation.control.outputs import M_CUT, M_THRSAT, M_TILTSAT
from mavlink_dialect.compiled import kernel


@kernel
def integrate(mem: np.ndarray, i: int, e: float, h: float, hold: bool) -> float:
    if not hold:
        mem[i] += e * h
    return mem[i]


@kernel
def copy_into(dst: np.ndarray, d0: int, src: np.ndarray, s0: int, n: int) -> None:
    """dst[d0:d0 + n] = src[s0:s0 + n], element by element: a numba slice copy checks shapes and
    overlap and costs about 10 ns against 1.5 ns, and a vehicle's update makes a dozen."""
    for j in range(n):
        dst[d0 + j] = src[s0 + j]


@kernel
def fill(dst: np.ndarray, d0: int, n: int, value: float) -> None:
    """dst[d0:d0 + n] = value, element by element (`copy_into`)."""
    for j in range(n):
        dst[d0 + j] = value


@kernel
def limit_norm_inplace(v: np.ndarray, vmax: float) -> bool:
    """Scale the 3-vector v down to the norm vmax, in place; True when it was limited."""
    n = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
    if n > vmax:
        s = vmax / n
        for j in range(3):
            v[j] = v[j] * s
        return True
    return False


@kernel
def clamp(x: float, lo: float, hi: float) -> tuple[float, bool]:
    if x < lo:
        return lo, True
    if x > hi:
        return hi, True
    return x, False


@kernel
def saturated_before(mem: np.ndarray) -> bool:
    return mem[M_CUT] > 0.5 or mem[M_TILTSAT] > 0.5 or mem[M_THRSAT] > 0.5


@intrinsic
def fma(typingctx, a, b, c):  # type: ignore[no-untyped-def]  # numba's typing protocol
    """a * b + c rounded once (LLVM's fma): compiled code only."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.fma(*args)

    return sig, codegen


@kernel
def mat_vec_row(R: np.ndarray, i: int, v0: float, v1: float, v2: float) -> float:
    """Row i of R @ v for a 3 x 3 R, with the roundings of the BLAS product (OpenBLAS's dgemv) that
    numba called for it before: fma(r2, v2, fma(r0, v0, r1 v1)), the same bits without the call and
    its copies (`tests/test_formation.py` holds `mat_vec` to `@`)."""
    return fma(R[i, 2], v2, fma(R[i, 0], v0, R[i, 1] * v1))


@kernel
def mat_vec(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R @ v for a 3 x 3 R (`mat_vec_row`)."""
    out = np.empty(3)
    for i in range(3):
        out[i] = mat_vec_row(R, i, v[0], v[1], v[2])
    return out


@kernel
def mat_t_vec_row(R: np.ndarray, i: int, v0: float, v1: float, v2: float) -> float:
    """Row i of R^T @ v for a 3 x 3 R, summed in order, as numba's product of the transposed view sums it."""
    return R[0, i] * v0 + R[1, i] * v1 + R[2, i] * v2


@kernel
def mat_t_vec(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R^T @ v for a 3 x 3 R (`mat_t_vec_row`)."""
    out = np.empty(3)
    for i in range(3):
        out[i] = mat_t_vec_row(R, i, v[0], v[1], v[2])
    return out


@kernel
def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (numba's np.cross, without its general-shape machinery)."""
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out
