"""The ground side of the Zenoh bus: keys, payloads, the station's side, the operator's side, the wind service.

Builds on `sitl_plant.bus` (session, envelope, wind payload); imports the scenario and control layers."""
