"""The measured data every calibration is built from: joints, sensor-frame poses, and their grouping.

One `PoseSet` holds a whole campaign (targets with their fiducials) or a dense set of poses (no
targets). Importers and session readers produce it; the engine consumes it. mm and radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import DataError
from calib.se3 import Array

NO_TARGET = -1


@dataclass
class PoseSet:
    """J measured poses.

    q_rad: (J, n) joint angles as read back from the controller.
    S: (J, 4, 4) end-effector pose in the sensor frame (from an SMR triplet or a 6-DOF probe).
    target: (J,) target id, NO_TARGET for dense data without targets.
    fiducial: (J,) index within the target's group; 0 is the target pose itself.
    smr_mm: (J, 3, 3) raw SMR centres (rows SMR 1..3) when the sensor measured points, else None.
    """

    q_rad: Array
    S: Array
    target: NDArray[np.int64]
    fiducial: NDArray[np.int64]
    smr_mm: Array | None = None
    source: str = ""
    meta: dict[str, Any] = field(default_factory=dict)  # free-form provenance (model, units, mapping, ...)

    def __post_init__(self) -> None:
        J = len(self.q_rad)
        if self.S.shape != (J, 4, 4) or self.target.shape != (J,) or self.fiducial.shape != (J,):
            raise ValueError(
                f"inconsistent pose set: q {self.q_rad.shape}, S {self.S.shape}, target {self.target.shape}"
            )
        if self.smr_mm is not None and self.smr_mm.shape != (J, 3, 3):
            raise ValueError(f"SMR points must be (J, 3, 3), got {self.smr_mm.shape}")

    def __len__(self) -> int:
        return len(self.q_rad)

    @property
    def has_targets(self) -> bool:
        return bool(np.any(self.target != NO_TARGET))

    @property
    def target_ids(self) -> NDArray[np.int64]:
        """Distinct target ids in order of first appearance."""
        t = self.target[self.target != NO_TARGET]
        _, first = np.unique(t, return_index=True)
        return np.asarray(t[np.sort(first)], dtype=np.int64)

    @property
    def is_target_pose(self) -> NDArray[np.bool_]:
        return np.asarray((self.fiducial == 0) & (self.target != NO_TARGET), dtype=np.bool_)

    def subset(self, mask: np.ndarray) -> PoseSet:
        return PoseSet(
            self.q_rad[mask], self.S[mask], self.target[mask], self.fiducial[mask],
            None if self.smr_mm is None else self.smr_mm[mask], self.source, dict(self.meta),
        )


def group_members(poses: PoseSet) -> tuple[np.ndarray, np.ndarray, np.ndarray, Array]:
    """Per target: ids (K,), target pose index (K,), fiducial indices padded to (K, F), weights (K, F)."""
    ids = poses.target_ids
    if len(ids) == 0:
        raise DataError(f"pose set '{poses.source}' has no targets (dense data: use dense_local)")
    fid = (poses.target != NO_TARGET) & (poses.fiducial > 0)
    k_of = np.searchsorted(np.sort(ids), poses.target)  # row of each pose's target in sorted ids
    order = np.argsort(ids)
    row = np.where(fid, order[np.clip(k_of, 0, len(ids) - 1)], -1)
    idx = np.flatnonzero(fid)
    rows = row[idx]
    srt = np.argsort(rows, kind="stable")
    idx, rows = idx[srt], rows[srt]
    counts = np.bincount(rows, minlength=len(ids))
    F = int(counts.max()) if len(counts) else 0
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    col = np.arange(len(idx)) - start[rows]
    members = np.zeros((len(ids), max(F, 1)), dtype=int)
    weights = np.zeros(members.shape)
    members[rows, col] = idx
    weights[rows, col] = 1.0
    # padding points at the group's first member so the batch stays well formed (weight 0 ignores it)
    members = np.where(weights > 0, members, members[:, :1])
    tgt = np.full(len(ids), -1)
    is_t = np.flatnonzero(poses.is_target_pose)
    tgt[order[np.searchsorted(np.sort(ids), poses.target[is_t])]] = is_t
    return ids, tgt, members, weights
