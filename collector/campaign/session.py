"""Session folders: the plan, the session metadata and the MCAP recordings of a campaign."""

from __future__ import annotations

from pathlib import Path

from calib.dataset import PoseSet
from collector.errors import UserError


def read_poses(folder: Path) -> PoseSet:
    """Every complete pose recorded in a session folder, as the engine's PoseSet."""
    raise UserError(f"{folder}: is a folder; session folders are not readable yet")
