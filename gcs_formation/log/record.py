"""The recorded time series of a flight: one row per control period, every path writes the same.

`simulate`, `fly`, `run` and a log reader all produce a `FlightRecord`; the summary metrics are
computed from it by one function (`metrics.summarize`), whichever path it came from. A `Recorder`
may stream each row, as it is written, to a `StepSink` (the MCAP log), so that every path logs
through the same code.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from gcs_formation.control import outputs as layout
from gcs_formation.control.outputs import O_E, O_FBAR, O_REST, O_SAT, O_SIN_D, O_THRUST, O_VD, O_XI1, O_XI2
from mavlink_dialect.compiled import kernel

# Event levels: the numbers of foxglove.Log, so that a log viewer shows them as such.
DEBUG, INFO, WARNING, ERROR, FATAL = 1, 2, 3, 4, 5

SHAPES: dict[str, tuple[int, ...]] = {
    "t_s": (), "meas": (12,), "cmd": (4,), "xi1": (6,), "xi2": (6,), "f_bar": (6,), "true_accel": (6,),
    "wind_enu": (3,), "p_ref": (3,), "offsets": (3,), "sin_d": (2,), "v_d": (3,), "error": (3,), "saturated": (),
    "resting": (), "true_state": (12,)}
"""Each per-step array of a FlightRecord, by name: its shape after the row (and, but for t_s and
p_ref, the vehicle) index; the one place that `Recorder` makes, grows and sizes them from."""

ARRAYS = tuple(SHAPES)
"""The per-step arrays of a FlightRecord, in one place for growing, trimming and logging them."""

_PER_ROW = {"t_s", "p_ref"}  # one per row, not one per vehicle
_BOOL = {"saturated", "resting"}
_FILL = {"true_accel": np.nan, "true_state": np.nan}  # unknown until a plant says; every other array starts at 0


def row_layout(name: str, n_vehicles: int) -> tuple[tuple[int, ...], type]:
    """Array `name` of a record of n vehicles: its shape after the row index, and its dtype."""
    return (*(() if name in _PER_ROW else (n_vehicles,)), *SHAPES[name]), bool if name in _BOOL else float


def _empty(name: str, rows: int, n_vehicles: int) -> np.ndarray:
    """Array `name` of a record: `rows` rows of n vehicles, at its starting value.

    Filled rather than `np.zeros`: numpy asks the kernel for huge pages only for the memory it
    fills itself, and a batch of 32 paper runs writes 420 MB of rows; on 4 KiB pages of zeros, their
    first-touch faults cost about as much as the writes (`benchmarks/bench_batch.py`)."""
    shape, dtype = row_layout(name, n_vehicles)
    a = np.empty((rows, *shape), dtype)
    a.fill(_FILL.get(name, 0))
    return a


def window_rows(n_vehicles: int, budget_bytes: int) -> int:
    """How many rows of an n-vehicle record fit in `budget_bytes` (at least 2)."""
    return max(2, budget_bytes // sum(_empty(name, 1, n_vehicles).nbytes for name in ARRAYS))


@dataclass(frozen=True)
class Event:
    """Something that happened during a run (arming, lift-off, failsafe, lost link, landing)."""

    t_s: float
    text: str
    level: int = INFO


@dataclass
class FlightRecord:
    """Arrays indexed [k, vehicle, ...]; ENU world, FLU body, SI units."""

    sysids: list[int]
    roles: list[str]
    leader: int
    frame: str
    t_s: np.ndarray
    meas: np.ndarray
    """(K, N, 12): pos_enu, vel_enu, euler (roll, pitch, yaw), omega_flu, as the controller saw them."""
    cmd: np.ndarray
    """(K, N, 4): thrust (N) and torque (N.m, FLU) sent for the period that follows."""
    xi1: np.ndarray
    xi2: np.ndarray
    f_bar: np.ndarray
    """(K, N, 6): nominal-model accelerations the estimators used (x, y, z, roll, pitch, yaw)."""
    true_accel: np.ndarray
    """(K, N, 6): the plant's true accelerations for the same state and input (NaN if unknown)."""
    wind_enu: np.ndarray
    p_ref: np.ndarray
    """(K, 3): the leader's reference position."""
    offsets: np.ndarray
    """(K, N, 3): each follower's desired distance L_d (zeros for the leader)."""
    sin_d: np.ndarray
    """(K, N, 2): the attitude references sin(phi_d), sin(theta_d)."""
    v_d: np.ndarray
    """(K, N, 3): the desired velocity (world) the position loop asked for."""
    error: np.ndarray
    """(K, N, 3): the position loop's own error: P - P_ref for the leader, L - L_d for a follower (with
    L_d lifted above the ground, so it differs from `metrics.tracking_errors` near the ground)."""
    saturated: np.ndarray
    resting: np.ndarray
    true_state: np.ndarray = None  # type: ignore[assignment]  # NaN of meas's shape when not given
    """(K, N, 12): the true state in `meas`'s layout, where sensors between the plant and the controller
    (`sitl_plant.physics.sensors`) made `meas` differ from it; NaN where `meas` is the state itself (no
    sensor model) or the truth is not known (a SITL vehicle's telemetry)."""
    estimation: bool = True
    first_k: int = 0
    """The flight's control period of row 0: more than 0 in a window whose earlier rows were folded
    away (`Recorder`'s `fold`)."""
    meta: dict = field(default_factory=dict)
    events: list[Event] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.true_state is None:
            self.true_state = np.full(self.meas.shape, np.nan)

    @property
    def n_vehicles(self) -> int:
        return len(self.sysids)

    @property
    def true_delta(self) -> np.ndarray:
        """True delta: the plant's acceleration minus the nominal model's (SPEC 6)."""
        return self.true_accel - self.f_bar

    def true_delta_xyz(self, rows: slice | np.ndarray) -> np.ndarray:
        """`true_delta`'s linear channels (x, y, z) at these rows only, the same numbers."""
        return self.true_accel[rows, :, 0:3] - self.f_bar[rows, :, 0:3]  # no copy of the other channels first

    @property
    def flown(self) -> np.ndarray:
        """(K, N, 12): the state the vehicles really flew, where known (`true_state`), else what the
        controller measured: what the formation's errors are scored on."""
        return self.meas if np.isnan(self.true_state[:, :, 0]).any() else self.true_state  # all rows, or none


class StepSink(Protocol):
    """Where a Recorder streams its rows and events as they happen (e.g. `log.McapLogger`).

    The Recorder never closes its sink: whoever made the sink owns it, because a run's events go on
    before and after the recorded part (connecting, landing). A sink may also have `tick()`, which
    the station calls every control period and while it waits, so that a log closes its chunk on
    wall time even when nothing is written (`log.McapLogger.tick`)."""

    def step(self, rec: FlightRecord, k: int) -> None:
        """Row k of `rec` has just been written."""

    def event(self, t_s: float, text: str, level: int = INFO) -> None: ...

    def close(self) -> None: ...


@kernel
def write_row(k: int, t_s: float, meas: np.ndarray, out: np.ndarray, true_accel: np.ndarray, wind_enu: np.ndarray,
               p_ref: np.ndarray, offsets: np.ndarray, T: np.ndarray, MEAS: np.ndarray, CMD: np.ndarray,
               XI1: np.ndarray, XI2: np.ndarray, FBAR: np.ndarray, TRUE: np.ndarray, WIND: np.ndarray,
               PREF: np.ndarray, OFF: np.ndarray, SIND: np.ndarray, VD: np.ndarray, ERR: np.ndarray,
               SAT: np.ndarray, REST: np.ndarray, true_state: np.ndarray, TS: np.ndarray) -> None:
    """Row k of a record (`Recorder._write`'s copies, compiled, element by element: numba's slice copies
    cost more than numpy's): the same values."""
    T[k] = t_s
    for j in range(3):
        PREF[k, j] = p_ref[j]
    for i in range(meas.shape[0]):
        for j in range(12):
            MEAS[k, i, j] = meas[i, j]
            TS[k, i, j] = true_state[i, j]
        for j in range(4):
            CMD[k, i, j] = out[i, O_THRUST + j]
        for j in range(6):
            XI1[k, i, j] = out[i, O_XI1 + j]
            XI2[k, i, j] = out[i, O_XI2 + j]
            FBAR[k, i, j] = out[i, O_FBAR + j]
            TRUE[k, i, j] = true_accel[i, j]
        for j in range(3):
            WIND[k, i, j] = wind_enu[i, j]
            OFF[k, i, j] = offsets[i, j]
            VD[k, i, j] = out[i, O_VD + j]
            ERR[k, i, j] = out[i, O_E + j]
        SIND[k, i, 0] = out[i, O_SIN_D]
        SIND[k, i, 1] = out[i, O_SIN_D + 1]
        SAT[k, i] = out[i, O_SAT] > 0.5
        REST[k, i] = out[i, O_REST] > 0.5


class Recorder:
    """Preallocated rows; `finish()` trims to what was written.

    With `fold`, the record is a window of `capacity` rows: when it is full, every row but the last
    is handed to `fold(rec, 0, capacity - 1)` (e.g. `metrics.Summary.add`) and dropped, and the last
    becomes row 0. A long flight's station then holds a bounded record (its log holds every row)."""

    def __init__(self, sysids: list[int], roles: list[str], leader: int, frame: str, capacity: int,
                 estimation: bool, sink: StepSink | None = None,
                 fold: Callable[[FlightRecord, int, int], None] | None = None) -> None:
        n = len(sysids)
        capacity = max(capacity, 2 if fold is not None else 1)
        self.k = 0
        self.sink = sink
        self.fold = fold
        self._rec = FlightRecord(sysids=list(sysids), roles=list(roles), leader=leader, frame=frame,
                                 **{name: _empty(name, capacity, n) for name in ARRAYS}, estimation=estimation)

    def append(self, t_s: float, meas: np.ndarray, out: np.ndarray, true_accel: np.ndarray | None,
               wind_enu: np.ndarray | None, p_ref: np.ndarray, offsets: np.ndarray,
               true_state: np.ndarray | None = None) -> None:
        r, k = self._rec, self.k
        if k >= len(r.t_s):
            if self.fold is not None:
                self._slide()
            else:
                self._grow()
            r, k = self._rec, self.k
        if (true_accel is not None and wind_enu is not None and true_state is not None and meas.dtype == np.float64
                and out.dtype == np.float64):
            # The in-process paths' row, in one compiled call (a batch of 32 runs spent an eighth of its time here).
            write_row(k, t_s, meas, out, true_accel, wind_enu, p_ref, offsets, r.t_s, r.meas, r.cmd, r.xi1, r.xi2,
                       r.f_bar, r.true_accel, r.wind_enu, r.p_ref, r.offsets, r.sin_d, r.v_d, r.error, r.saturated,
                       r.resting, true_state, r.true_state)
        else:
            self._write(r, k, t_s, meas, out, true_accel, wind_enu, p_ref, offsets, true_state)
        self.k += 1
        if self.sink is not None:
            self.sink.step(r, k)
        if k > 0 and (r.resting[k] != r.resting[k - 1]).any():
            for i in np.flatnonzero(r.resting[k] != r.resting[k - 1]):
                self.event(t_s, f"system id {r.sysids[i]}: {'touch-down' if r.resting[k, i] else 'lift-off'}")

    def rows_ahead(self, n: int) -> tuple[FlightRecord, int]:
        """The record and its next row's index, with room for n more rows: for a compiled loop that
        writes several periods' rows at once (`write_row`), then says so (`wrote`). Not for a window
        record or one with a sink, which see every row as it comes."""
        if self.fold is not None or self.sink is not None:
            raise ValueError("a windowed record, or one with a sink, takes its rows one at a time (append)")
        while self.k + n > len(self._rec.t_s):
            self._grow()
        return self._rec, self.k

    def wrote(self, n: int) -> None:
        """n rows were written from the next row on (`rows_ahead`): count them, and note each vehicle's
        touch-down and lift-off among them as `append` does, in the same order (by row, then vehicle)."""
        r, k0 = self._rec, self.k
        self.k += n
        lo = max(k0, 1)
        changed = r.resting[lo:self.k] != r.resting[lo - 1:self.k - 1]
        for j, i in zip(*np.nonzero(changed), strict=True):
            k = lo + j
            self.event(r.t_s[k], f"system id {r.sysids[i]}: {'touch-down' if r.resting[k, i] else 'lift-off'}")

    @staticmethod
    def _write(r: FlightRecord, k: int, t_s: float, meas: np.ndarray, out: np.ndarray, true_accel: np.ndarray | None,
               wind_enu: np.ndarray | None, p_ref: np.ndarray, offsets: np.ndarray,
               true_state: np.ndarray | None) -> None:
        r.t_s[k] = t_s
        r.true_state[k] = np.nan if true_state is None else true_state
        r.meas[k] = meas
        r.cmd[k] = out[:, layout.O_THRUST:layout.O_THRUST + 4]
        r.xi1[k] = out[:, layout.O_XI1:layout.O_XI1 + 6]
        r.xi2[k] = out[:, layout.O_XI2:layout.O_XI2 + 6]
        r.f_bar[k] = out[:, layout.O_FBAR:layout.O_FBAR + 6]
        r.true_accel[k] = np.nan if true_accel is None else true_accel  # a window's rows are reused
        r.wind_enu[k] = 0.0 if wind_enu is None else wind_enu
        r.p_ref[k] = p_ref
        r.offsets[k] = offsets
        r.sin_d[k] = out[:, layout.O_SIN_D:layout.O_SIN_D + 2]
        r.v_d[k] = out[:, layout.O_VD:layout.O_VD + 3]
        r.error[k] = out[:, layout.O_E:layout.O_E + 3]
        r.saturated[k] = out[:, layout.O_SAT] > 0.5
        r.resting[k] = out[:, layout.O_REST] > 0.5

    def event(self, t_s: float, text: str, level: int = INFO) -> None:
        """Note an event in the record and pass it to the sink."""
        self._rec.events.append(Event(float(t_s), text, level))
        if self.sink is not None:
            self.sink.event(t_s, text, level)

    def _grow(self) -> None:
        r = self._rec
        for name in ARRAYS:
            a = getattr(r, name)
            setattr(r, name, np.concatenate([a, _empty(name, len(a), r.n_vehicles)]))

    def _slide(self) -> None:
        r, last = self._rec, len(self._rec.t_s) - 1
        self.fold(r, 0, last)
        r.first_k += last
        for name in ARRAYS:
            a = getattr(r, name)
            a[0] = a[last]  # kept: the next row's touch-down / lift-off is told against it
        self.k = 1

    def finish(self) -> FlightRecord:
        r, k = self._rec, self.k
        for name in ARRAYS:
            setattr(r, name, getattr(r, name)[:k])
        return r


def split_runs(rec: FlightRecord, runs: list[tuple[list[int], list[str], list[Event]]]) -> list[FlightRecord]:
    """The records of runs flown side by side in one (a batched study, `simulate.simulate_batch`): run r
    is vehicles r * n to (r + 1) * n, given as (its system ids, its roles, its opening events). Each
    gets the touch-down and lift-off events `Recorder` would have noted flying it alone, in the same
    order (by period, then vehicle). The arrays are views of the batch's."""
    n = len(runs[0][0])
    out = []
    for r, (sysids, roles, opening) in enumerate(runs):
        cols = slice(r * n, (r + 1) * n)
        arrays = {name: getattr(rec, name) if name in _PER_ROW else getattr(rec, name)[:, cols] for name in ARRAYS}
        events = list(opening)
        resting = arrays["resting"]
        for k, i in zip(*np.nonzero(resting[1:] != resting[:-1]), strict=True):
            events.append(Event(float(rec.t_s[k + 1]), f"system id {sysids[i]}: "
                                f"{'touch-down' if resting[k + 1, i] else 'lift-off'}", INFO))
        out.append(FlightRecord(sysids=list(sysids), roles=list(roles), leader=rec.leader, frame=rec.frame,
                                **arrays, estimation=rec.estimation, first_k=rec.first_k, events=events))
    return out
