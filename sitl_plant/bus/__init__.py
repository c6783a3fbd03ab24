"""The Zenoh bus as the plant sees it: session set-up, the JSON envelope, the wind payload and source.

Generic to any bus user; the ground station's own keys live in `gcs_formation.bus`. Imports
`sitl_plant.common` and `sitl_plant.physics` (the wind parameters)."""
