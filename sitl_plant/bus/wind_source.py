"""A `WindSource` fed by the Zenoh wind broadcast (`skein/<run>/wind/<sysid>`, schema `skein.wind`).

What travels is the wind *model* of one vehicle (WindParams, seed, and the simulated time `from_t_s`
from which it applies), never samples by arrival time. `wind_enu(t, pos)` evaluates, for each
vehicle, the newest model with from_t_s <= t with `PaperWind` keyed by (seed, system id), so a
vehicle flies exactly the air of the in-process path. Earlier models stay for earlier times (a reset
back to t = 0 flies the same air again). Before any model applies, the fallback source does.

Determinism: a model applies to every query at or after its from_t_s *once it has arrived*. A
lockstep plant should therefore `wait_for_models` before its first step; a model that arrives after
the plant has passed its from_t_s is applied from then on and reported as late.

The service's liveliness tokens (`skein/<run>/alive/wind/*`) tell when it goes away: the last models
are kept (they are defined for all future times anyway), the loss is reported once, and the return
once.
"""

from __future__ import annotations

import bisect
import logging
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import zenoh

from sitl_plant.bus.envelope import PayloadError, Reporter
from sitl_plant.bus.keys import RunKeys
from sitl_plant.bus.session import open_session
from sitl_plant.bus.wind import WindModel, parse_wind
from sitl_plant.physics.wind import NoWind, PaperWind, WindSource

_log = logging.getLogger(__name__)


@dataclass
class _Segment:
    """The wind between two consecutive model start times: one PaperWind per seed, plus fallback rows."""

    lo: float
    hi: float
    groups: list[tuple[PaperWind, np.ndarray]]
    fallback_rows: np.ndarray
    whole: PaperWind | None
    """Set when one PaperWind covers every vehicle in order: returned as is (bit-identical)."""


class ZenohWind:
    """Wind for the vehicles `sysids` of one plant process, from the run's wind broadcast.

    Thread-safe: Zenoh callbacks only queue models; the plant's thread applies them in `wind_enu`.
    """

    def __init__(self, session: zenoh.Session, run_id: str, sysids: Sequence[int],
                 fallback: WindSource | None = None, report: Callable[[str], None] | None = None,
                 max_models: int = 64) -> None:
        if not sysids or len(set(sysids)) != len(sysids):
            raise ValueError("ZenohWind needs one distinct system id per vehicle")
        self.keys = RunKeys(run_id)
        self.sysids = [int(s) for s in sysids]
        self._row = {s: i for i, s in enumerate(self.sysids)}
        self._fallback: WindSource = fallback if fallback is not None else NoWind()
        self._report = Reporter(report, _log)
        self._max_models = max_models
        self._session = session
        self._owns_session = False
        self._cond = threading.Condition()
        self._pending: list[WindModel] = []
        self._received: set[int] = set()
        self._models: list[list[WindModel]] = [[] for _ in self.sysids]
        self._segment: _Segment | None = None
        self._t_last = 0.0
        self._alive: set[str] = set()
        self._lost = False
        self._subs = [session.declare_subscriber(self.keys.wind(s), self._on_wind) for s in self.sysids]
        # history=True: a service already up is seen at once, not only when it next changes.
        self._subs.append(session.liveliness().declare_subscriber(self.keys.alive_all("wind"), self._on_alive,
                                                                  history=True))

    @classmethod
    def open(cls, config: zenoh.Config, run_id: str, sysids: Sequence[int], **kwargs: object) -> ZenohWind:
        """With a session of its own, closed by `close`."""
        session = open_session(config)
        try:
            wind = cls(session, run_id, sysids, **kwargs)  # type: ignore[arg-type]
        except Exception:
            session.close()
            raise
        wind._owns_session = True
        return wind

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        if self._owns_session:
            self._session.close()

    def __enter__(self) -> ZenohWind:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- Zenoh callbacks (Zenoh's threads) -------------------------------------------------------------

    def _on_wind(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        try:
            sysid = int(key.rsplit("/", 1)[1])
            model = parse_wind(sample.payload.to_bytes(), sysid)
        except (PayloadError, ValueError) as exc:
            self._report(f"wind: refused a payload on {key} ({exc}); keeping the last good model", topic=key)
            return
        with self._cond:
            self._pending.append(model)
            self._received.add(sysid)
            self._cond.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        message = None
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                if not self._alive and self._lost:
                    message = "wind: the wind service is back"
                    self._lost = False
                self._alive.add(key)
            else:
                self._alive.discard(key)
                if not self._alive and not self._lost:
                    self._lost = True
                    message = "wind: the wind service went away; keeping the last wind models"
        if message is not None:
            self._report(message)

    # --- queries ---------------------------------------------------------------------------------

    @property
    def service_alive(self) -> bool:
        with self._cond:
            return bool(self._alive)

    def wait_for_models(self, timeout_s: float) -> bool:
        """Block until every vehicle has received a model (True) or timeout_s has passed (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: len(self._received) == len(self.sysids), timeout=timeout_s)

    def missing(self) -> list[int]:
        """System ids that have no model yet (they fly the fallback)."""
        with self._cond:
            return [s for s in self.sysids if s not in self._received]

    def models(self, sysid: int) -> list[WindModel]:
        """The models applied so far for a vehicle, by from_t_s (call from the plant's thread)."""
        return list(self._models[self._row[sysid]])

    def set_fallback(self, fallback: WindSource) -> None:
        """The wind of vehicles with no applicable model (e.g. the plant's configured wind)."""
        self._fallback = fallback
        self._segment = None

    def wind_enu(self, t_s: float, pos_enu: np.ndarray) -> np.ndarray:
        if self._pending:  # a racy read is fine: a model missed now is taken at the next call
            self._apply_pending()
        self._t_last = t_s
        seg = self._segment
        if seg is None or not seg.lo <= t_s < seg.hi:
            seg = self._segment = self._build_segment(t_s)
        if seg.whole is not None:
            return seg.whole.wind_enu(t_s, pos_enu)
        pos = np.asarray(pos_enu)
        out = np.empty((len(self.sysids), 3))
        if len(seg.fallback_rows):
            out[seg.fallback_rows] = self._fallback.wind_enu(t_s, pos)[seg.fallback_rows]
        for wind, rows in seg.groups:
            out[rows] = wind.wind_enu(t_s, pos[rows])
        return out

    # --- internals (the plant's thread) --------------------------------------------------------------

    def _apply_pending(self) -> None:
        with self._cond:
            pending, self._pending = self._pending, []
        changed = False
        for m in pending:
            models = self._models[self._row[m.sysid]]
            starts = [x.from_t_s for x in models]
            k = bisect.bisect_left(starts, m.from_t_s)
            if k < len(models) and models[k].from_t_s == m.from_t_s:
                if models[k] == m:
                    continue  # the periodic repeat of a model we have
                models[k] = m
                self._report(f"wind: system id {m.sysid}: the model from t = {m.from_t_s:g} s was replaced")
            else:
                models.insert(k, m)
                if len(models) > self._max_models:
                    dropped = models.pop(0)
                    self._report(f"wind: system id {m.sysid}: more than {self._max_models} models, "
                                 f"dropped the one from t = {dropped.from_t_s:g} s", topic=f"drop{m.sysid}")
            changed = True
            if m.from_t_s < self._t_last:
                self._report(f"wind: system id {m.sysid}: the model from t = {m.from_t_s:g} s arrived at sim "
                             f"t = {self._t_last:g} s; it applies from now on (the run is not reproducible)")
        if changed:
            self._segment = None

    def _build_segment(self, t_s: float) -> _Segment:
        starts = sorted({m.from_t_s for models in self._models for m in models})
        k = bisect.bisect_right(starts, t_s)
        lo = starts[k - 1] if k > 0 else -math.inf
        hi = starts[k] if k < len(starts) else math.inf
        by_seed: dict[int, list[tuple[int, WindModel]]] = {}
        fallback_rows = []
        for i, models in enumerate(self._models):
            j = bisect.bisect_right([m.from_t_s for m in models], t_s)
            if j == 0:
                fallback_rows.append(i)
            else:
                by_seed.setdefault(models[j - 1].seed, []).append((i, models[j - 1]))
        groups = []
        for seed, rows in by_seed.items():
            wind = PaperWind([m.params for _, m in rows], seed, keys=[self.sysids[i] for i, _ in rows])
            groups.append((wind, np.array([i for i, _ in rows], dtype=np.int64)))
        whole = groups[0][0] if len(groups) == 1 and not fallback_rows else None
        return _Segment(lo, hi, groups, np.array(fallback_rows, dtype=np.int64), whole)
