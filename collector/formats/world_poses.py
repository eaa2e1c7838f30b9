"""Poses to correct (`localcal correct`), in the sensor/world frame: CSV or JSON, with optional joints."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from calib import se3
from calib.se3 import Array
from collector.errors import UserError
from collector.formats import numbers
from collector.formats.numbers import ANGLE_LIMIT, JOINT_LIMIT, POS_LIMIT
from collector.formats.output_paths import write_checked
from collector.formats.sixdof import POSE_COLUMNS
from collector.formats.tables import Q_COLUMN, check_header, read_table
from collector.formats.text_files import load_structured


def read_world_poses(path: str | Path) -> Array:
    """Poses to correct, in the sensor/world frame (N, 4, 4); see read_seeded_poses."""
    return read_seeded_poses(path)[0]


def read_seeded_poses(path: str | Path) -> tuple[Array, Array | None]:
    """Poses to correct, in the sensor/world frame: CSV x_mm..rz_deg (rotation vector) or JSON list, and
    the optional joints q1_deg..qN_deg of each pose in the arm configuration it is wanted in (the IK seed:
    the robot's joints near that pose, e.g. the taught target's) → ((N, 4, 4), (N, n) radians or None).

    JSON: a list of objects with the same keys, or of [x, y, z, rx, ry, rz] lists. Positions within
    ±POSITION_LIMIT_MM, rotation vectors within ±ANGLE_LIMIT_DEG, joints within ±JOINT_LIMIT_DEG.
    """
    path = Path(path)
    if path.suffix.lower() == ".json":
        doc = load_structured(path, "pose list")
        if not isinstance(doc, list) or not doc:
            raise UserError(f"{path.name}: expected a non-empty JSON list of poses")
        rows, seeds = [], []
        for i, item in enumerate(doc):
            joints: list[str] = []
            if isinstance(item, dict):
                joints = _seed_columns(list(item), f"{path.name}: pose {i}")
                missing = [k for k in POSE_COLUMNS if k not in item]
                extra = sorted(set(item) - set(POSE_COLUMNS) - set(joints))
                if missing or extra:
                    why = f"missing {', '.join(missing)}" if missing else f"unknown {', '.join(extra)}"
                    raise UserError(f"{path.name}: pose {i}: needs {', '.join(POSE_COLUMNS)} (and optional "
                                    f"q1_deg..qN_deg) and no other key ({why})")
                seeds.append(numbers.array([item[k] for k in joints], f"{path.name}: pose {i}",
                                           (len(joints),), JOINT_LIMIT) if joints else None)
                item = [item[k] for k in POSE_COLUMNS]
            else:
                seeds.append(None)
            v = numbers.array(item, f"{path.name}: pose {i}", (6,), (np.inf, ""))
            for name, lim, x in zip(POSE_COLUMNS, [POS_LIMIT] * 3 + [ANGLE_LIMIT] * 3, v, strict=True):
                if abs(x) > lim[0]:
                    raise UserError(f"{path.name}: pose {i}: {name} {x:g} is outside the plausible range "
                                    f"±{lim[0]:g} {lim[1]}")
            rows.append(v)
        pose = np.array(rows)
        given = [sd for sd in seeds if sd is not None]
        if not given:
            q = None
        elif len(given) != len(seeds) or len({len(sd) for sd in given}) != 1:
            raise UserError(f"{path.name}: give the same joints q1_deg..qN_deg for every pose or for none")
        else:
            q = np.deg2rad(np.array(given))
    else:
        table = read_table(path)
        joints = _seed_columns(table.header, table.where(1))
        check_header(table, [*POSE_COLUMNS, *joints], "pose CSV")
        pose = np.column_stack([table.columns(POSE_COLUMNS[:3], limit=POS_LIMIT),
                                table.columns(POSE_COLUMNS[3:], limit=ANGLE_LIMIT)])
        q = np.deg2rad(table.columns(joints, limit=JOINT_LIMIT)) if joints else None
    return se3.from_rotvec(np.deg2rad(pose[:, 3:]), pose[:, :3]), q


def _seed_columns(names: list[str], where: str) -> list[str]:
    """The q1_deg..qN_deg names among a pose file's columns: none, or all of 1..N."""
    idx = sorted(int(m.group(1)) for c in names if (m := Q_COLUMN.match(c)))
    if idx and idx != list(range(1, len(idx) + 1)):
        raise UserError(f"{where}: joint columns must be q1_deg..qN_deg without gaps, got "
                        f"{', '.join(f'q{i}_deg' for i in idx)}")
    return [f"q{i}_deg" for i in idx]


def write_world_poses(T: Array, path: str | Path) -> None:
    """Poses (N, 4, 4) as the x_mm..rz_deg CSV that read_world_poses reads."""
    body = np.column_stack([T[:, :3, 3], np.rad2deg(se3.to_rotvec(T))])
    f = io.StringIO()
    f.write(",".join(POSE_COLUMNS) + "\n")
    np.savetxt(f, body, delimiter=",", fmt="%.9f")
    write_checked(path, f.getvalue())
