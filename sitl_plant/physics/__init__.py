"""The vehicle's physics: parameters, the 6-DOF dynamics, rotors, wind, and the plant as a system.

Pure functions and compiled kernels over packed arrays; imports only numpy, numba and itself."""
