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
- any other 6-DOF CSV described by a column mapping (TOML, see collector/formats/presets/ipa-ur10.toml):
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
from dataclasses import dataclass, replace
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
# a plain decimal number, ASCII only: float() would also take '4_5.1' (= 45.1) and non-ASCII digits
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z")
_NONFINITE = re.compile(r"[+-]?(?:nan|inf|infinity)\Z", re.IGNORECASE)
_INT_LIMIT = 2**31 - 1  # target / fiducial ids
PLATE_FIT_MM = 1.0  # median rms of a nominal plate onto the triplets: SMR noise is ~0.025 mm
POS_LIMIT = (fileio.POSITION_LIMIT_MM, "mm")
ANGLE_LIMIT = (fileio.ANGLE_LIMIT_DEG, "deg")
JOINT_LIMIT = (fileio.JOINT_LIMIT_DEG, "deg")


# ---- low-level table reading ------------------------------------------------------------------
@dataclass
class Table:
    """Raw cells of a delimited file: header names, rows of strings and their physical line numbers."""

    path: Path
    header: list[str]
    rows: list[list[str]]
    lines: list[int]

    def column(self, name: str, decimal: str = ".", integer: bool = False,
               limit: tuple[float, str] | None = None) -> np.ndarray:
        """One column as floats (or ints), all finite, every cell a plain decimal number (no '4_5', no
        non-ASCII digits: Python's float() would take them) and within ±limit = (value, unit) if given;
        the first bad cell raises with file:line."""
        j = self.header.index(name)
        raw = [r[j].strip() for r in self.rows]
        cells = [c.replace(decimal, ".") for c in raw] if decimal != "." else raw
        for cell, text, line in zip(cells, raw, self.lines, strict=True):
            if not _NUMBER.match(cell):
                what = "is not a finite number" if _NONFINITE.match(cell) else "is not a number"
                raise UserError(f"{self.where(line)}: column {name}: {text!r} {what}")
        values = np.array(cells, dtype=float)
        if integer:
            bad = (values != np.round(values)) | (np.abs(values) > _INT_LIMIT)
            if bad.any():
                i = int(np.argmax(bad))
                raise UserError(f"{self.where(self.lines[i])}: column {name}: {raw[i]!r} is not an integer"
                                f" (|id| <= {_INT_LIMIT})")
            return values.astype(int)
        if limit is not None:
            self._check_range(name, values, raw, *limit)
        return values

    def _check_range(self, name: str, values: np.ndarray, raw: list[str], limit: float, unit: str) -> None:
        bad = np.abs(values) > limit
        if bad.any():
            i = int(np.argmax(bad))
            raise UserError(f"{self.where(self.lines[i])}: column {name}: {raw[i]!r} is outside the "
                            f"plausible range ±{limit:g} {unit}: check the units and the export")

    def columns(self, names: tuple[str, ...] | list[str], decimal: str = ".",
                limit: tuple[float, str] | None = None) -> Array:
        return np.stack([self.column(n, decimal, limit=limit) for n in names], axis=-1)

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
    for row in _rows(reader, path):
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


def _rows(reader: csv.Reader, path: Path) -> object:
    """The reader's rows; a csv-level failure (a field over the csv module's size limit) is one line."""
    while True:
        try:
            yield next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise UserError(f"{path.name}:{reader.line_num}: unreadable CSV: {one_line(exc)}") from None


def read_text(path: Path) -> str:
    """A text file's content (UTF-8, a BOM dropped); a missing, unreadable, binary or non-regular file
    (a folder, a device such as /dev/null, a FIFO) is one line."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder, not a file")
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    if not path.is_file():
        kind = fileio.node_kind(path.stat().st_mode) or "special file"
        raise UserError(f"{path}: is a {kind}, not a regular file")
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
            fix = (f"for a localcal CSV (campaign, canonical 6-DOF) give --separator {other!r} (and "
                   "--decimal ',' for decimal commas); other 6-DOF layouts need --preset or --mapping"
                   if separator == "," else "check the separator (--separator, or the mapping's)")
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
    n = _joint_count(table, n_joints)
    _check_header(table, campaign_header(n), "campaign CSV")
    target, fiducial = _groups(table, "target", "fiducial")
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


def check_layout(separator: str, decimal: str) -> None:
    """The separator and decimal mark of a CSV: one character each, decimal '.' or ',', not the same."""
    if (not isinstance(separator, str) or len(separator) != 1 or separator in "\r\n\"" or separator.isalnum()
            or decimal not in (".", ",") or separator == decimal):
        raise UserError(f"separator {separator!r}, decimal {decimal!r}: the separator must be one "
                        "character (not a letter, digit, quote or line break), the decimal '.' or ',', "
                        "and the two must differ")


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
        joints=cols("joints", "columns", None), position=cols("position", "columns", 3),
        rotation=cols("rotation", "columns", 3),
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
        _check_header(table, needed, f"{mapping.name} 6-DOF CSV")
    missing = [c for c in needed if c not in table.header]
    std = {}
    for key, columns in (("position", mapping.position_std), ("rotation", mapping.rotation_std)):
        present = [c for c in columns or () if c in table.header]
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
    target, fiducial = _groups(table, mapping.target, mapping.fiducial)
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
    _write(path, header, poses.target, poses.fiducial, body, ["%.9f"] * n + ["%.6f"] * 3 + ["%.9f"] * 3)


def _write(path: str | Path, header: list[str], target: np.ndarray, fiducial: np.ndarray,
           body: Array, fmt: list[str]) -> None:
    f = io.StringIO()
    f.write(",".join(header) + "\n")
    np.savetxt(f, np.column_stack([target, fiducial, body]), delimiter=",", fmt=["%d", "%d", *fmt])
    write_atomic(path, f.getvalue())


def check_output(path: str | Path, inputs: tuple | list = ()) -> Path:
    """An output path that may be written (see calib.fileio.check_output_path): not an input, not a
    folder, device, FIFO, socket, link or read-only file, its folder exists. Overwriting a file is normal."""
    return fileio.check_output_path(path, inputs)


def write_atomic(path: str | Path, text: str) -> None:
    """Check the output path, then write it atomically (never a half-written file)."""
    fileio.write_atomic(check_output(path), text)


# ---- one entry point -------------------------------------------------------------------------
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
    if preset or mapping:
        if fmt == "campaign":
            raise UserError("a column mapping/preset describes 6-DOF data, not a campaign CSV: for a "
                            "campaign CSV with another layout give --separator and --decimal")
        if plate is not None or tool_mm is not None:
            raise UserError("--plate and --tool-mm apply to SMR (campaign) data, not to 6-DOF data")
        if separator is not None or decimal is not None:
            raise UserError("--separator and --decimal describe a localcal CSV; a preset or mapping gives "
                            "its own (separator, decimal keys)")
        return read_6dof_csv(path, load_mapping(preset or mapping), n_joints=n_joints)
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
        canonical = replace(canonical_mapping(_joint_count(table, n_joints)), separator=sep, decimal=dec)
        return read_6dof_csv(path, canonical, n_joints=n_joints, strict=True)
    read_table(path, sep)  # raises the precise reason for empty or ragged files
    raise UserError(
        f"{Path(path).name}: header is neither a campaign CSV (target,fiducial,q*_deg,smr*_mm) nor a "
        "canonical 6-DOF CSV (…,x_mm,…,rz_deg): give --format 6dof with --preset or --mapping"
    )


def load_structured(path: Path, what: str) -> object:
    """A JSON (or, by suffix, TOML) document; bad syntax, NaN/Infinity tokens and nesting too deep for the
    parser are one line naming the file."""
    text = read_text(path)
    try:
        if path.suffix.lower() == ".toml":
            return tomllib.loads(text)
        return json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise UserError(f"{path.name}:{exc.lineno}: not valid JSON ({what}): {exc.msg}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path.name}: not valid TOML ({what}): {one_line(exc)}") from None
    except RecursionError:
        raise UserError(f"{path.name}: nested too deeply to be a {what}") from None
    except ValueError as exc:  # _no_constant
        raise UserError(f"{path.name}: {exc} ({what})") from None


def parse_numbers(text: str, n: int, what: str, limit: tuple[float, str]) -> np.ndarray:
    """n comma-separated plain numbers from an option ('x,y,z'), finite and within ±limit."""
    cells = [c.strip() for c in text.split(",")]
    if len(cells) != n or not all(_NUMBER.match(c) for c in cells):
        count = {2: "two", 3: "three", 6: "six"}.get(n, str(n))
        raise UserError(f"{what} {text!r}: expected {count} numbers separated by ',' (plain decimals)")
    v = np.array(cells, dtype=float)
    if np.any(np.abs(v) > limit[0]):
        raise UserError(f"{what} {text!r}: outside the plausible range ±{limit[0]:g} {limit[1]}")
    return v


def _no_constant(token: str) -> float:
    raise ValueError(f"{token} is not a number JSON allows")


def numbers(value: object, where: str, shape: tuple[int, ...], limit: tuple[float, str],
            what: str = "") -> np.ndarray:
    """A nested list of plain numbers (not true/false, not strings) of `shape`, finite, within ±limit."""
    def flat(v: object) -> list:
        return [x for item in v for x in flat(item)] if isinstance(v, list | tuple) else [v]

    try:
        items = flat(value)
    except RecursionError:
        raise UserError(f"{where}: nested too deeply") from None
    ok = all(isinstance(x, int | float) and not isinstance(x, bool) for x in items)
    arr = np.asarray(value, dtype=float) if ok and _regular(value, shape) else None
    if arr is None or arr.shape != shape:
        what = what or f"{' x '.join(map(str, shape))} numbers"
        raise UserError(f"{where} must be {what}, got {one_line(json.dumps(value, default=str))[:80]}")
    if not np.all(np.isfinite(arr)):
        raise UserError(f"{where}: values must be finite, got {arr.tolist()}")
    if np.any(np.abs(arr) > limit[0]):
        raise UserError(f"{where}: {arr.ravel()[np.argmax(np.abs(arr).ravel())]:g} is outside the plausible "
                        f"range ±{limit[0]:g} {limit[1]}")
    return arr


def _regular(value: object, shape: tuple[int, ...]) -> bool:
    """value is nested lists of exactly `shape` (so numpy never builds an object or ragged array)."""
    if not shape:
        return not isinstance(value, list | tuple)
    return (isinstance(value, list | tuple) and len(value) == shape[0]
            and all(_regular(v, shape[1:]) for v in value))


def load_plate(path: str | Path, tool_mm: np.ndarray | None = None) -> object:
    """Nominal plate geometry from a JSON or TOML file.

    Either ``holders_mm = [[x, y, z], ...]`` (three holder centres in any plate frame, e.g. from a
    drawing) or the ``points_mm``/``tool_mm`` form that calib.triplet.PlateGeometry.to_dict writes.
    """
    path = Path(path)
    doc = load_structured(path, "plate file")
    if isinstance(doc, dict) and "holders_mm" in doc:
        holders = numbers(doc["holders_mm"], f"{path.name}: holders_mm", (3, 3), POS_LIMIT,
                          "three [x, y, z] points (mm)")
        bad = triplet.triplet_problem(holders)
        if bad:
            raise UserError(f"{path.name}: holders_mm: {bad}")
        tool = tool_mm
        if tool is None and doc.get("tool_mm") is not None:
            tool = numbers(doc["tool_mm"], f"{path.name}: tool_mm", (3,), POS_LIMIT)
        return triplet.PlateGeometry.from_nominal(holders, tool)
    if not isinstance(doc, dict) or "points_mm" not in doc:
        raise UserError(f"{path.name}: a plate file needs holders_mm = [[x, y, z], [..], [..]] (mm)")
    try:
        points = doc["points_mm"]
        pts = [[p[k] for k in ("x_mm", "y_mm", "z_mm")] for p in points] if isinstance(points, list) else None
        tool_doc = doc.get("tool_mm", {"x_mm": 0.0, "y_mm": 0.0, "z_mm": 0.0})
        tool_v = [tool_doc[k] for k in ("x_mm", "y_mm", "z_mm")]
    except (KeyError, TypeError) as exc:
        raise UserError(f"{path.name}: plate geometry: bad or missing field {one_line(exc)}") from None
    P = numbers(pts, f"{path.name}: points_mm", (3, 3), POS_LIMIT)
    bad = triplet.triplet_problem(P)
    if bad:
        raise UserError(f"{path.name}: points_mm: {bad}")
    tool = numbers(tool_v, f"{path.name}: tool_mm", (3,), POS_LIMIT) if tool_mm is None else tool_mm
    return triplet.PlateGeometry(P, tool)


# ---- world poses for `localcal correct` ------------------------------------------------------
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
                seeds.append(numbers([item[k] for k in joints], f"{path.name}: pose {i}", (len(joints),),
                                     JOINT_LIMIT) if joints else None)
                item = [item[k] for k in POSE_COLUMNS]
            else:
                seeds.append(None)
            v = numbers(item, f"{path.name}: pose {i}", (6,), (np.inf, ""))
            for name, lim, x in zip(POSE_COLUMNS, [POS_LIMIT] * 3 + [ANGLE_LIMIT] * 3, v, strict=True):
                if abs(x) > lim[0]:
                    raise UserError(f"{path.name}: pose {i}: {name} {x:g} is outside the plausible range "
                                    f"±{lim[0]:g} {lim[1]}")
            rows.append(v)
        pose = np.array(rows)
        if all(sd is None for sd in seeds):
            q = None
        elif any(sd is None for sd in seeds) or len({len(sd) for sd in seeds}) != 1:
            raise UserError(f"{path.name}: give the same joints q1_deg..qN_deg for every pose or for none")
        else:
            q = np.deg2rad(np.array(seeds))
    else:
        table = read_table(path)
        joints = _seed_columns(table.header, table.where(1))
        _check_header(table, [*POSE_COLUMNS, *joints], "pose CSV")
        pose = np.column_stack([table.columns(POSE_COLUMNS[:3], limit=POS_LIMIT),
                                table.columns(POSE_COLUMNS[3:], limit=ANGLE_LIMIT)])
        q = np.deg2rad(table.columns(joints, limit=JOINT_LIMIT)) if joints else None
    return se3.from_rotvec(np.deg2rad(pose[:, 3:]), pose[:, :3]), q


def _seed_columns(names: list[str], where: str) -> list[str]:
    """The q1_deg..qN_deg names among a pose file's columns: none, or all of 1..N."""
    idx = sorted(int(m.group(1)) for c in names if (m := _Q_RE.match(c)))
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
    write_atomic(path, f.getvalue())
