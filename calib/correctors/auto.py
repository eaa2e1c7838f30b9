""""auto": not a corrector of its own but a choice among the registered ones, the one with the lowest
cross-validated median position error on the training data (ties: lower median eta), made at build (or
hold-out) time and stored in the table (correctors.auto)."""

from __future__ import annotations

import numpy as np

from calib.correctors import registry
from calib.correctors.coverage import PoseErrors

NAME = registry.AUTO


def choose(cv: dict[str, PoseErrors]) -> str:
    """The corrector with the lowest CV median position error (ties: lower median eta; then registry
    order)."""
    return min(cv, key=lambda n: (float(np.median(cv[n].p_mm)), float(np.median(cv[n].eta_rad))))
