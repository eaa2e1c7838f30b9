"""Delimited text tables (CSV with any one-character separator and '.' or ',' decimals): header, rows,
physical line numbers, and columns parsed by collector.formats.numbers. Every bad cell is reported as
``file:line: column NAME: ...``. Lines starting with '#' before the header are comments."""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from calib.dataset import NO_TARGET
from calib.se3 import Array
from collector.errors import UserError, one_line
from collector.formats import numbers
from collector.formats.output_paths import write_checked
from collector.formats.text_files import read_text

if TYPE_CHECKING:
    from _csv import Reader as CsvReader  # what csv.reader returns (csv.pyi does not re-export it)

Q_COLUMN = re.compile(r"^q(\d+)_deg$")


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
            why = numbers.number_problem(cell)
            if why:
                raise UserError(f"{self.where(line)}: column {name}: {text!r} {why}")
        values = np.array(cells, dtype=float)
        if integer:
            bad = (values != np.round(values)) | (np.abs(values) > numbers.INT_LIMIT)
            if bad.any():
                i = int(np.argmax(bad))
                raise UserError(f"{self.where(self.lines[i])}: column {name}: {raw[i]!r} is not an integer"
                                f" (|id| <= {numbers.INT_LIMIT})")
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


def _rows(reader: CsvReader, path: Path) -> Iterator[list[str]]:
    """The reader's rows; a csv-level failure (a field over the csv module's size limit) is one line."""
    while True:
        try:
            yield next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise UserError(f"{path.name}:{reader.line_num}: unreadable CSV: {one_line(exc)}") from None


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


def check_layout(separator: str, decimal: str) -> None:
    """The separator and decimal mark of a CSV: one character each, decimal '.' or ',', not the same."""
    if (not isinstance(separator, str) or len(separator) != 1 or separator in "\r\n\"" or separator.isalnum()
            or decimal not in (".", ",") or separator == decimal):
        raise UserError(f"separator {separator!r}, decimal {decimal!r}: the separator must be one "
                        "character (not a letter, digit, quote or line break), the decimal '.' or ',', "
                        "and the two must differ")


def check_header(table: Table, expected: list[str], what: str) -> None:
    """The header holds exactly `expected` (any order): else the missing and the unexpected columns."""
    missing = [c for c in expected if c not in table.header]
    unexpected = [c for c in table.header if c not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing columns {', '.join(missing)}")
        if unexpected:
            parts.append(f"unexpected columns {', '.join(unexpected)}")
        raise UserError(f"{table.where(1)}: not a {what} header: {'; '.join(parts)}")


def joint_count(table: Table, n_joints: int | None) -> int:
    """N of the q1_deg..qN_deg columns, equal to the robot model's joints if given."""
    idx = sorted(int(m.group(1)) for c in table.header if (m := Q_COLUMN.match(c)))
    if not idx:
        raise UserError(f"{table.where(1)}: no joint columns q1_deg..qN_deg in the header")
    n = max(idx)
    if n_joints is not None and n != n_joints:
        raise UserError(
            f"{table.where(1)}: has {n} joint columns (q1_deg..q{n}_deg) "
            f"but the robot model has {n_joints} joints"
        )
    return n


def groups(table: Table, target_col: str | None, fiducial_col: str | None) -> tuple[np.ndarray, np.ndarray]:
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
        for r in np.flatnonzero(grouped):
            key = (int(target[r]), int(fiducial[r]))
            if key in seen:
                raise UserError(
                    f"{table.where(table.lines[r])}: duplicate (target {key[0]}, fiducial {key[1]}), "
                    f"first on line {seen[key]}"
                )
            seen[key] = table.lines[r]
        ids = np.unique(target[grouped])
        has_zero = np.isin(ids, target[grouped & (fiducial == 0)])
        if not has_zero.all():
            first = ids[~has_zero][0]
            raise UserError(f"{table.where()}: target {first} has no fiducial 0 (the target pose itself)")
    return target, fiducial


def write_id_table(path: str | Path, header: list[str], target: np.ndarray, fiducial: np.ndarray,
           body: Array, fmt: list[str]) -> None:
    """A target,fiducial,... table with the given column formats, checked and written atomically."""
    f = io.StringIO()
    f.write(",".join(header) + "\n")
    np.savetxt(f, np.column_stack([target, fiducial, body]), delimiter=",", fmt=["%d", "%d", *fmt])
    write_checked(path, f.getvalue())
