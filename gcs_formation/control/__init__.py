"""The controllers and estimators: backstepping with HOSM, ESO, PID; gains; the shared output layout.

Pure numerics over packed arrays. Imports `sitl_plant.physics` (parameters, rotors, the nominal model)
and nothing else of the project: no scenario parsing, no I/O, no signal handling."""
