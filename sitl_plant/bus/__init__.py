"""The Zenoh bus as the plant sees it: session set-up, the JSON envelope, the wind payload and source.

Generic to any bus user; a ground station's own keys live on its side. Imports
`sitl_plant.common` and `sitl_plant.physics` (the wind parameters)."""
