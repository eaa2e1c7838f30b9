"""Hardware boundary: robot and tracker protocols, their backends, and the simulated cell."""
