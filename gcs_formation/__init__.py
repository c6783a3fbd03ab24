"""`gcs-formation`: the ground station, the formation controller, the bus, logs, studies and the CLI.

control <- scenario <- log, bus <- station <- run <- cli (each layer imports only those to its left),
all on top of `sitl_plant` and `mavlink_dialect`."""
