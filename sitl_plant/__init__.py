"""`sitl-plant`: simulated quadrotors as MAVLink 2 vehicles over UDP. Knows nothing of any ground station.

physics (the model) <- autopilot (on board) <- wire (MAVLink endpoints, the process) <- cli; `common`
and `bus` are shared with any ground side. Imports `mavlink_dialect`, never the ground station's package."""
