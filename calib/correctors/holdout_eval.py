"""Hold-out evaluation of every registered corrector: fitted on the training poses only, judged on ALL
test poses (fallbacks counted), on dense data (a random split) or at a campaign's targets (fitted on the
fiducials, as in the paper)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib import calibrate
from calib.correctors import auto as auto_
from calib.correctors.base import Fields, FitData, HeldOutData, Pair
from calib.correctors.coverage import PoseErrors
from calib.correctors.crossval import (
    CV_MAX,
    cross_validate_campaign,
    cv_figures,
    fit_and_cross_validate_dense,
    fit_parts,
)
from calib.correctors.error_model import ErrorModel
from calib.correctors.fields import fit_fields
from calib.correctors.nearest_local import centre_distance
from calib.correctors.region import Region
from calib.correctors.registry import GLOBAL, REGISTRY, choices
from calib.errors import DataError
from calib.kinematics import RobotModel
from calib.se3 import Array
from calib.summaries import CorrectorSummary


@dataclass
class CorrectorHoldout:
    """Per-corrector errors at the H test poses of a hold-out, plus the CV figures of the training."""

    test_index: np.ndarray
    errors: dict[str, PoseErrors]
    cv: dict[str, CorrectorSummary]
    auto: str

    def to_dict(self, per_pose: bool = True) -> dict[str, CorrectorSummary]:
        glob = self.errors[GLOBAL]
        out = {n: e.summary(glob, per_pose) for n, e in self.errors.items()}
        if auto_.NAME in out:
            out[auto_.NAME]["chosen"] = self.auto
        return out


def needs_gp(names: tuple[str, ...], campaign: bool = False) -> bool:
    """Whether the GP field is fitted for these correctors: for those that need it (auto: for every
    one) and, on a campaign, for any but the global calibration (nearest-local's and field-idw's
    predicted errors at targets are their disagreement with it). So a corrector's figures do not depend
    on which others are evaluated beside it; on dense data they never use the GP."""
    if campaign:
        return any(n != GLOBAL for n in names)
    return auto_.NAME in names or any("gp" in REGISTRY[n].needs for n in names if n in REGISTRY)


def holdout(
    q: Array, R: Array, S: Array, test: np.ndarray, *, N: int = 16, solver: calibrate.Solver = "shah",
    names: tuple[str, ...] | None = None, seed: int = 0, cv_max: int = CV_MAX,
    model: RobotModel | None = None,
) -> CorrectorHoldout:
    """Every corrector fitted on the non-test poses and judged on ALL test poses (fallbacks counted);
    model: the robot's, for the field's arm trend. names: those reported (None: all and auto)."""
    names = choices() if names is None else names
    train = np.setdiff1d(np.arange(len(q)), test)
    g = calibrate.global_calibration(R[train], S[train], solver=solver)
    fields, parts, cv, models = fit_and_cross_validate_dense(
        q[train], R[train], S[train], Pair(g.X, g.Y), N, gp=needs_gp(names), model=model, solver=solver,
        seed=seed, cv_max=cv_max)
    he, nb = calibrate.dense_local(R, S, q, test, N, candidates=train, solver=solver)
    data = _test_data(q[test], R[test], S[test], Pair(g.X, g.Y), he.X, he.Y,
                      np.asarray(he.degenerate, dtype=bool), centre_distance(q[test], q[nb]), fields, models,
                      Region.of(q[train]), parts, model)
    return _judged(test, data, cv, names)


def campaign(sol: calibrate.CampaignSolution, *, names: tuple[str, ...] | None = None, seed: int = 0,
             cv_max: int = CV_MAX, model: RobotModel | None = None) -> CorrectorHoldout:
    """Every corrector at the target poses of a campaign, fitted on the fiducials only (the targets are
    the test poses, as in the paper); nearest-local is each target's own local calibration."""
    names = choices() if names is None else names
    poses, R, g, loc = sol.poses, sol.R, sol.g, sol.local
    if np.any(loc.target_index < 0):
        raise DataError(f"targets {loc.target_ids[loc.target_index < 0].tolist()} have no target pose")
    q, S = poses.q_rad, poses.S
    test = loc.target_index
    train = np.flatnonzero(sol.fiducials)
    fields = fit_fields(q[train], R[train], S[train], g.X, g.Y, gp=needs_gp(names, campaign=True),
                        model=model)
    parts = fit_parts(FitData(q[train], R[train], S[train], Pair(g.X, g.Y), fields, model))
    cv, models = cross_validate_campaign(sol, fields, seed=seed, cv_max=cv_max, parts=parts)
    dth = centre_distance(q[test], q[loc.members], loc.weights)
    data = _test_data(q[test], R[test], S[test], Pair(g.X, g.Y), loc.he.X, loc.he.Y,
                      np.asarray(loc.he.degenerate, dtype=bool), dth, fields, models, Region.of(q[train]),
                      parts, model)
    return _judged(test, data, cv, names)


def _test_data(q_t: Array, Rt: Array, St: Array, g: Pair, Xl: Array, Yl: Array, deg: np.ndarray, dth: Array,
               fields: Fields, models: dict[str, ErrorModel], reg: Region, parts: dict[str, object],
               model: RobotModel | None) -> HeldOutData:
    near = reg.nearest(q_t)
    preds = {k: f.predict(q_t) for k, f in (("idw", fields.idw), ("gp", fields.gp)) if f is not None}
    return HeldOutData(q_t, Rt, St, g, Xl, Yl, deg, dth, fields, preds, models, near, reg.inside(near), parts,
                    model)


def _judged(test: np.ndarray, data: HeldOutData, cv: dict[str, PoseErrors], names: tuple[str, ...]
            ) -> CorrectorHoldout:
    """Every cross-validated corrector's errors and predictions at the test poses; those named kept
    (global always, the reference), auto as its choice."""
    err = {n: REGISTRY[n].judge(data) for n in cv}
    for e in err.values():
        e.nearest_rad = data.near
    chosen = auto_.choose(cv)
    err[auto_.NAME] = err[chosen]
    kept = {n: err[n] for n in choices() if n in names or n == GLOBAL}
    return CorrectorHoldout(test, kept, cv_figures(cv), chosen)
