"""The campaign CSV (SMR triplets, mirrors the paper's output file)::

    target,fiducial,q1_deg,...,qN_deg,smr1_x_mm,smr1_y_mm,smr1_z_mm,...,smr3_z_mm

one row per pose; fiducial 0 is the target pose itself, target -1 marks dense poses without a target.
S_j comes from registering the plate (nominal holders if given, else the Procrustes mean shape of all
triplets) onto each triplet.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calib import triplet
from calib.dataset import PoseSet
from collector.errors import UserError
from collector.formats.numbers import JOINT_LIMIT, POS_LIMIT
from collector.formats.tables import (
    Table,
    check_header,
    check_layout,
    groups,
    joint_count,
    read_table,
    write_id_table,
)

SMR_COLUMNS = tuple(f"smr{i}_{a}_mm" for i in (1, 2, 3) for a in "xyz")
PLATE_FIT_MM = 1.0  # median rms of a nominal plate onto the triplets: SMR noise is ~0.025 mm


def campaign_header(n_joints: int) -> list[str]:
    """The campaign CSV's columns for a robot of n_joints."""
    return ["target", "fiducial", *(f"q{i}_deg" for i in range(1, n_joints + 1)), *SMR_COLUMNS]


def read_campaign_csv(
    path: str | Path,
    *,
    n_joints: int | None = None,
    plate: triplet.PlateGeometry | None = None,
    tool_mm: np.ndarray | None = None,
    separator: str = ",",
    decimal: str = ".",
    plate_name: str = "plate",
) -> PoseSet:
    """A campaign CSV → PoseSet with S_j from the SMR triplets (see module docstring).

    plate: a calib.triplet.PlateGeometry (nominal holders); None uses the Procrustes mean shape of all
    triplets, with the end-effector origin at tool_mm (plate frame) if given. Every triplet is checked
    (distinct, not collinear) and a nominal plate must fit them: the same refusal for every command.
    """
    check_layout(separator, decimal)
    table = read_table(path, separator)
    n = joint_count(table, n_joints)
    check_header(table, campaign_header(n), "campaign CSV")
    target, fiducial = groups(table, "target", "fiducial")
    q = np.deg2rad(table.columns([f"q{i}_deg" for i in range(1, n + 1)], decimal, limit=JOINT_LIMIT))
    P = table.columns(SMR_COLUMNS, decimal, limit=POS_LIMIT).reshape(-1, 3, 3)
    bad = triplet.degenerate_triplets(P)
    if bad.any():
        i = int(np.argmax(bad))
        why = triplet.triplet_problem(P[i])
        raise UserError(f"{table.where(table.lines[i])}: SMR triplet unusable: {why}")
    geometry = plate if plate is not None else triplet.PlateGeometry.from_measurements(P, tool_mm)
    S, rms = triplet.register(geometry, P)
    if plate is not None:
        _check_plate_fit(table, plate_name, np.asarray(rms))
    meta = {"format": "campaign", "register_rms_mm": np.asarray(rms), "plate": geometry}
    return PoseSet(q, S, target, fiducial, P, source=str(path), meta=meta)


def _check_plate_fit(table: Table, plate_name: str, rms: np.ndarray) -> None:
    """A nominal plate that does not fit the measured triplets (wrong file, scale or SMR order) would give
    every pose a wrong S_j and still a table: refused, with the figures."""
    med = float(np.median(rms))
    if med > PLATE_FIT_MM:
        worst = int(np.argmax(rms))
        raise UserError(
            f"{plate_name}: the nominal holders do not fit the SMR triplets of {table.where()} (median rms "
            f"{med:.3g} mm, worst {float(rms[worst]):.3g} mm on line {table.lines[worst]}; limit "
            f"{PLATE_FIT_MM:g} mm): wrong plate file, units or SMR order")


def write_campaign_csv(poses: PoseSet, path: str | Path) -> None:
    """The campaign CSV of a PoseSet holding SMR points (joints in degrees, SMR centres in mm)."""
    if poses.smr_mm is None:
        raise UserError("the pose set has no SMR points: write it as a 6-DOF CSV instead")
    n = poses.q_rad.shape[1]
    body = np.column_stack([np.rad2deg(poses.q_rad), poses.smr_mm.reshape(-1, 9)])
    write_id_table(path, campaign_header(n), poses.target, poses.fiducial, body, ["%.9f"] * n + ["%.6f"] * 9)
