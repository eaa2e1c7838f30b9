"""Numbers given on the command line: '--tool-mm 1,2,3', '--seed-deg q1,...,qn', '--targets 0,5,48'.

Every cell goes through collector.formats.numbers (plain ASCII decimals, finite); a refusal is one line
naming the option, the text, how many numbers it wants and their unit.
"""

from __future__ import annotations

import numpy as np

from collector.errors import UserError
from collector.formats import numbers

_COUNT = {1: "one", 2: "two", 3: "three", 6: "six"}


def parse_vector(text: str, n: int | None, option: str, unit: str,
                 limit: tuple[float, str] | None = None, positive: bool = False) -> np.ndarray:
    """n comma-separated plain numbers (n None: one or more), within ±limit, > 0 if positive → (n,)."""
    cells = [c.strip() for c in text.split(",")]
    count = "one or more" if n is None else _COUNT.get(n, str(n))
    wanted = f"{count} {'positive ' if positive else ''}numbers separated by ',' ({unit}; plain decimals)"
    if (n is not None and len(cells) != n) or any(numbers.number_problem(c) for c in cells):
        raise UserError(f"{option} {text!r}: expected {wanted}")
    v = np.array([float(c) for c in cells])
    if positive and np.any(v <= 0):
        raise UserError(f"{option} {text!r}: expected {wanted}")
    if limit is not None and np.any(np.abs(v) > limit[0]):
        raise UserError(f"{option} {text!r}: outside the plausible range ±{limit[0]:g} {limit[1]}")
    return v


def parse_ints(text: str, option: str, what: str = "integers", minimum: int | None = None) -> list[int]:
    """One or more comma-separated plain integers ('0,5,48'), each >= minimum if given."""
    cells = [c.strip() for c in text.split(",")]
    try:
        values = [numbers.parse_int(c, option) for c in cells]
    except UserError:
        values = []
    if not values or (minimum is not None and min(values) < minimum):
        low = "" if minimum is None else f" >= {minimum}"
        raise UserError(f"{option} {text!r}: expected {what}{low} separated by ',', like '0,5,48'")
    return values
