"""The one number parser of every input (files, options): plain ASCII decimals, finite, in range.

Python's float() would also take '4_5.1' (= 45.1), Arabic-Indic or full-width digits, 'nan', 'inf' and
'1e309' (= inf); int() takes '1_0'. None of these is a measured value: each is refused with the place
it came from. JSON documents go through `array`: numbers only (not true/false, not strings), of a shape.
"""

from __future__ import annotations

import json

import numpy as np

from calib.fileio import ANGLE_LIMIT_DEG, JOINT_LIMIT_DEG, POSITION_LIMIT_MM
from calib.number_text import is_integer, number_problem
from collector.errors import UserError, one_line

# (value, unit): the plausible ranges of calib.fileio, beyond which a value is a unit or export error
POS_LIMIT = (POSITION_LIMIT_MM, "mm")
ANGLE_LIMIT = (ANGLE_LIMIT_DEG, "deg")
JOINT_LIMIT = (JOINT_LIMIT_DEG, "deg")
INT_LIMIT = 2**31 - 1  # target / fiducial ids, option integers

def parse_float(text: str, where: str) -> float:
    """One plain finite decimal ('12', '-1.5', '2e-3'); anything else raises `where: 'text' <why>`."""
    cell = text.strip()
    why = number_problem(cell)
    if why:
        raise UserError(f"{where}: {text!r} {why}")
    return float(cell)


def parse_int(text: str, where: str) -> int:
    """One plain integer ('0', '-1', '48'; no '1_0', no '1.0'), |value| <= INT_LIMIT."""
    cell = text.strip()
    if not is_integer(cell) or abs(int(cell)) > INT_LIMIT:
        raise UserError(f"{where}: {text!r} is not an integer (|id| <= {INT_LIMIT})")
    return int(cell)


def check_range(values: np.ndarray, where: str, limit: tuple[float, str]) -> None:
    """Every value within ±limit = (value, unit): else the largest, with the range and its unit."""
    a = np.abs(np.asarray(values, dtype=float)).ravel()
    if a.size and a.max() > limit[0]:
        worst = np.asarray(values, dtype=float).ravel()[int(np.argmax(a))]
        raise UserError(f"{where}: {worst:g} is outside the plausible range ±{limit[0]:g} {limit[1]}")


def array(value: object, where: str, shape: tuple[int, ...], limit: tuple[float, str],
          what: str = "") -> np.ndarray:
    """A JSON/TOML nested list of plain numbers (not true/false, not strings) of `shape`, finite, within
    ±limit."""
    def flat(v: object) -> list:
        return [x for item in v for x in flat(item)] if isinstance(v, list | tuple) else [v]

    try:
        items = flat(value)
    except RecursionError:
        raise UserError(f"{where}: nested too deeply") from None
    ok = all(isinstance(x, int | float) and not isinstance(x, bool) for x in items)
    try:
        arr = np.asarray(value, dtype=float) if ok and _regular(value, shape) else None
    except OverflowError:  # an integer literal beyond a float
        arr = np.full(shape, np.inf)
    if arr is None or arr.shape != shape:
        what = what or f"{' x '.join(map(str, shape))} numbers"
        raise UserError(f"{where} must be {what}, got {one_line(json.dumps(value, default=str))[:80]}")
    if not np.all(np.isfinite(arr)):
        raise UserError(f"{where}: values must be finite, got {arr.tolist()}")
    check_range(arr, where, limit)
    return arr


def _regular(value: object, shape: tuple[int, ...]) -> bool:
    """value is nested lists of exactly `shape` (so numpy never builds an object or ragged array)."""
    if not shape:
        return not isinstance(value, list | tuple)
    return (isinstance(value, list | tuple) and len(value) == shape[0]
            and all(_regular(v, shape[1:]) for v in value))
