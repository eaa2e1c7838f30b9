"""Correctors: every way this package turns measured poses into a correction, behind one protocol and
one registry (calib.correctors.registry; the names are its keys).

- "global" (global_cal): one (X_0, Y_0).
- "nearest-local" (nearest_local): the paper's method; a degenerate local fit falls back to the global
  one (counted).
- "field-idw" (field_idw), "field" (field_gp): the global calibration times the residual field E(q) of
  calib.field, by inverse-distance weighting or by Gaussian-process regression whose prior mean is the
  arm trend of calib.arm_trend (when the robot model is given). Never degenerate, defined everywhere.
- "auto" (auto): the corrector with the lowest cross-validated median position error on the training
  data.

Shared pieces: base (the Corrector protocol, the data it sees, helpers), error_model (predicted error
and 95 % bound), region (the measured region), fields (the residual fields), crossval, holdout_eval
(evaluation on held-out poses), coverage (per-pose errors, coverage_by_distance), state (what a table
stores). A new corrector: a module with a class implementing base.Corrector, and one line in
registry.BUILTIN (or registry.register at run time).

Importing this package is light (the registry only); the numerics are imported on first use of a name
below, so the command line's help can list the registry's names.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from calib.correctors.registry import ALL, AUTO, DEFAULT, GLOBAL, REGISTRY, check_name, choices, names

if TYPE_CHECKING:
    from calib.correctors.base import AtJoints, Corrector, Fields, component_fallback, local_vs_field
    from calib.correctors.coverage import BAND_EDGES_DEG, REPEAT_DEG, PoseErrors
    from calib.correctors.crossval import CV_MAX
    from calib.correctors.error_model import ErrorModel, fit_error_model
    from calib.correctors.fields import fit_fields
    from calib.correctors.holdout_eval import CorrectorHoldout, campaign, holdout
    from calib.correctors.nearest_local import centre_distance
    from calib.correctors.region import REGION_FACTOR, Region
    from calib.correctors.state import Fitted, attach, state_from_json, state_of, state_to_json

_LAZY = {
    "calib.correctors.base": ("AtJoints", "Corrector", "Fields", "component_fallback", "local_vs_field"),
    "calib.correctors.coverage": ("BAND_EDGES_DEG", "REPEAT_DEG", "PoseErrors"),
    "calib.correctors.crossval": ("CV_MAX",),
    "calib.correctors.error_model": ("ErrorModel", "fit_error_model"),
    "calib.correctors.fields": ("fit_fields",),
    "calib.correctors.holdout_eval": ("CorrectorHoldout", "campaign", "holdout"),
    "calib.correctors.nearest_local": ("centre_distance",),
    "calib.correctors.region": ("REGION_FACTOR", "Region"),
    "calib.correctors.state": ("Fitted", "attach", "state_from_json", "state_of", "state_to_json"),
}
_WHERE = {n: m for m, ns in _LAZY.items() for n in ns}

NAMES = names()  # the built-in correctors (registry.names() also sees registered ones)
CHOICES = choices()


def __getattr__(name: str) -> object:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'calib.correctors' has no attribute '{name}'")
    return getattr(importlib.import_module(mod), name)


__all__ = [
    "ALL", "AUTO", "BAND_EDGES_DEG", "CHOICES", "CV_MAX", "DEFAULT", "GLOBAL", "NAMES", "REGION_FACTOR",
    "REGISTRY", "REPEAT_DEG", "AtJoints", "Corrector", "CorrectorHoldout", "ErrorModel", "Fields", "Fitted",
    "PoseErrors", "Region", "attach", "campaign", "centre_distance", "check_name", "choices",
    "component_fallback", "fit_error_model", "fit_fields", "holdout", "local_vs_field", "names",
    "state_from_json", "state_of", "state_to_json",
]
