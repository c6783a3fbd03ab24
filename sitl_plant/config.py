"""Configuration of one plant process: TOML file and command-line values -> validated dataclasses.

TOML schema (every key optional; units SI, world ENU, body FLU as inside the project):

    lockstep = false            # true: advance only on THRUST_TORQUE_TARGET (see server.py)
    physics_dt_s = 0.001        # RK4 step
    control_period_s = 0.002    # command/telemetry period, a whole number of physics steps
    telemetry_period_s = 0.002  # real time only: ATTITUDE/LOCAL_POSITION_NED/SKEIN_GROUND_TRUTH period,
                                # a whole number of control periods (lockstep sends every period)
    heartbeat_period_s = 1.0    # wall clock; HEARTBEAT
    status_period_s = 1.0       # wall clock; SYS_STATUS, SKEIN_LINK_STATS
    hud_period_s = 0.1          # wall clock; VFR_HUD for MAVProxy/QGC (0 disables); default 0.1 for up to
                                # 10 vehicles, 1.0 beyond (a datagram each, and nobody watches 100 HUDs)
    keepalive_s = 0.2           # lockstep: re-send the pending frame this often (wall)
    lockstep_spin_s = 0.0005    # lockstep: poll without sleeping this long before blocking (latency)
    rt_priority = 0             # real time only: the control loop under SCHED_FIFO at this priority,
                                # 1..99 (common/priority.py); 0: the default policy
    seed = 0                    # wind noise seed, shared by the process's vehicles
    bind = "127.0.0.1"          # default host of every vehicle
    loss_rate = 0.0             # fault injection (tests): drop each datagram in and out with this
                                # probability, 0..0.5
    loss_seed = 0               # seed of the loss generators (per vehicle and direction)
    origin = [47.397742, 8.545594, 488.0]  # geodetic origin of local (0, 0, 0): lat deg, lon deg, alt AMSL m
                                # (default: PX4 SITL's home, so stock clients' examples work unchanged)
    [gps]                       # the simulated GPS (GPS_RAW_INT): a 3D fix
    satellites = 12
    hdop = 0.8
    vdop = 1.2
    h_acc_m = 0.5
    v_acc_m = 0.8
    vel_acc_mps = 0.2

    [[vehicle]]                 # one table per vehicle; none = one nominal vehicle, sysid 1, port 14560
    sysid = 1                   # 1..255, unique
    compid = 1
    host = "127.0.0.1"
    port = 14560                # 0 = any free port (printed at start-up)
    out = "127.0.0.1:14550"     # also push everything to this address
    command_timeout_s = 0.5     # real-time failsafe (FS_TIMEOUT)
    signing_key_file = "k.key"  # MAVLink 2 signing on (mavlink_dialect/signing.py): 64 hex characters;
                                # a relative path is relative to this TOML file
    mass_factor = 1.0           # true mass / nominal (paper: 1.05)
    inertia_factor = 1.0
    [vehicle.params]            # any VehicleParams field, e.g. mass_kg = 1.3, aero_centre_flu_m = [..]
    [vehicle.initial]           # pos_enu_m = [x, y, z], yaw_rad, vel_enu_mps
    [vehicle.wind]              # any WindParams field; absent table = still air
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from mavlink_dialect.frames import GeoOrigin
from mavlink_dialect.signing import KeyFileError, load_key
from sitl_plant.common.priority import MAX_PRIORITY
from sitl_plant.common.validate import Checks
from sitl_plant.physics.params import InitialState, VehicleParams
from sitl_plant.physics.wind import WindParams

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 14560

HUD_PERIOD_S = 0.1
HUD_FULL_RATE_VEHICLES = 10
HUD_MANY_PERIOD_S = 1.0
"""Default VFR_HUD period beyond HUD_FULL_RATE_VEHICLES vehicles per process."""

CALM = WindParams(speed_mps=0.0, noise_mps=0.0)
"""Still air: no mean wind and no noise (WindParams' own defaults carry the paper's noise)."""


class ConfigError(ValueError):
    """A bad configuration value; the message names the key and is meant for one line of output."""


DEFAULT_ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
"""PX4 SITL's default home (Zurich): stock clients' examples, which often assume it, work unchanged."""


@dataclass(frozen=True)
class GpsConfig:
    """The simulated GPS: always a 3D fix, with these reported qualities."""

    satellites: int = 12
    hdop: float = 0.8
    vdop: float = 1.2
    h_acc_m: float = 0.5
    v_acc_m: float = 0.8
    vel_acc_mps: float = 0.2


@dataclass(frozen=True)
class VehicleConfig:
    sysid: int = 1
    compid: int = 1
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    out: tuple[str, int] | None = None
    params: VehicleParams = field(default_factory=VehicleParams)
    initial: InitialState = field(default_factory=InitialState)
    wind: WindParams = CALM
    command_timeout_s: float = 0.5
    signing_key: bytes | None = field(default=None, repr=False)
    """MAVLink 2 signing key (32 bytes); None: signing off. Never in a repr, message or log."""
    signing_key_file: str | None = None
    """Where the key came from (for messages; relative paths resolved)."""


@dataclass(frozen=True)
class PlantConfig:
    vehicles: tuple[VehicleConfig, ...] = (VehicleConfig(),)
    lockstep: bool = False
    physics_dt_s: float = 0.001
    control_period_s: float = 0.002
    telemetry_period_s: float = 0.002
    heartbeat_period_s: float = 1.0
    status_period_s: float = 1.0
    hud_period_s: float | None = None
    """VFR_HUD period, s (0: none); None: the default for the vehicle count (`hud_period`)."""
    keepalive_s: float = 0.2
    lockstep_spin_s: float = 0.0005
    rt_priority: int = 0
    """Real time only: the control loop under SCHED_FIFO at this priority (1..99); 0: the default policy."""
    seed: int = 0
    loss_rate: float = 0.0
    """Fault injection: probability of dropping each datagram received or sent (0..0.5)."""
    loss_seed: int = 0
    origin: GeoOrigin = DEFAULT_ORIGIN
    """The geodetic point of local (0, 0, 0), shared by the process's vehicles."""
    gps: GpsConfig = field(default_factory=GpsConfig)

    @property
    def steps_per_control(self) -> int:
        return round(self.control_period_s / self.physics_dt_s)

    @property
    def controls_per_telemetry(self) -> int:
        return round(self.telemetry_period_s / self.control_period_s)

    @property
    def hud_period(self) -> float:
        """The VFR_HUD period in use: hud_period_s, or HUD_PERIOD_S for up to HUD_FULL_RATE_VEHICLES
        vehicles and HUD_MANY_PERIOD_S beyond."""
        if self.hud_period_s is not None:
            return self.hud_period_s
        return HUD_PERIOD_S if len(self.vehicles) <= HUD_FULL_RATE_VEHICLES else HUD_MANY_PERIOD_S


_TOP_KEYS = {"lockstep", "physics_dt_s", "control_period_s", "telemetry_period_s", "heartbeat_period_s",
             "status_period_s", "hud_period_s", "keepalive_s", "lockstep_spin_s", "rt_priority", "seed", "bind",
             "loss_rate", "loss_seed", "vehicle", "origin", "gps"}
_VEHICLE_KEYS = {"sysid", "compid", "host", "port", "out", "command_timeout_s", "mass_factor",
                 "inertia_factor", "params", "initial", "wind", "signing_key_file"}
MAX_LOSS_RATE = 0.5


CHECK = Checks(ConfigError)
"""The project's validators, raising ConfigError naming the key."""


def parse_address(text: Any, key: str) -> tuple[str, int]:
    """'HOST:PORT' -> (host, port); port 0 means any free port."""
    return CHECK.address(text, key, any_port=True)


def signing_key_from(path: Any, key: str, base_dir: Path | None = None) -> tuple[bytes, str]:
    """(key, file name) of a key file; a relative path is taken relative to base_dir."""
    if not isinstance(path, str) or not path:
        raise ConfigError(f"{key}: expected a file name, got {path!r}")
    full = Path(path) if base_dir is None or Path(path).is_absolute() else base_dir / path
    try:
        return load_key(full), str(full)
    except KeyFileError as exc:
        raise ConfigError(f"{key}: {exc}") from None


def _vehicle(table: dict[str, Any], key: str, default_host: str, base_dir: Path | None) -> VehicleConfig:
    CHECK.keys(table, key, optional=_VEHICLE_KEYS)
    params = CHECK.fields(VehicleParams, VehicleParams(), table.get("params", {}), f"{key}.params")
    mass_f = CHECK.number(table.get("mass_factor", 1.0), f"{key}.mass_factor", 0.0, strict_lo=True)
    inertia_f = CHECK.number(table.get("inertia_factor", 1.0), f"{key}.inertia_factor", 0.0, strict_lo=True)
    params = params.varied(mass_f, inertia_f)
    initial = InitialState()
    if "initial" in table:
        initial = CHECK.fields(InitialState, InitialState(), table["initial"], f"{key}.initial")
    wind = CALM
    if "wind" in table:
        wind = CHECK.fields(WindParams, WindParams(), table["wind"], f"{key}.wind")
    out = parse_address(table["out"], f"{key}.out") if "out" in table else None
    host = table.get("host", default_host)
    if not isinstance(host, str) or not host:
        raise ConfigError(f"{key}.host: expected a host name or address, got {host!r}")
    signing_key, signing_file = None, None
    if "signing_key_file" in table:
        signing_key, signing_file = signing_key_from(table["signing_key_file"], f"{key}.signing_key_file", base_dir)
    return VehicleConfig(
        sysid=CHECK.integer(table.get("sysid", 1), f"{key}.sysid", 1, 255),
        compid=CHECK.integer(table.get("compid", 1), f"{key}.compid", 1, 255),
        host=host,
        port=CHECK.integer(table.get("port", DEFAULT_PORT), f"{key}.port", 0, 65535),
        out=out, params=params, initial=initial, wind=wind,
        command_timeout_s=CHECK.number(table.get("command_timeout_s", 0.5), f"{key}.command_timeout_s",
                                  0.0, 3600.0, strict_lo=True),
        signing_key=signing_key, signing_key_file=signing_file)


def config_from_dict(d: dict[str, Any], vehicle_keys: list[str] | None = None,
                     base_dirs: list[Path | None] | None = None) -> PlantConfig:
    """Validate a TOML-shaped dict. `vehicle_keys` names each vehicle table in error messages
    (default 'vehicle[i]'), so that command-line vehicles are reported by their option;
    `base_dirs[i]` is where vehicle i's relative key file path starts (default: the working directory)."""
    CHECK.keys(d, "", optional=_TOP_KEYS)
    bind = d.get("bind", DEFAULT_HOST)
    if not isinstance(bind, str) or not bind:
        raise ConfigError(f"bind: expected a host name or address, got {bind!r}")
    lockstep = d.get("lockstep", False)
    if not isinstance(lockstep, bool):
        raise ConfigError(f"lockstep: expected true or false, got {lockstep!r}")
    physics_dt = CHECK.number(d.get("physics_dt_s", 0.001), "physics_dt_s", 1e-5, 0.1)
    control = CHECK.number(d.get("control_period_s", 0.002), "control_period_s", 1e-5, 1.0)
    n = round(control / physics_dt)
    if n < 1 or abs(n * physics_dt - control) > 1e-9 * control:
        raise ConfigError(f"control_period_s: must be a whole number of physics_dt_s ({physics_dt}), "
                          f"got {control}")
    telemetry = CHECK.number(d.get("telemetry_period_s", control), "telemetry_period_s", 0.0, 60.0)
    m = round(telemetry / control)
    if m < 1 or abs(m * control - telemetry) > 1e-9 * telemetry:
        raise ConfigError(f"telemetry_period_s: must be a whole number of control_period_s ({control}), "
                          f"got {telemetry}")
    raw_vehicles = d.get("vehicle", [{}])
    if not isinstance(raw_vehicles, list) or not raw_vehicles:
        raise ConfigError("vehicle: expected one or more [[vehicle]] tables")
    labels = vehicle_keys or [f"vehicle[{i}]" for i in range(len(raw_vehicles))]
    dirs = base_dirs or [None] * len(raw_vehicles)
    vehicles = [_vehicle(CHECK.table(v, labels[i]), labels[i], bind, dirs[i]) for i, v in enumerate(raw_vehicles)]
    seen_sys: dict[int, str] = {}
    seen_addr: dict[tuple[str, int], str] = {}
    for label, v in zip(labels, vehicles, strict=True):
        if v.sysid in seen_sys:
            raise ConfigError(f"{label}.sysid: {v.sysid} already used by {seen_sys[v.sysid]}")
        seen_sys[v.sysid] = label
        if v.port and (v.host, v.port) in seen_addr:
            raise ConfigError(f"{label}.port: {v.host}:{v.port} already used by {seen_addr[v.host, v.port]}")
        seen_addr[v.host, v.port] = label
    return PlantConfig(
        vehicles=tuple(vehicles), lockstep=lockstep, physics_dt_s=physics_dt, control_period_s=control,
        telemetry_period_s=telemetry,
        heartbeat_period_s=CHECK.number(d.get("heartbeat_period_s", 1.0), "heartbeat_period_s", 0.01, 60.0),
        status_period_s=CHECK.number(d.get("status_period_s", 1.0), "status_period_s", 0.01, 60.0),
        hud_period_s=CHECK.number(d["hud_period_s"], "hud_period_s", 0.0, 60.0) if "hud_period_s" in d else None,
        keepalive_s=CHECK.number(d.get("keepalive_s", 0.2), "keepalive_s", 0.001, 60.0, strict_lo=True),
        lockstep_spin_s=CHECK.number(d.get("lockstep_spin_s", 0.0005), "lockstep_spin_s", 0.0, 0.1),
        rt_priority=_rt_priority(d.get("rt_priority", 0), lockstep),
        seed=CHECK.integer(d.get("seed", 0), "seed", 0, 2**24),
        loss_rate=CHECK.number(d.get("loss_rate", 0.0), "loss_rate", 0.0, MAX_LOSS_RATE),
        loss_seed=CHECK.integer(d.get("loss_seed", 0), "loss_seed", 0, 2**32 - 1),
        origin=parse_origin(d.get("origin", list(DEFAULT_ORIGIN)), "origin"),
        gps=CHECK.fields(GpsConfig, GpsConfig(), CHECK.table(d.get("gps", {}), "gps"), "gps"))


def _rt_priority(value: Any, lockstep: bool) -> int:
    priority = CHECK.integer(value, "rt_priority", 0, MAX_PRIORITY)
    if priority and lockstep:
        raise ConfigError("rt_priority: for real-time runs only (a lockstep plant keeps no deadline, and spins)")
    return priority


def parse_origin(value: Any, key: str) -> GeoOrigin:
    """[lat deg, lon deg, alt AMSL m] (or "LAT,LON,ALT") -> GeoOrigin, checked."""
    if isinstance(value, str):
        try:
            value = [float(v) for v in value.split(",")]
        except ValueError:
            raise ConfigError(f"{key}: expected LAT,LON,ALT numbers, got {value!r}") from None
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise ConfigError(f"{key}: expected [latitude deg, longitude deg, altitude AMSL m], got {value!r}")
    return GeoOrigin(CHECK.number(value[0], f"{key}[0] (latitude)", -89.0, 89.0),
                     CHECK.number(value[1], f"{key}[1] (longitude)", -180.0, 180.0),
                     CHECK.number(value[2], f"{key}[2] (altitude)", -1000.0, 10000.0))


def load_toml(path: str | Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"--config: cannot read {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config: {path} is not valid TOML: {exc}") from None


def parse_vehicle_spec(spec: str, key: str) -> dict[str, Any]:
    """`--vehicle sysid=2,port=14561,x=1,y=0.5,yaw=0,mass_factor=1.05,wind_speed=5,out=HOST:PORT,
    signing_key_file=PATH` -> a [[vehicle]] table. x, y, z (ENU m) and yaw (ENU rad) set the initial state; wind_speed,
    wind_dir (rad) the wind; any VehicleParams field name (e.g. mass_kg) a parameter."""
    table: dict[str, Any] = {}
    param_names = {f.name for f in fields(VehicleParams)}
    pos = [0.0, 0.0, 0.0]
    for item in filter(None, spec.split(",")):
        k, sep, v = item.partition("=")
        k = k.strip()
        if not sep:
            raise ConfigError(f"{key}: expected KEY=VALUE, got {item!r}")
        if k in ("host", "out", "signing_key_file"):
            table[k] = v
            continue
        try:
            num: float | int = int(v) if v.strip().lstrip("-").isdigit() else float(v)
        except ValueError:
            raise ConfigError(f"{key}.{k}: expected a number, got {v!r}") from None
        if k in ("sysid", "compid", "port"):
            table[k] = num
        elif k in ("x", "y", "z"):
            pos["xyz".index(k)] = num
            table.setdefault("initial", {})["pos_enu_m"] = pos
        elif k == "yaw":
            table.setdefault("initial", {})["yaw_rad"] = num
        elif k in ("wind_speed", "wind_dir"):
            table.setdefault("wind", {})["speed_mps" if k == "wind_speed" else "direction_rad"] = num
        elif k in ("mass_factor", "inertia_factor", "command_timeout_s"):
            table[k] = num
        elif k in param_names:
            table.setdefault("params", {})[k] = num
        else:
            raise ConfigError(f"{key}.{k}: unknown key (known: sysid, compid, port, host, out, x, y, z, yaw, "
                              "wind_speed, wind_dir, mass_factor, inertia_factor, command_timeout_s, "
                              "signing_key_file, or a VehicleParams field)")
    return table
