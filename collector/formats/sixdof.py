"""6-DOF CSVs: the canonical one (what ``localcal import`` writes for 6-DOF data)::

    target,fiducial,q1_deg,...,qN_deg,x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg

(x,y,z) the end-effector origin in the sensor frame, (rx,ry,rz) its rotation vector in degrees; and any
other 6-DOF CSV described by a column mapping (TOML, see collector/formats/presets/ipa-ur10.toml):
separator, decimal mark, joint/position/rotation columns with units, Euler convention (scipy sequence,
upper case = intrinsic), optional target/fiducial and standard-deviation columns.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import overload

import numpy as np
from scipy.spatial.transform import Rotation

from calib import se3
from calib.dataset import PoseSet
from collector.errors import UserError
from collector.formats.numbers import ANGLE_LIMIT, JOINT_LIMIT, POS_LIMIT
from collector.formats.tables import check_header, check_layout, groups, read_table, write_id_table
from collector.formats.text_files import read_text

PRESET_DIR = Path(__file__).parent / "presets"
POSE_COLUMNS = ("x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg")
_UNITS = {"rad": 1.0, "deg": np.pi / 180.0, "mm": 1.0, "m": 1000.0}


@dataclass(frozen=True)
class ColumnMapping:
    """How a 6-DOF CSV's columns map onto joints and the sensor-frame end-effector pose."""

    joints: tuple[str, ...]
    position: tuple[str, str, str]
    rotation: tuple[str, str, str]
    joint_unit: str = "rad"
    position_unit: str = "mm"
    rotation_unit: str = "deg"
    convention: str = "XYZ"  # scipy Euler sequence (upper case intrinsic) or "rotvec"
    separator: str = ","
    decimal: str = "."
    target: str | None = None
    fiducial: str | None = None
    position_std: tuple[str, ...] | None = None
    rotation_std: tuple[str, ...] | None = None
    model: str | None = None
    name: str = ""


def canonical_mapping(n_joints: int) -> ColumnMapping:
    """The mapping of the canonical 6-DOF CSV written by write_6dof_csv."""
    return ColumnMapping(
        joints=tuple(f"q{i}_deg" for i in range(1, n_joints + 1)),
        position=POSE_COLUMNS[:3], rotation=POSE_COLUMNS[3:], joint_unit="deg", position_unit="mm",
        rotation_unit="deg", convention="rotvec", target="target", fiducial="fiducial", name="canonical",
    )


_MAPPING_KEYS = {
    "": {"name", "model", "separator", "decimal", "joints", "position", "rotation", "groups", "std"},
    "joints": {"columns", "unit"},
    "position": {"columns", "unit"},
    "rotation": {"columns", "unit", "convention"},
    "groups": {"target", "fiducial"},
    "std": {"position", "rotation"},
}


def load_mapping(source: str | Path) -> ColumnMapping:
    """A ColumnMapping from a TOML file, or a shipped preset by name (collector/formats/presets/NAME.toml)."""
    path = Path(source)
    if not path.suffix and not path.exists():
        path = PRESET_DIR / f"{source}.toml"
        if not path.is_file():
            known = ", ".join(sorted(p.stem for p in PRESET_DIR.glob("*.toml")))
            raise UserError(f"unknown preset '{source}' (known: {known})")
    text = read_text(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path.name}: not valid TOML: {exc}") from None
    return mapping_from_dict(doc, path.name)


def mapping_from_dict(doc: dict, where: str = "mapping") -> ColumnMapping:
    """Validate a mapping document (unknown keys, value types, column counts, units) into a ColumnMapping."""
    for section, allowed in _MAPPING_KEYS.items():
        part = doc if not section else doc.get(section, {})
        if not isinstance(part, dict):
            raise UserError(f"{where}: [{section}] must be a table")
        extra = sorted(set(part) - allowed)
        if extra:
            raise UserError(f"{where}: unknown key(s) {', '.join(extra)} in [{section or 'top level'}]")
    for section in ("joints", "position", "rotation"):
        if "columns" not in doc.get(section, {}):
            raise UserError(f"{where}: [{section}] columns is required")

    @overload
    def text(section: str, key: str, default: str) -> str: ...
    @overload
    def text(section: str, key: str, default: None) -> str | None: ...

    def text(section: str, key: str, default: str | None) -> str | None:
        part = doc.get(section, {}) if section else doc
        v = part.get(key, default)
        if v is not None and (not isinstance(v, str) or not v):
            raise UserError(f"{where}: {_key(section, key)} must be a non-empty string, got {v!r}")
        return v

    def cols(section: str, key: str, n: int | None) -> tuple[str, ...]:
        c = doc[section][key]
        if (not isinstance(c, list) or not c or not all(isinstance(x, str) and x for x in c)
                or (n and len(c) != n)):
            raise UserError(f"{where}: {_key(section, key)} must be a list of {n or 'N'} column names, "
                            f"got {c!r}")
        return tuple(c)

    def xyz(section: str, key: str) -> tuple[str, str, str]:
        x, y, z = cols(section, key, 3)
        return x, y, z

    def unit(section: str, default: str, allowed: tuple[str, ...]) -> str:
        u = text(section, "unit", default)
        if u not in allowed:
            raise UserError(f"{where}: [{section}] unit {u!r} is not one of {', '.join(allowed)}")
        return u

    convention = text("rotation", "convention", "XYZ")
    if convention != "rotvec":
        try:
            Rotation.from_euler(convention, [0.0, 0.0, 0.0])
        except ValueError:
            raise UserError(
                f"{where}: [rotation] convention {convention!r} is not 'rotvec' nor a scipy Euler "
                "sequence (e.g. 'XYZ' intrinsic, 'xyz' extrinsic)"
            ) from None
    separator, decimal = text("", "separator", ","), text("", "decimal", ".")
    try:
        check_layout(separator, decimal)
    except UserError as exc:
        raise UserError(f"{where}: {exc}") from None
    std = doc.get("std", {})
    return ColumnMapping(
        joints=cols("joints", "columns", None), position=xyz("position", "columns"),
        rotation=xyz("rotation", "columns"),
        joint_unit=unit("joints", "rad", ("rad", "deg")), position_unit=unit("position", "mm", ("mm", "m")),
        rotation_unit=unit("rotation", "deg", ("rad", "deg")), convention=convention,
        separator=separator, decimal=decimal, target=text("groups", "target", None),
        fiducial=text("groups", "fiducial", None),
        position_std=cols("std", "position", 3) if "position" in std else None,
        rotation_std=cols("std", "rotation", 3) if "rotation" in std else None,
        model=text("", "model", None), name=text("", "name", where),
    )


def _key(section: str, key: str) -> str:
    return f"[{section}] {key}" if section else key


def read_6dof_csv(path: str | Path, mapping: ColumnMapping, *, n_joints: int | None = None,
                  strict: bool = False) -> PoseSet:
    """A 6-DOF CSV described by `mapping` → PoseSet (S_j = probe pose in the tracker frame).

    The standard-deviation columns are optional (read when all of a group are there). strict: the header
    must be exactly the mapping's columns (the canonical CSV: an unknown column is a mistake, not data).
    """
    table = read_table(path, mapping.separator)
    needed = [*mapping.joints, *mapping.position, *mapping.rotation]
    needed += [c for c in (mapping.target, mapping.fiducial) if c]
    if strict:
        check_header(table, needed, f"{mapping.name} 6-DOF CSV")
    missing = [c for c in needed if c not in table.header]
    std: dict[str, tuple[str, ...]] = {}
    for key, columns in (("position", mapping.position_std), ("rotation", mapping.rotation_std)):
        if columns is None:
            continue
        present = [c for c in columns if c in table.header]
        if present and len(present) != len(columns):
            missing += [c for c in columns if c not in table.header]
        elif present:
            std[key] = columns
    if missing:
        raise UserError(f"{table.where(1)}: missing columns {', '.join(missing)} (mapping {mapping.name})")
    if n_joints is not None and len(mapping.joints) != n_joints:
        raise UserError(
            f"{table.where()}: mapping {mapping.name} has {len(mapping.joints)} joint columns but the "
            f"robot model has {n_joints} joints"
        )
    d = mapping.decimal
    qu, pu, ru = (_UNITS[u] for u in (mapping.joint_unit, mapping.position_unit, mapping.rotation_unit))
    plim, alim = _in_unit(POS_LIMIT, mapping.position_unit), _in_unit(ANGLE_LIMIT, mapping.rotation_unit)
    q = table.columns(mapping.joints, d, limit=_in_unit(JOINT_LIMIT, mapping.joint_unit)) * qu
    t = table.columns(mapping.position, d, limit=plim) * pu
    angles = table.columns(mapping.rotation, d, limit=alim)
    if mapping.convention == "rotvec":
        R = Rotation.from_rotvec(angles * ru).as_matrix()
    else:
        R = Rotation.from_euler(mapping.convention, angles * ru).as_matrix()
    target, fiducial = groups(table, mapping.target, mapping.fiducial)
    meta: dict = {"format": "6dof", "mapping": mapping.name}
    if mapping.model:
        meta["model"] = mapping.model
    if "position" in std:
        meta["position_std_mm"] = table.columns(std["position"], d, limit=plim) * pu
    if "rotation" in std:
        meta["rotation_std_rad"] = table.columns(std["rotation"], d, limit=alim) * ru
    return PoseSet(q, se3.make(R, t), target, fiducial, None, source=str(path), meta=meta)


def _in_unit(limit: tuple[float, str], unit: str) -> tuple[float, str]:
    """A (value, unit) limit in mm or deg expressed in a column's own unit."""
    value, base = limit
    return (value, base) if unit == base else (value * _UNITS[base] / _UNITS[unit], unit)


def write_6dof_csv(poses: PoseSet, path: str | Path) -> None:
    """The canonical 6-DOF CSV of a PoseSet (joints in degrees, position mm, rotation vector degrees)."""
    n = poses.q_rad.shape[1]
    header = ["target", "fiducial", *(f"q{i}_deg" for i in range(1, n + 1)), *POSE_COLUMNS]
    body = np.column_stack([np.rad2deg(poses.q_rad), poses.S[:, :3, 3], np.rad2deg(se3.to_rotvec(poses.S))])
    fmt = ["%.9f"] * n + ["%.6f"] * 3 + ["%.9f"] * 3
    write_id_table(path, header, poses.target, poses.fiducial, body, fmt)
