"""`gcs-formation run`: every part of a SITL run as its own supervised process.

Starts `sitl-plant`, the wind service and the station as child processes; imports the scenario,
bus and station layers only for planning."""
