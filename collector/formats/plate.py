"""Plate files (JSON or TOML): the nominal holder centres of the SMR plate, read the same way by every
command (`import | build | eval | report --plate`, `plan --plate`, `run --plate`).

Either ``holders_mm = [[x, y, z], [..], [..]]`` (mm, any plate frame; for planning the flange frame) with
optional ``tool_mm = [x, y, z]`` and ``smr_facing = [x, y, z]`` (the SMR aperture axis, flange frame), or
the ``points_mm``/``tool_mm`` form that calib.triplet.PlateGeometry.to_dict writes. Holders that are not
three distinct, non-collinear points are refused: no frame can be registered onto them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib import triplet
from collector.errors import UserError, one_line
from collector.formats import numbers
from collector.formats.numbers import POS_LIMIT
from collector.formats.text_files import load_structured


@dataclass(frozen=True)
class Holders:
    """The holders_mm form of a plate file, checked."""

    holders_mm: np.ndarray  # (3, 3)
    tool_mm: np.ndarray | None  # (3,)
    smr_facing: np.ndarray | None  # (3,), non-zero


def read_holders(path: str | Path, need: str = "") -> Holders:
    """A plate file's holders_mm (+ tool_mm, smr_facing); `need` says what the command wants them for."""
    path = Path(path)
    doc = load_structured(path, "plate file")
    if not isinstance(doc, dict) or "holders_mm" not in doc:
        raise UserError(f"{path.name}: a plate file {need or 'needs'} holders_mm = [[x, y, z], [..], [..]] "
                        "(mm)")
    return _holders(doc, path.name)


def _holders(doc: dict, name: str) -> Holders:
    holders = numbers.array(doc["holders_mm"], f"{name}: holders_mm", (3, 3), POS_LIMIT,
                            "three [x, y, z] points (mm)")
    bad = triplet.triplet_problem(holders)
    if bad:
        raise UserError(f"{name}: holders_mm: {bad}")
    tool = facing = None
    if doc.get("tool_mm") is not None:
        tool = numbers.array(doc["tool_mm"], f"{name}: tool_mm", (3,), POS_LIMIT)
    if doc.get("smr_facing") is not None:
        facing = numbers.array(doc["smr_facing"], f"{name}: smr_facing", (3,), POS_LIMIT,
                               "a non-zero [x, y, z]")
        if not np.any(facing):
            raise UserError(f"{name}: smr_facing must be a non-zero [x, y, z]")
    return Holders(holders, tool, facing)


def load_plate(path: str | Path, tool_mm: np.ndarray | None = None) -> triplet.PlateGeometry:
    """Nominal plate geometry from a plate file (either form, see the module docstring); tool_mm (the
    --tool-mm option) wins over the file's."""
    path = Path(path)
    doc = load_structured(path, "plate file")
    if isinstance(doc, dict) and "holders_mm" in doc:
        h = _holders(doc, path.name)
        return triplet.PlateGeometry.from_nominal(h.holders_mm, h.tool_mm if tool_mm is None else tool_mm)
    if not isinstance(doc, dict) or "points_mm" not in doc:
        raise UserError(f"{path.name}: a plate file needs holders_mm = [[x, y, z], [..], [..]] (mm)")
    try:
        points = doc["points_mm"]
        pts = [[p[k] for k in ("x_mm", "y_mm", "z_mm")] for p in points] if isinstance(points, list) else None
        tool_doc = doc.get("tool_mm", {"x_mm": 0.0, "y_mm": 0.0, "z_mm": 0.0})
        tool_v = [tool_doc[k] for k in ("x_mm", "y_mm", "z_mm")]
    except (KeyError, TypeError) as exc:
        raise UserError(f"{path.name}: plate geometry: bad or missing field {one_line(exc)}") from None
    P = numbers.array(pts, f"{path.name}: points_mm", (3, 3), POS_LIMIT)
    bad = triplet.triplet_problem(P)
    if bad:
        raise UserError(f"{path.name}: points_mm: {bad}")
    tool = numbers.array(tool_v, f"{path.name}: tool_mm", (3,), POS_LIMIT) if tool_mm is None else tool_mm
    return triplet.PlateGeometry(P, tool)
