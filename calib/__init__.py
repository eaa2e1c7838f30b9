"""localcal calibration engine: pure, vectorized math on arrays of poses (mm, radians)."""
