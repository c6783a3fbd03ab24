"""The key expressions of one run, all under ``skein/<run>/``: the wind and the liveliness tokens."""

from __future__ import annotations

import re
from dataclasses import dataclass

from sitl_plant.bus.envelope import BusConfigError

DEFAULT_RUN_ID = "default"

_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_run_id(run_id: str) -> str:
    # One key chunk: no '/', and none of Zenoh's wildcard or verbatim characters ('*', '$', '?', '#').
    if not isinstance(run_id, str) or not _RUN_ID.match(run_id):
        raise BusConfigError(f"run id must be 1-64 characters of A-Z a-z 0-9 _ . -, got {run_id!r}")
    return run_id


@dataclass(frozen=True)
class RunKeys:
    """The key expressions of one run, all under ``skein/<run>/``: what every bus user shares."""

    run_id: str

    def __post_init__(self) -> None:
        check_run_id(self.run_id)

    @property
    def prefix(self) -> str:
        return f"skein/{self.run_id}"

    def wind(self, sysid: int) -> str:
        return f"{self.prefix}/wind/{int(sysid)}"

    def alive(self, role: str, zid: str) -> str:
        """Liveliness token of one service instance (`role` = wind, station)."""
        return f"{self.prefix}/alive/{role}/{zid}"

    def alive_all(self, role: str) -> str:
        return f"{self.prefix}/alive/{role}/*"
