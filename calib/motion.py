"""The one motion-time model: a synchronized joint move takes as long as its largest joint change needs
under a symmetric trapezoidal velocity profile (triangular when too short to reach the speed).

Used by the planner's estimate (calib.plan), the motion guard's wait bound (drivers.guard, hence the UR
backend), the simulated cell and the simulated UR controller, so all agree on how long a move lasts.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def trapezoid_time_s(d_rad: ArrayLike, speed_rad_s: float, accel_rad_s2: float) -> NDArray[np.float64]:
    """Time (s) of moves whose largest joint change is d (rad, any shape; <= 0 takes no time) at peak speed
    v (rad/s) and acceleration a (rad/s^2): d/v + v/a when the speed is reached (d >= v²/a), else 2√(d/a)."""
    d = np.asarray(d_rad, dtype=float)
    v, a = float(speed_rad_s), float(accel_rad_s2)
    tri = 2.0 * np.sqrt(np.maximum(d, 0.0) / a)
    return np.asarray(np.where(d <= 0, 0.0, np.where(d >= v * v / a, d / v + v / a, tri)), dtype=float)
