"""Any supported measurement file → `calib.dataset.PoseSet` (mm, radians): the one entry point of the
offline commands (campaign CSV, canonical 6-DOF CSV, 6-DOF CSV through a preset or mapping)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from calib.dataset import PoseSet
from collector.errors import UserError
from collector.formats.campaign_csv import SMR_COLUMNS, read_campaign_csv
from collector.formats.plate import load_plate
from collector.formats.sixdof import POSE_COLUMNS, canonical_mapping, load_mapping, read_6dof_csv
from collector.formats.tables import check_layout, joint_count, read_table


def sniff_format(path: str | Path, separator: str = ",") -> str:
    """'campaign' or '6dof-canonical' from the header of a localcal CSV; '' when it is neither."""
    try:
        header = read_table(path, separator).header
    except UserError:
        return ""
    if any(c in header for c in SMR_COLUMNS):
        return "campaign"
    if any(c in header for c in POSE_COLUMNS):
        return "6dof-canonical"
    return ""


def read_poses(
    path: str | Path,
    *,
    fmt: str | None = None,
    preset: str | None = None,
    mapping: str | Path | None = None,
    plate: str | Path | None = None,
    tool_mm: np.ndarray | None = None,
    n_joints: int | None = None,
    separator: str | None = None,
    decimal: str | None = None,
) -> PoseSet:
    """Any supported measurement file → PoseSet. fmt: 'campaign' | '6dof' | None (guess from header).

    A 6-DOF file with --preset/--mapping is read through that mapping, else as the canonical CSV.
    separator/decimal (default ',' and '.') describe a localcal CSV (campaign or canonical 6-DOF); a
    mapping carries its own.
    """
    if fmt not in (None, "campaign", "6dof"):
        raise UserError(f"unknown format '{fmt}' (campaign or 6dof)")
    if preset and mapping:
        raise UserError("give either a preset or a mapping file, not both")
    source = preset or mapping
    if source:
        if fmt == "campaign":
            raise UserError("a column mapping/preset describes 6-DOF data, not a campaign CSV: for a "
                            "campaign CSV with another layout give --separator and --decimal")
        if plate is not None or tool_mm is not None:
            raise UserError("--plate and --tool-mm apply to SMR (campaign) data, not to 6-DOF data")
        if separator is not None or decimal is not None:
            raise UserError("--separator and --decimal describe a localcal CSV; a preset or mapping gives "
                            "its own (separator, decimal keys)")
        return read_6dof_csv(path, load_mapping(source), n_joints=n_joints)
    sep, dec = separator or ",", decimal or "."
    check_layout(sep, dec)
    kind = sniff_format(path, sep)
    campaign = fmt == "campaign" or (fmt is None and kind == "campaign")
    if not campaign and (plate is not None or tool_mm is not None):
        raise UserError(f"{Path(path).name}: --plate and --tool-mm apply to SMR (campaign) data, "
                        "not to 6-DOF data")
    if campaign:
        geometry = load_plate(plate, tool_mm) if plate else None
        return read_campaign_csv(path, n_joints=n_joints, plate=geometry, tool_mm=tool_mm, separator=sep,
                                 decimal=dec, plate_name=Path(plate).name if plate else "plate")
    if kind == "6dof-canonical" or fmt == "6dof":
        table = read_table(path, sep)
        canonical = replace(canonical_mapping(joint_count(table, n_joints)), separator=sep, decimal=dec)
        return read_6dof_csv(path, canonical, n_joints=n_joints, strict=True)
    read_table(path, sep)  # raises the precise reason for empty or ragged files
    raise UserError(
        f"{Path(path).name}: header is neither a campaign CSV (target,fiducial,q*_deg,smr*_mm) nor a "
        "canonical 6-DOF CSV (…,x_mm,…,rz_deg): give --format 6dof with --preset or --mapping"
    )
