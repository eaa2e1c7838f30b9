"""Cross-validation of every registered corrector on training poses: each CV pose predicted without
itself, the error models fitted on what that gives (global first: its rms caps the others'). The
registry's order is the order of the figures; auto's choice is made on them. On dense data the fit of
the fields and the cross-validation run as one pipeline (fit_and_cross_validate_dense): the correctors
without a GP field are cross-validated beside the GP's fit, the build's longest stretch."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from calib import blas, calibrate
from calib import field as fld
from calib.arm_trend import THREADS
from calib.correctors.base import CVData, Fields, FitData, Pair
from calib.correctors.coverage import PoseErrors
from calib.correctors.error_model import ErrorModel
from calib.correctors.fields import gp_field, idw_field
from calib.correctors.group_cv import far_cv, far_folds, with_gp
from calib.correctors.region import Region, nearest_excluding
from calib.correctors.registry import GLOBAL, REGISTRY
from calib.kinematics import RobotModel
from calib.se3 import Array
from calib.summaries import CorrectorSummary

CV_MAX = 300  # training poses used for cross-validation


def available(fields: Fields) -> tuple[str, ...]:
    """The correctors whose fields are fitted, in registry order."""
    have = {k for k, f in (("idw", fields.idw), ("gp", fields.gp)) if f is not None}
    return tuple(n for n, c in REGISTRY.items() if c.needs <= have)


def cv_subset(n: int, seed: int, cv_max: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=min(cv_max, n), replace=False))


def fit_parts(data: FitData, names: tuple[str, ...] | None = None) -> dict[str, object]:
    """The own state beyond the shared fields of every corrector (or of those named; most have none)."""
    parts = {n: REGISTRY[n].fit(data) for n in (REGISTRY if names is None else names)}
    return {n: p for n, p in parts.items() if p is not None}


def _run(data: CVData, parts: dict[str, object], names: tuple[str, ...] | None = None
         ) -> tuple[dict[str, PoseErrors], dict[str, ErrorModel]]:
    """Global first (its error model caps the others'), then the others side by side: each reads
    global's model only and adds its own (numpy, LAPACK and the k-d trees free the GIL); names: those
    run (default: every available one; global, if not among them, already run on data); figures and
    models in registry order."""
    names = available(data.fields) if names is None else names
    first = [n for n in names if n == GLOBAL]
    out = {n: REGISTRY[n].cross_validate(data, parts.get(n)) for n in first}
    rest = [n for n in names if n not in out]
    with ThreadPoolExecutor(max_workers=THREADS) as ex:  # a handful of correctors, not poses
        done = dict(zip(rest, ex.map(lambda n: REGISTRY[n].cross_validate(data, parts.get(n)), rest),
                        strict=True))
    _in_registry_order(data.models)
    return {n: out[n] if n in out else done[n] for n in names}, data.models


def _in_registry_order(models: dict[str, ErrorModel]) -> None:
    ordered = {n: models[n] for n in REGISTRY if n in models}
    rest = {n: m for n, m in models.items() if n not in ordered}
    models.clear()
    models.update(ordered | rest)


def fit_and_cross_validate_dense(
    q: Array, R: Array, S: Array, g: Pair, N: int, *, gp: bool = True, model: RobotModel | None = None,
    solver: calibrate.Solver = "shah", seed: int = 0, cv_max: int = CV_MAX, region: Region | None = None,
) -> tuple[Fields, dict[str, object], dict[str, PoseErrors], dict[str, ErrorModel]]:
    """The fields (those of calib.correctors.fields.fit_fields), the parts (fit_parts) and the cross-validated
    errors and error models of every corrector on dense training poses.

    CV poses are a random subset; each is predicted without itself: global refitted without the CV
    poses, nearest-local from its N nearest other poses, fields leave-one-out; and the far
    cross-validation (calib.correctors.group_cv) leaves whole groups out. region: Region.of(q), if the
    caller has it.

    The GP field's fit (its arm trend, then its two hyper-parameter fits) is the longest stretch; the
    correctors that need no GP field (global, nearest-local, field-idw) need nothing of it on dense
    data, so the IDW field, their parts, the far CV's folds and their cross-validations run in a
    thread beside it; then the GP field's leave-one-out and far predictions side by side, and the
    correctors that need it."""
    E_fit = fld.residuals(R, S, g.X, g.Y)
    cv = cv_subset(len(q), seed, cv_max)
    with blas.single_thread(), ThreadPoolExecutor(max_workers=1) as ex:
        early = ex.submit(_without_gp, q, R, S, cv, g, E_fit, region, seed, N, solver, model)
        gpf = gp_field(q, E_fit, g.X, model) if gp else None
        data, errs, parts = early.result()
        if gpf is None:
            return data.fields, parts, errs, data.models
        data.fields = Fields(data.fields.idw, gpf)
        later = tuple(n for n in available(data.fields) if n not in errs)
        parts |= fit_parts(FitData(q, R, S, g, data.fields, model), later)
        far = None if data.far is None else ex.submit(with_gp, data.far, gpf, E_fit)
        data.gp_pred = fld.cv_predict(gpf, E_fit, cv)
        data.far = None if far is None else far.result()
    more, models = _run(data, parts, later)
    errs |= more
    return data.fields, parts, {n: errs[n] for n in REGISTRY if n in errs}, models


def _without_gp(q: Array, R: Array, S: Array, cv: np.ndarray, g: Pair, E_fit: Array, region: Region | None,
                seed: int, N: int, solver: calibrate.Solver, model: RobotModel | None
                ) -> tuple[CVData, dict[str, PoseErrors], dict[str, object]]:
    """fit_and_cross_validate_dense's part without the GP field: the IDW field, the CV data (no GP
    prediction, the far folds without the GP's), the parts and cross-validations of the correctors that
    need no GP."""
    fields = Fields(idw_field(q, E_fit), None)
    reg = Region.of(q) if region is None else region
    near = nearest_excluding(q, cv)
    data = CVData("dense", q, R, S, cv, g, fields, reg, near, reg.inside(near), E_fit, None, N=N,
                  solver=solver, far=far_folds(q, seed=seed))
    names = available(fields)  # the GP not fitted: those that need none
    parts = fit_parts(FitData(q, R, S, g, fields, model), names)
    errs, _ = _run(data, parts, names)
    return data, errs, parts


def cross_validate_campaign(sol: calibrate.CampaignSolution, fields: Fields, *, seed: int = 0,
                            cv_max: int = CV_MAX, parts: dict[str, object] | None = None
                            ) -> tuple[dict[str, PoseErrors], dict[str, ErrorModel]]:
    """Cross-validated errors on a campaign's fiducials: global as fitted (its leave-one-out change is
    negligible), nearest-local refitted without the fiducial (its own target's), fields leave-one-out;
    fields are those fitted on the fiducials."""
    q, S, R, g = sol.poses.q_rad, sol.poses.S, sol.R, sol.g
    train = np.flatnonzero(sol.fiducials)
    cv = cv_subset(len(train), seed, cv_max)
    E_fit = fld.residuals(R[train], S[train], g.X, g.Y)
    q, R, S = q[train], R[train], S[train]
    with blas.single_thread(), ThreadPoolExecutor(max_workers=1) as ex:  # the far CV beside the rest
        far = ex.submit(far_cv, q, E_fit, fields.gp, seed=seed)
        reg = Region.of(q)
        near = nearest_excluding(q, cv)
        gp_pred = None if fields.gp is None else fld.cv_predict(fields.gp, E_fit, cv)
        data = CVData("campaign", q, R, S, cv, Pair(g.X, g.Y), fields, reg, near, reg.inside(near), E_fit,
                      gp_pred, sol=sol, train=train, far=far.result())
        return _run(data, parts or {})


def cv_figures(cv: dict[str, PoseErrors]) -> dict[str, CorrectorSummary]:
    """The CV figures a table stores and eval shows (no per-pose arrays)."""
    glob = cv.get(GLOBAL)
    return {n: e.summary(glob, per_pose=False) for n, e in cv.items()}
