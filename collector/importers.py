"""Measured data from files into a `calib.dataset.PoseSet` (mm, radians), and back out.

Formats read (every bad cell is reported as ``file:line: column NAME: ...``, never a traceback):

- campaign CSV (SMR triplets, mirrors the paper's output file)::

      target,fiducial,q1_deg,...,qN_deg,smr1_x_mm,smr1_y_mm,smr1_z_mm,...,smr3_z_mm

  one row per pose; fiducial 0 is the target pose itself, target -1 marks dense poses without a
  target. S_j comes from registering the plate (nominal holders if given, else the Procrustes mean
  shape of all triplets) onto each triplet.
- canonical 6-DOF CSV (what ``localcal import`` writes for 6-DOF data)::

      target,fiducial,q1_deg,...,qN_deg,x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg

  (x,y,z) the end-effector origin in the sensor frame, (rx,ry,rz) its rotation vector in degrees.
- any other 6-DOF CSV described by a column mapping (TOML, see collector/presets/ipa-ur10.toml):
  separator, decimal mark, joint/position/rotation columns with units, Euler convention (scipy
  sequence, upper case = intrinsic), optional target/fiducial and standard-deviation columns.

Lines starting with '#' before the header are comments. Parsing is per column with numpy.
"""

from __future__ import annotations

import csv
import io
import json
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from calib import fileio, se3, triplet
from calib.dataset import NO_TARGET, PoseSet
from calib.se3 import Array
from collector.errors import UserError, one_line

PRESET_DIR = Path(__file__).parent / "presets"
SMR_COLUMNS = tuple(f"smr{i}_{a}_mm" for i in (1, 2, 3) for a in "xyz")
POSE_COLUMNS = ("x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg")
_Q_RE = re.compile(r"^q(\d+)_deg$")
_UNITS = {"rad": 1.0, "deg": np.pi / 180.0, "mm": 1.0, "m": 1000.0}


# ---- low-level table reading ------------------------------------------------------------------
@dataclass
class Table:
    """Raw cells of a delimited file: header names, rows of strings and their physical line numbers."""

    path: Path
    header: list[str]
    rows: list[list[str]]
    lines: list[int]

    def column(self, name: str, decimal: str = ".", integer: bool = False) -> np.ndarray:
        """One column as floats (or ints), all finite; the first bad cell raises with file:line."""
        j = self.header.index(name)
        raw = [r[j].strip() for r in self.rows]
        cells = [c.replace(decimal, ".") for c in raw] if decimal != "." else raw
        try:
            values = np.array(cells, dtype=float)
        except ValueError:
            values = None
        if values is None or not np.all(np.isfinite(values)):
            for cell, text, line in zip(cells, raw, self.lines, strict=True):
                try:
                    v = float(cell)
                except ValueError:
                    raise UserError(f"{self.where(line)}: column {name}: {text!r} is not a number") from None
                if not np.isfinite(v):
                    raise UserError(f"{self.where(line)}: column {name}: {text!r} is not a finite number")
        if integer:
            bad = values != np.round(values)
            if bad.any():
                i = int(np.argmax(bad))
                raise UserError(f"{self.where(self.lines[i])}: column {name}: {raw[i]!r} is not an integer")
            return values.astype(int)
        return values

    def columns(self, names: tuple[str, ...] | list[str], decimal: str = ".") -> Array:
        return np.stack([self.column(n, decimal) for n in names], axis=-1)

    def where(self, line: int | None = None) -> str:
        return f"{self.path.name}" if line is None else f"{self.path.name}:{line}"


def read_table(path: str | Path, separator: str = ",") -> Table:
    """Header and rows of a delimited text file; empty files, ragged rows and no data rows raise."""
    path = Path(path)
    text = read_text(path)
    reader = csv.reader(text.splitlines(), delimiter=separator)
    header: list[str] | None = None
    rows: list[list[str]] = []
    lines: list[int] = []
    for row in reader:
        if not row or all(not c.strip() for c in row):
            continue
        if header is None:
            if row[0].lstrip().startswith("#"):
                continue
            header = [c.strip() for c in row]
            _check_separator(path, reader.line_num, header, separator)
            dup = sorted({c for c in header if header.count(c) > 1})
            if dup:
                raise UserError(f"{path.name}:{reader.line_num}: header repeats column(s) {', '.join(dup)}")
            continue
        if len(row) != len(header):
            raise UserError(
                f"{path.name}:{reader.line_num}: expected {len(header)} fields "
                f"(separator {separator!r}), got {len(row)}"
            )
        rows.append(row)
        lines.append(reader.line_num)
    if header is None:
        raise UserError(f"{path.name}: empty file (no header)")
    if not rows:
        raise UserError(f"{path.name}: header but no data rows")
    return Table(path, header, rows, lines)


def read_text(path: Path) -> str:
    """A text file's content (UTF-8, a BOM dropped); a missing, unreadable or binary file is one line."""
    if path.is_dir():
        raise UserError(f"{path}: is a folder, not a file")
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise UserError(f"{path.name}: not a text file (UTF-8): {exc.reason} at byte {exc.start}") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror or exc}") from None


def _check_separator(path: Path, line: int, header: list[str], separator: str) -> None:
    """A header that is one cell holding another separator: say so instead of 'ragged row' later."""
    if len(header) != 1:
        return
    for other in (";", "\t", ",", "|"):
        if other != separator and other in header[0]:
            fix = ("localcal CSVs use ',' and '.'; other layouts need --preset or --mapping "
                   "(separator, decimal)" if separator == "," else "check the mapping's separator")
            raise UserError(f"{path.name}:{line}: the header is one column split by {other!r}, "
                            f"not by {separator!r}: {fix}")


def _check_header(table: Table, expected: list[str], what: str) -> None:
    missing = [c for c in expected if c not in table.header]
    unexpected = [c for c in table.header if c not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing columns {', '.join(missing)}")
        if unexpected:
            parts.append(f"unexpected columns {', '.join(unexpected)}")
        raise UserError(f"{table.where(1)}: not a {what} header: {'; '.join(parts)}")


def _joint_count(table: Table, n_joints: int | None) -> int:
    idx = sorted(int(m.group(1)) for c in table.header if (m := _Q_RE.match(c)))
    if not idx:
        raise UserError(f"{table.where(1)}: no joint columns q1_deg..qN_deg in the header")
    n = max(idx)
    if n_joints is not None and n != n_joints:
        raise UserError(
            f"{table.where(1)}: has {n} joint columns (q1_deg..q{n}_deg) "
            f"but the robot model has {n_joints} joints"
        )
    return n


def _groups(table: Table, target_col: str | None, fiducial_col: str | None) -> tuple[np.ndarray, np.ndarray]:
    """Target/fiducial ids, checked: fiducial >= 0, target >= -1, no duplicate (target, fiducial)."""
    J = len(table.rows)
    target = table.column(target_col, integer=True) if target_col else np.full(J, NO_TARGET)
    fiducial = table.column(fiducial_col, integer=True) if fiducial_col else np.zeros(J, dtype=int)
    checks = ((target_col, target, target < NO_TARGET, "below -1 (-1 marks a pose without target)"),
              (fiducial_col, fiducial, fiducial < 0, "negative"))
    for name, values, bad, what in checks:
        if bad.any():
            i = int(np.argmax(bad))
            raise UserError(f"{table.where(table.lines[i])}: column {name}: {values[i]} is {what}")
    grouped = target != NO_TARGET
    if grouped.any():
        seen: dict[tuple[int, int], int] = {}
        for i in np.flatnonzero(grouped):
            key = (int(target[i]), int(fiducial[i]))
            if key in seen:
                raise UserError(
                    f"{table.where(table.lines[i])}: duplicate (target {key[0]}, fiducial {key[1]}), "
                    f"first on line {seen[key]}"
                )
            seen[key] = table.lines[i]
        ids = np.unique(target[grouped])
        has_zero = np.isin(ids, target[grouped & (fiducial == 0)])
        if not has_zero.all():
            first = ids[~has_zero][0]
            raise UserError(f"{table.where()}: target {first} has no fiducial 0 (the target pose itself)")
    return target, fiducial


# ---- campaign CSV (SMR triplets) -------------------------------------------------------------
def campaign_header(n_joints: int) -> list[str]:
    return ["target", "fiducial", *(f"q{i}_deg" for i in range(1, n_joints + 1)), *SMR_COLUMNS]


def read_campaign_csv(
    path: str | Path,
    *,
    n_joints: int | None = None,
    plate: object | None = None,
    tool_mm: np.ndarray | None = None,
) -> PoseSet:
    """A campaign CSV → PoseSet with S_j from the SMR triplets (see module docstring).

    plate: a calib.triplet.PlateGeometry (nominal holders); None uses the Procrustes mean shape of all
    triplets, with the end-effector origin at tool_mm (plate frame) if given.
    """
    table = read_table(path)
    n = _joint_count(table, n_joints)
    _check_header(table, campaign_header(n), "campaign CSV")
    target, fiducial = _groups(table, "target", "fiducial")
    q = np.deg2rad(table.columns([f"q{i}_deg" for i in range(1, n + 1)]))
    P = table.columns(SMR_COLUMNS).reshape(-1, 3, 3)
    geometry = plate if plate is not None else triplet.PlateGeometry.from_measurements(P, tool_mm)
    S, rms = triplet.register(geometry, P)
    meta = {"format": "campaign", "register_rms_mm": np.asarray(rms), "plate": geometry}
    return PoseSet(q, S, target, fiducial, P, source=str(path), meta=meta)


def write_campaign_csv(poses: PoseSet, path: str | Path) -> None:
    """The campaign CSV of a PoseSet holding SMR points (joints in degrees, SMR centres in mm)."""
    if poses.smr_mm is None:
        raise UserError("the pose set has no SMR points: write it as a 6-DOF CSV instead")
    n = poses.q_rad.shape[1]
    body = np.column_stack([np.rad2deg(poses.q_rad), poses.smr_mm.reshape(-1, 9)])
    _write(path, campaign_header(n), poses.target, poses.fiducial, body, ["%.9f"] * n + ["%.6f"] * 9)


# ---- 6-DOF CSV: column mapping ---------------------------------------------------------------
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
    """A ColumnMapping from a TOML file, or a shipped preset by name (collector/presets/NAME.toml)."""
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
    """Validate a mapping document (unknown keys, column counts, units) into a ColumnMapping."""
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

    def cols(section: str, n: int | None) -> tuple[str, ...]:
        c = doc[section]["columns"]
        if not isinstance(c, list) or not all(isinstance(x, str) for x in c) or (n and len(c) != n):
            raise UserError(f"{where}: [{section}] columns must be a list of {n or 'N'} column names")
        return tuple(c)

    def unit(section: str, default: str, allowed: tuple[str, ...]) -> str:
        u = doc[section].get("unit", default)
        if u not in allowed:
            raise UserError(f"{where}: [{section}] unit {u!r} is not one of {', '.join(allowed)}")
        return u

    convention = doc["rotation"].get("convention", "XYZ")
    if convention != "rotvec":
        try:
            Rotation.from_euler(convention, [0.0, 0.0, 0.0])
        except ValueError:
            raise UserError(
                f"{where}: [rotation] convention {convention!r} is not 'rotvec' nor a scipy Euler "
                "sequence (e.g. 'XYZ' intrinsic, 'xyz' extrinsic)"
            ) from None
    std = doc.get("std", {})
    groups = doc.get("groups", {})
    separator, decimal = doc.get("separator", ","), doc.get("decimal", ".")
    if len(separator) != 1 or decimal not in (".", ",") or separator == decimal:
        raise UserError(f"{where}: separator must be one character and decimal '.' or ',' (and differ)")
    return ColumnMapping(
        joints=cols("joints", None), position=cols("position", 3), rotation=cols("rotation", 3),
        joint_unit=unit("joints", "rad", ("rad", "deg")), position_unit=unit("position", "mm", ("mm", "m")),
        rotation_unit=unit("rotation", "deg", ("rad", "deg")), convention=convention,
        separator=separator, decimal=decimal, target=groups.get("target"), fiducial=groups.get("fiducial"),
        position_std=tuple(std["position"]) if "position" in std else None,
        rotation_std=tuple(std["rotation"]) if "rotation" in std else None,
        model=doc.get("model"), name=doc.get("name", where),
    )


def read_6dof_csv(path: str | Path, mapping: ColumnMapping, *, n_joints: int | None = None) -> PoseSet:
    """A 6-DOF CSV described by `mapping` → PoseSet (S_j = probe pose in the tracker frame)."""
    table = read_table(path, mapping.separator)
    needed = [*mapping.joints, *mapping.position, *mapping.rotation]
    needed += [c for c in (mapping.target, mapping.fiducial) if c]
    needed += [*(mapping.position_std or ()), *(mapping.rotation_std or ())]
    missing = [c for c in needed if c not in table.header]
    if missing:
        raise UserError(f"{table.where(1)}: missing columns {', '.join(missing)} (mapping {mapping.name})")
    if n_joints is not None and len(mapping.joints) != n_joints:
        raise UserError(
            f"{table.where()}: mapping {mapping.name} has {len(mapping.joints)} joint columns but the "
            f"robot model has {n_joints} joints"
        )
    d = mapping.decimal
    q = table.columns(mapping.joints, d) * _UNITS[mapping.joint_unit]
    t = table.columns(mapping.position, d) * _UNITS[mapping.position_unit]
    angles = table.columns(mapping.rotation, d)
    if mapping.convention == "rotvec":
        R = Rotation.from_rotvec(angles * _UNITS[mapping.rotation_unit]).as_matrix()
    else:
        in_deg = mapping.rotation_unit == "deg"
        R = Rotation.from_euler(mapping.convention, angles, degrees=in_deg).as_matrix()
    target, fiducial = _groups(table, mapping.target, mapping.fiducial)
    meta: dict = {"format": "6dof", "mapping": mapping.name}
    if mapping.model:
        meta["model"] = mapping.model
    if mapping.position_std:
        meta["position_std_mm"] = table.columns(mapping.position_std, d) * _UNITS[mapping.position_unit]
    if mapping.rotation_std:
        meta["rotation_std_rad"] = table.columns(mapping.rotation_std, d) * _UNITS[mapping.rotation_unit]
    return PoseSet(q, se3.make(R, t), target, fiducial, None, source=str(path), meta=meta)


def write_6dof_csv(poses: PoseSet, path: str | Path) -> None:
    """The canonical 6-DOF CSV of a PoseSet (joints in degrees, position mm, rotation vector degrees)."""
    n = poses.q_rad.shape[1]
    header = ["target", "fiducial", *(f"q{i}_deg" for i in range(1, n + 1)), *POSE_COLUMNS]
    body = np.column_stack([np.rad2deg(poses.q_rad), poses.S[:, :3, 3], np.rad2deg(se3.to_rotvec(poses.S))])
    _write(path, header, poses.target, poses.fiducial, body, ["%.9f"] * n + ["%.6f"] * 3 + ["%.9f"] * 3)


def _write(path: str | Path, header: list[str], target: np.ndarray, fiducial: np.ndarray,
           body: Array, fmt: list[str]) -> None:
    f = io.StringIO()
    f.write(",".join(header) + "\n")
    np.savetxt(f, np.column_stack([target, fiducial, body]), delimiter=",", fmt=["%d", "%d", *fmt])
    write_atomic(path, f.getvalue())


def check_output(path: str | Path) -> Path:
    """An output path that can be written: not a folder, its folder exists. Overwriting a file is normal."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder; give a file name to write")
    if not path.parent.is_dir():
        raise UserError(f"{path}: folder {path.parent} does not exist")
    return path


def write_atomic(path: str | Path, text: str) -> None:
    """Check the output path, then write it atomically (never a half-written file)."""
    fileio.write_atomic(check_output(path), text)


# ---- one entry point -------------------------------------------------------------------------
def sniff_format(path: str | Path) -> str:
    """'campaign' or '6dof-canonical' from the header of a localcal CSV; '' when it is neither."""
    try:
        header = read_table(path).header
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
) -> PoseSet:
    """Any supported measurement file → PoseSet. fmt: 'campaign' | '6dof' | None (guess from header).

    A 6-DOF file with --preset/--mapping is read through that mapping, else as the canonical CSV.
    """
    if fmt not in (None, "campaign", "6dof"):
        raise UserError(f"unknown format '{fmt}' (campaign or 6dof)")
    if preset and mapping:
        raise UserError("give either a preset or a mapping file, not both")
    if preset or mapping:
        if fmt == "campaign":
            raise UserError("a column mapping/preset describes 6-DOF data, not a campaign CSV")
        if plate is not None or tool_mm is not None:
            raise UserError("--plate and --tool-mm apply to SMR (campaign) data, not to 6-DOF data")
        return read_6dof_csv(path, load_mapping(preset or mapping), n_joints=n_joints)
    kind = sniff_format(path)
    campaign = fmt == "campaign" or (fmt is None and kind == "campaign")
    if not campaign and (plate is not None or tool_mm is not None):
        raise UserError(f"{Path(path).name}: --plate and --tool-mm apply to SMR (campaign) data, "
                        "not to 6-DOF data")
    if campaign:
        geometry = load_plate(plate, tool_mm) if plate else None
        return read_campaign_csv(path, n_joints=n_joints, plate=geometry, tool_mm=tool_mm)
    if kind == "6dof-canonical" or fmt == "6dof":
        table = read_table(path)
        return read_6dof_csv(path, canonical_mapping(_joint_count(table, n_joints)), n_joints=n_joints)
    read_table(path)  # raises the precise reason for empty or ragged files
    raise UserError(
        f"{Path(path).name}: header is neither a campaign CSV (target,fiducial,q*_deg,smr*_mm) nor a "
        "canonical 6-DOF CSV (…,x_mm,…,rz_deg): give --format 6dof with --preset or --mapping"
    )


def load_plate(path: str | Path, tool_mm: np.ndarray | None = None) -> object:
    """Nominal plate geometry from a JSON or TOML file.

    Either ``holders_mm = [[x, y, z], ...]`` (three holder centres in any plate frame, e.g. from a
    drawing) or the ``points_mm``/``tool_mm`` form that calib.triplet.PlateGeometry.to_dict writes.
    """
    path = Path(path)
    text = read_text(path)
    try:
        doc = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path.name}: cannot parse plate file: {exc}") from None
    try:
        if isinstance(doc, dict) and "holders_mm" in doc:
            holders = np.asarray(doc["holders_mm"], dtype=float)
            if holders.shape != (3, 3) or not np.all(np.isfinite(holders)):
                raise ValueError(f"holders_mm must be three finite [x, y, z] points, got {holders.shape}")
            tool = tool_mm if tool_mm is not None else doc.get("tool_mm")
            tool = None if tool is None else np.asarray(tool, dtype=float)
            return triplet.PlateGeometry.from_nominal(holders, tool)
        plate = triplet.PlateGeometry.from_dict(doc)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{path.name}: {one_line(exc)}") from None
    if tool_mm is not None:
        plate.tool_mm = np.asarray(tool_mm, dtype=float).reshape(3)
    return plate


# ---- world poses for `localcal correct` ------------------------------------------------------
def read_world_poses(path: str | Path) -> Array:
    """Poses to correct, in the sensor/world frame: CSV x_mm..rz_deg (rotation vector) or JSON list.

    JSON: a list of objects with the same six keys, or of [x, y, z, rx, ry, rz] lists. → (N, 4, 4)
    """
    path = Path(path)
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(read_text(path))
        except json.JSONDecodeError as exc:
            raise UserError(f"{path.name}:{exc.lineno}: not valid JSON: {exc.msg}") from None
        if not isinstance(doc, list) or not doc:
            raise UserError(f"{path.name}: expected a non-empty JSON list of poses")
        rows = []
        for i, item in enumerate(doc):
            try:
                vals = [item[k] for k in POSE_COLUMNS] if isinstance(item, dict) else list(item)
                v = np.asarray(vals, dtype=float)
            except (KeyError, TypeError, ValueError) as exc:
                raise UserError(f"{path.name}: pose {i}: needs {', '.join(POSE_COLUMNS)} ({exc})") from None
            if v.shape != (6,) or not np.all(np.isfinite(v)):
                raise UserError(f"{path.name}: pose {i}: expected six finite numbers, got {vals!r}")
            rows.append(v)
        pose = np.array(rows)
    else:
        table = read_table(path)
        missing = [c for c in POSE_COLUMNS if c not in table.header]
        if missing:
            raise UserError(f"{table.where(1)}: not a pose CSV header: missing columns {', '.join(missing)}")
        pose = table.columns(POSE_COLUMNS)
    return se3.from_rotvec(np.deg2rad(pose[:, 3:]), pose[:, :3])


def write_world_poses(T: Array, path: str | Path) -> None:
    """Poses (N, 4, 4) as the x_mm..rz_deg CSV that read_world_poses reads."""
    body = np.column_stack([T[:, :3, 3], np.rad2deg(se3.to_rotvec(T))])
    f = io.StringIO()
    f.write(",".join(POSE_COLUMNS) + "\n")
    np.savetxt(f, body, delimiter=",", fmt="%.9f")
    write_atomic(path, f.getvalue())
