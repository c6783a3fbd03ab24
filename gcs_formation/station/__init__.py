"""The ground station: MAVLink links to N vehicles, fleet I/O, pacing, shards, lost links, `fly`.

Imports the control, scenario, bus and log layers, and `mavlink_dialect`; nothing above it (`run`, `cli`)."""
