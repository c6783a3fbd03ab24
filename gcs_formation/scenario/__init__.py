"""Scenarios: the typed model, TOML parsing and validation, generated shapes, trajectories, built-ins.

Imports `sitl_plant` (vehicle and wind parameters, validators) and `gcs_formation.control` (gains
and controller registry); nothing of the station, the bus or the log."""
