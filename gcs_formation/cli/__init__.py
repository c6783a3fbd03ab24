"""`gcs-formation`: the operator's command line, one module per group of subcommands.

The top layer: may import every other part of `gcs_formation`; nothing imports it."""
