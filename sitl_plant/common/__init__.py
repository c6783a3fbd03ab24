"""What the plant and the ground station share below both: validators, address parsing, process lifecycle.

The lowest layer of the project's own code: imports nothing else of the project."""
