"""What runs on board one simulated vehicle: arming, command checks, failsafe, attitude control, parameters.

MAVLink-free (SI units, world ENU, body FLU): `sitl_plant.wire` does the wire. Imports
`sitl_plant.physics`, `sitl_plant.config` and `mavlink_dialect.frames`."""
