"""A leader flown by someone else (a pilot, a mission, another program): the station flies only the
followers and takes the leader's state from its telemetry (issue 14).

The leader's telemetry comes to a UDP address of the station's (`--external-leader HOST:PORT`), pushed
there by whatever shares the vehicle: `sitl-plant --out`, MAVProxy's `--out`, mavlink-router, a PX4
`mavlink start -o`. The station only listens: a vehicle answers whoever sent to it last, and a station
that spoke would take the telemetry from the client that flies it. Only standard messages are read:
ATTITUDE and LOCAL_POSITION_NED (the state, converted once by `station.telemetry`), HEARTBEAT (arming,
state, mode), STATUSTEXT and EXTENDED_SYS_STATE (landed).

`ExternalLeaderLink` stands in for the leader's link as `shard.RemoteLeaderLink` does for a leader
flown by another shard: `remote`, never configured, armed, commanded or landed here, its socket the
`feed.wake` the fleet I/O waits on. Lockstep needs every vehicle's command, so it flies in real time.
"""

from __future__ import annotations

import socket
import time

import numpy as np

from gcs_formation.station.links import GCS_COMPID, GCS_SYSID, Frame, received, take_heartbeat
from gcs_formation.station.telemetry import split_enu, telemetry_enu
from mavlink_dialect import mavlink
from mavlink_dialect.px4_modes import mode_name

ON_GROUND_M = 0.02
"""Without EXTENDED_SYS_STATE: a leader this low counts as on the ground."""


class ExternalLeaderLink:
    """The leader's telemetry, received on `listen`; the newest state is its `frame` (time: the
    vehicle's time_boot_ms)."""

    remote = True
    signing = None
    sock = None

    def __init__(self, sysid: int, listen: tuple[str, int]) -> None:
        self.sysid = sysid
        self.listen = listen
        self.wake = socket.socket(socket.AF_INET6 if ":" in listen[0] else socket.AF_INET, socket.SOCK_DGRAM)
        self.wake.bind(listen)
        self.wake.setblocking(False)
        self.feed = self
        """The fleet I/O waits on `feed.wake` and then calls `poll`."""
        self.mav = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.mav.robust_parsing = True
        self.frame: Frame | None = None
        self.frames: dict[int, Frame] = {}
        self.frame_wall = 0.0
        self.heartbeat_wall = 0.0
        self.armed = False
        self.system_status = 0
        self.custom_mode = 0
        self.statustext: list[tuple[int, str]] = []
        self.mode_events: list[tuple[str, int]] = []
        self.params: dict[str, float] = {}
        self.acks: dict[int, int] = {}
        self.end_k = -1
        """No other shard says when to land (`RemoteLeaderLink`'s)."""
        self.keep = 64
        self.landed: bool | None = None
        """EXTENDED_SYS_STATE's MAV_LANDED_STATE_ON_GROUND, once it came."""
        self.landing = False
        """EXTENDED_SYS_STATE says MAV_LANDED_STATE_LANDING (or it is on the ground)."""
        self._att = None

    def poll(self) -> None:
        for m in received(self.wake, self.mav, self.sysid):
            self._handle(m)

    def _handle(self, m: object) -> None:
        kind = m.get_type()
        if kind == "HEARTBEAT":
            take_heartbeat(self, m)
            if m.custom_mode != self.custom_mode:
                # Not from the vehicle's own texts: a stock autopilot says its mode in the heartbeat only.
                self.statustext.append((mavlink.MAV_SEVERITY_INFO, f"flown in {mode_name(m.custom_mode)}"))
            self.custom_mode = m.custom_mode
        elif kind == "ATTITUDE":
            self._att = m
        elif kind == "LOCAL_POSITION_NED" and self._att is not None:
            self._complete(self._att, m)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed = m.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            self.landing = m.landed_state in (mavlink.MAV_LANDED_STATE_LANDING, mavlink.MAV_LANDED_STATE_ON_GROUND)
        elif kind == "STATUSTEXT":
            self.statustext.append((m.severity, m.text))

    def _complete(self, att: object, lpn: object) -> None:
        nan3 = [np.nan] * 3
        raw = np.array([[lpn.x, lpn.y, lpn.z, lpn.vx, lpn.vy, lpn.vz, att.roll, att.pitch, att.yaw,
                         att.rollspeed, att.pitchspeed, att.yawspeed, *nan3, *nan3, *nan3]])
        meas, acc, wind = split_enu(telemetry_enu(raw))
        on_ground = self.landed if self.landed is not None else bool(meas[0, 2] < ON_GROUND_M)
        now = time.monotonic()
        self.frame = Frame(int(lpn.time_boot_ms) * 1000, meas[0], acc[0], wind[0], on_ground)
        self.frame_wall = now

    def close(self) -> None:
        self.wake.close()

    # Nothing goes to the leader from here: someone else flies it.
    def wrench(self, *args: object) -> None:
        pass

    def resend_last(self) -> None:
        pass
