"""The measured region: a query is outside when its nearest measured pose is farther than
calib.field.region_radius (REGION_FACTOR times the 99th percentile of the measured poses' distances to
their (n+1)-th nearest neighbour), Eq.-10 distances."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from calib import field as fld
from calib.se3 import Array

REGION_FACTOR = 1.5


@dataclass
class Region:
    """Measured joints and the nearest-pose distance (Eq. 10, rad) beyond which a query is outside."""

    q_rad: Array
    max_rad: float
    _tree: cKDTree = field(init=False, repr=False, compare=False)

    @classmethod
    def of(cls, q: Array, factor: float = REGION_FACTOR) -> Region:
        qa = np.asarray(q, dtype=float)
        return cls(qa, float(fld.region_radius(qa, factor)))

    def nearest(self, q: Array) -> Array:
        d, _ = self._tree.query(np.asarray(q, dtype=float).reshape(-1, self.q_rad.shape[1]), k=1, p=1)
        return np.asarray(d, dtype=float)

    def inside(self, d: Array) -> np.ndarray:
        return np.asarray(np.asarray(d) <= self.max_rad)

    def __post_init__(self) -> None:
        self._tree = cKDTree(self.q_rad)


def nearest_excluding(q: Array, idx: np.ndarray) -> Array:
    """Eq.-10 distance of each pose q[idx] to its nearest other pose of q."""
    d, i = cKDTree(q).query(q[idx], k=2, p=1)
    return np.asarray(np.where(i[:, 0] == idx, d[:, 1], d[:, 0]), dtype=float)
