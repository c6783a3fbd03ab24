"""The wind broadcast's payload (`skein.wind` on ``skein/<run>/wind/<sysid>``): a model, not samples."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from sitl_plant.bus.envelope import PayloadError, boolean, check_keys, decode, encode, integer, number
from sitl_plant.physics.wind import WindParams

WIND_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the wind service listens by default, and where plants connect by default."""


def plant_acl(run_id: str) -> dict[str, Any]:
    """A plant's access control on a secure bus: the wind comes in from the wind service only."""
    from sitl_plant.bus.keys import RunKeys
    from sitl_plant.bus.tls import access_control

    prefix = RunKeys(run_id).prefix
    return access_control(prefix, {f"{prefix}/wind/*": ["wind"]}, ["plant", "wind"])

_WIND_FIELDS = tuple(f.name for f in fields(WindParams))

SEED_MAX = 2**63 - 1


@dataclass(frozen=True)
class WindModel:
    """One vehicle's wind from simulated time `from_t_s` on: the model, not samples, so that what
    the plant flies does not depend on when the broadcast arrives."""

    sysid: int
    seed: int
    from_t_s: float
    params: WindParams


def wind_body(m: WindModel) -> dict[str, Any]:
    return {"sysid": m.sysid, "seed": m.seed, "from_t_s": m.from_t_s,
            "model": {name: getattr(m.params, name) for name in _WIND_FIELDS}}


def encode_wind(m: WindModel) -> bytes:
    return encode("wind", wind_body(m))


def parse_wind(data: bytes | bytearray | memoryview, sysid: int | None = None) -> WindModel:
    """A `skein.wind` payload -> `WindModel`; `sysid`: the one the key names, which must match."""
    obj = check_keys(decode(data, "wind"), "wind", {"schema", "version", "sysid", "seed", "from_t_s", "model"})
    sid = integer(obj["sysid"], "wind.sysid", 1, 255)
    if sysid is not None and sid != sysid:
        raise PayloadError(f"wind.sysid: {sid} published on the key of system id {sysid}")
    model = check_keys(obj["model"], "wind.model", set(_WIND_FIELDS))
    values: dict[str, Any] = {}
    for name in _WIND_FIELDS:
        p = f"wind.model.{name}"
        values[name] = boolean(model[name], p) if name == "constant_direction" else number(model[name], p)
    try:
        params = WindParams(**values)
    except ValueError as exc:
        raise PayloadError(f"wind.model: {exc}") from None
    return WindModel(sysid=sid, seed=integer(obj["seed"], "wind.seed", 0, SEED_MAX),
                     from_t_s=number(obj["from_t_s"], "wind.from_t_s", lo=0.0), params=params)
