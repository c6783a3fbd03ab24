"""Every compiled kernel of the plant process run once on a scratch plant: the first call loads or
compiles it (up to seconds without numba's cache), which must not happen inside the real-time loop."""

from __future__ import annotations

import numpy as np

from mavlink_dialect import fastcodec, mavlink
from sitl_plant.autopilot.attitude import AttitudeSetpoint, gain_rows, setpoint_wrench
from sitl_plant.autopilot.fleet import Fleet
from sitl_plant.autopilot.status import Environment
from sitl_plant.config import PlantConfig
from sitl_plant.physics.params import VehicleParams
from sitl_plant.physics.plant import Plant
from sitl_plant.physics.wind import PaperWind, WindParams
from sitl_plant.wire.commands import decode_commands
from sitl_plant.wire.telemetry import fleet_frames


def warm_up(params: VehicleParams, cfg: PlantConfig, env: Environment) -> None:
    """Fly one scratch vehicle with `params` through arming, a wrench, the failsafe, attitude setpoints, a
    physics step, the frame packing and the command scan and premix (`env`: the process's `Environment`)."""
    scratch = Plant([params], physics_dt_s=cfg.physics_dt_s)
    scratch.wind = PaperWind([WindParams(speed_mps=1.0)])
    fleet = Fleet(scratch, cfg.vehicles[:1], env, cfg.control_period_s)
    ap = fleet.autopilots[0]
    ap.arm(0.0)
    ap.command_wrench(scratch.params[0].hover_thrust_n * 1.5, np.array([0.01, 0.0, 0.0]), 0.0)
    fleet.control(1e9, realtime=True)  # failsafe: attitude controller, allocation
    for euler in ((0.0, 0.0, 0.0), None):  # an attitude and a rate setpoint, as OFFBOARD flies them
        setpoint_wrench(scratch.state[0], AttitudeSetpoint(euler, (0.0, 0.0, 0.0), 5.0), ap.p_row, gain_rows(ap.gains))
    scratch.step(2)
    fleet.after_step()
    fastcodec.warm_up()
    fleet_frames(scratch).pack(np.zeros(1, np.uint8), np.ones(1, np.uint8), np.ones(1, np.uint8))
    mav = mavlink.MAVLink(None, 255, 190)
    cmds = decode_commands([mavlink.MAVLink_thrust_torque_target_message(0, 1, 1, 1.0, [0.0, 0.0, 0.0]).pack(mav),
                            mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0,
                                                                        0.0, 0.5).pack(mav)])
    fleet.premix(np.zeros(1, np.int64), cmds.thrust, cmds.torque_flu)
    fleet.take_ordinary(np.zeros(1, np.int64), cmds.thrust, cmds.torque_flu, 0.0)
