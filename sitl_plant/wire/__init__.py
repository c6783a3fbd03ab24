"""The plant on the wire: one MAVLink 2 endpoint (UDP port, system id) per vehicle, and the plant process.

transport (`link`) <- telemetry, commands, reports <- endpoint <- server. Imports `sitl_plant.autopilot`,
`sitl_plant.physics`, `sitl_plant.bus` (the wind source) and `mavlink_dialect`."""
