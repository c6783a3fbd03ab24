"""Monte Carlo studies over the in-process path: controllers against wind and vehicle spreads.

config (what to fly) <- runner (local cores or Dask) ; report (CSV, tables, figures). Imports the
scenario, control and log layers and `gcs_formation.simulate`."""
