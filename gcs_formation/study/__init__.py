"""Monte Carlo studies over the in-process path: controllers against wind and vehicle spreads.

Imports the scenario, control and log layers and `gcs_formation.simulate`."""
