"""The station's side of the bus: it subscribes to trajectories, offsets and operator commands, and
publishes its status and replies.

Zenoh's callbacks only validate and queue, and the control loop calls `poll()` (non-blocking) once
per period and applies what it gets with `payloads.apply_update`."""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import zenoh

from gcs_formation.bus.keys import StationKeys
from gcs_formation.bus.payloads import Command, Update, check_status, parse_command, parse_offsets, parse_trajectory
from gcs_formation.bus.security import expected_station_peer
from sitl_plant.bus.envelope import (
    PayloadError,
    Reporter,
    decode,
    encode,
    envelope,
    string,
)
from sitl_plant.bus.session import open_session
from sitl_plant.bus.wind import parse_wind

if TYPE_CHECKING:  # the controller pulls in the compiled cascade; operator commands do not need it
    pass


_log = logging.getLogger(__name__)


class StationBus:
    """The ground station's end of the bus. Zenoh callbacks validate and queue; `poll()` hands the
    control loop what arrived since the last call. Bad payloads are refused and reported; nothing
    reaches the controller unless valid.

    `wind_sysids`: also watch the wind broadcast of these vehicles, so that the station can log it;
    each distinct model is handed over once (the service repeats them at 2 Hz)."""

    def __init__(self, session: zenoh.Session, run_id: str, report: Callable[[str], None] | None = None,
                 keep_replies: int = 128, wind_sysids: Sequence[int] = ()) -> None:
        self.keys = StationKeys(run_id)
        self._session = session
        self._owns_session = False
        self._report = Reporter(report, _log)
        self._queue: queue.SimpleQueue[Update] = queue.SimpleQueue()
        self._lock = threading.Lock()
        # Command ids seen -> their encoded reply (None while pending): a client re-sends a command
        # until answered, and must get the same answer, not a second execution.
        self._answers: OrderedDict[str, bytes | None] = OrderedDict()
        self._keep = keep_replies
        self._status_pub = session.declare_publisher(self.keys.status)
        self._reply_pub = session.declare_publisher(self.keys.reply)
        self._subs = [session.declare_subscriber(self.keys.trajectory, self._on_trajectory),
                      session.declare_subscriber(self.keys.offsets, self._on_offsets),
                      session.declare_subscriber(self.keys.command, self._on_command)]
        self._winds_seen: set[bytes] = set()
        self._subs += [session.declare_subscriber(self.keys.wind(s), self._on_wind) for s in wind_sysids]
        self._token = session.liveliness().declare_token(self.keys.alive("station", str(session.info.zid())))
        self._peers_reported: set[str] = set()
        self._links = session.info.declare_link_events_listener(self._on_link, history=True)

    @classmethod
    def open(cls, config: zenoh.Config, run_id: str, **kwargs: Any) -> StationBus:
        session = open_session(config)
        try:
            bus = cls(session, run_id, **kwargs)
        except Exception:
            session.close()
            raise
        bus._owns_session = True
        return bus

    @property
    def session(self) -> zenoh.Session:
        """The Zenoh session it runs on (others may declare on it too, e.g. the shards' leader state)."""
        return self._session

    def close(self) -> None:
        self._links.undeclare()
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        self._token.undeclare()
        self._status_pub.undeclare()
        self._reply_pub.undeclare()
        if self._owns_session:
            self._session.close()

    def __enter__(self) -> StationBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_link(self, event: zenoh.LinkEvent) -> None:
        """A secure bus: report once each peer linked to the station with a certificate of a role the
        station does not expect (a plant's): Zenoh's access control drops its commands, trajectories
        and offsets; the report names its certificate and address."""
        if event.kind != zenoh.SampleKind.PUT:
            return
        link = event.link
        ident = link.auth_identifier
        if not ident or expected_station_peer(ident):
            return
        who = f"{ident} at {str(link.dst).split('/', 1)[-1]} (zid {link.zid})"
        with self._lock:
            if who in self._peers_reported:
                return
            self._peers_reported.add(who)
        self._report(f"bus: refused: {who} may not send commands, trajectories or offsets (its role is not "
                     "operator); Zenoh's access control drops them", topic=f"peer:{who}")

    def _receive(self, sample: zenoh.Sample, parse: Callable[[bytes], Update]) -> Update | None:
        if sample.kind != zenoh.SampleKind.PUT:
            return None
        key = str(sample.key_expr)
        try:
            return parse(sample.payload.to_bytes())
        except PayloadError as exc:
            self._report(f"bus: refused a payload on {key}: {exc}", topic=key)
            return None

    def _on_trajectory(self, sample: zenoh.Sample) -> None:
        update = self._receive(sample, parse_trajectory)
        if update is not None:
            self._queue.put(update)

    def _on_offsets(self, sample: zenoh.Sample) -> None:
        update = self._receive(sample, parse_offsets)
        if update is not None:
            self._queue.put(update)

    def _on_wind(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        with self._lock:
            if data in self._winds_seen:
                return
        try:
            model = parse_wind(data, int(key.rsplit("/", 1)[1]))
        except (PayloadError, ValueError) as exc:
            self._report(f"bus: refused a wind payload on {key}: {exc}", topic=key)
            return
        with self._lock:
            if len(self._winds_seen) < 4096:  # bounded: a flood of distinct models is not remembered forever
                self._winds_seen.add(data)
        self._queue.put(model)

    def _on_command(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        data = sample.payload.to_bytes()
        try:
            cmd = parse_command(data)
        except PayloadError as exc:
            self._report(f"bus: refused a command: {exc}", topic=self.keys.command)
            self._refuse_unparsable(data, str(exc))
            return
        with self._lock:
            if cmd.id in self._answers:
                answer = self._answers[cmd.id]
                if answer is not None:
                    self._reply_pub.put(answer)
                return
            self._answers[cmd.id] = None
            while len(self._answers) > self._keep:
                self._answers.popitem(last=False)
        self._queue.put(cmd)

    def _refuse_unparsable(self, data: bytes, reason: str) -> None:
        # Answer a malformed command if it has a usable id, so the operator sees why, not a timeout.
        try:
            obj = decode(data, "command")
            cid = string(obj.get("id"), "command.id", 64)
        except PayloadError:
            return
        name = obj.get("command") if isinstance(obj.get("command"), str) else ""
        self._reply_pub.put(encode("reply", {"id": cid, "command": name[:32], "ok": False, "reason": reason}))

    def poll(self) -> list[Update]:
        """Everything that arrived since the last call, in order; never blocks."""
        if self._queue.empty():  # the common case, every control period
            return []
        out: list[Update] = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(self._queue.get_nowait())
        return out

    def reply(self, command: Command, ok: bool, reason: str = "") -> None:
        data = encode("reply", {"id": command.id, "command": command.command, "ok": bool(ok),
                                "reason": reason[:1024]})
        with self._lock:
            self._answers[command.id] = data
        self._reply_pub.put(data)

    def publish_status(self, status: dict[str, Any]) -> None:
        """`status`: ``t_s``, ``state``, ``vehicles`` = [{sysid, link_ok, armed, mode, pos_enu_m,
        formation_error_m (None for the leader), role?}]. Checked before sending (PayloadError)."""
        body = {**status, "wall_time_s": status.get("wall_time_s", time.time())}
        check_status(envelope("status", body))
        self._status_pub.put(encode("status", body))
