"""The ground station's keys on the bus: trajectory, offsets, status, operator commands and replies.

    wind/<sysid>          skein.wind        the wind service -> plants (`sitl_plant.bus`)
    leader/trajectory     skein.trajectory  anyone -> the station: a new leader reference
    formation/offsets     skein.offsets     anyone -> the station: new follower offsets
    status                skein.status      the station -> operators, every status period
    command               skein.command     operator -> the station: hold, resume, land, offsets, trajectory
    reply                 skein.reply       the station -> operator: ok or the reason of a refusal
    alive/<role>/<zid>    liveliness tokens of the wind service and the station
"""

from __future__ import annotations

from dataclasses import dataclass

from sitl_plant.bus.keys import RunKeys

STATION_ENDPOINT = "tcp/127.0.0.1:7448"
"""Where the ground station listens by default, and where operator commands connect by default."""


@dataclass(frozen=True)
class StationKeys(RunKeys):
    """A run's keys with the ground station's own."""

    @property
    def trajectory(self) -> str:
        return f"{self.prefix}/leader/trajectory"

    @property
    def offsets(self) -> str:
        return f"{self.prefix}/formation/offsets"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def command(self) -> str:
        return f"{self.prefix}/command"

    @property
    def reply(self) -> str:
        return f"{self.prefix}/reply"
