"""Cross-validation of every registered corrector on training poses: each CV pose predicted without
itself, the error models fitted on what that gives (global first: its rms caps the others'). The
registry's order is the order of the figures; auto's choice is made on them."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Literal

import numpy as np

from calib import blas, calibrate, handeye
from calib import field as fld
from calib.arm_trend import THREADS
from calib.correctors.base import CVData, Fields, Pair
from calib.correctors.coverage import PoseErrors
from calib.correctors.error_model import ErrorModel
from calib.correctors.group_cv import far_cv
from calib.correctors.region import Region, nearest_excluding
from calib.correctors.registry import GLOBAL, REGISTRY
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


def _run(data: CVData, parts: dict[str, object]) -> tuple[dict[str, PoseErrors], dict[str, ErrorModel]]:
    """Global first (its error model caps the others'), then the others side by side: each reads
    global's model only and adds its own (numpy, LAPACK and the k-d trees free the GIL); figures and
    models in registry order."""
    names = available(data.fields)
    first = [n for n in names if n == GLOBAL]
    out = {n: REGISTRY[n].cross_validate(data, parts.get(n)) for n in first}
    rest = [n for n in names if n not in out]
    with ThreadPoolExecutor(max_workers=THREADS) as ex:  # a handful of correctors, not poses
        done = dict(zip(rest, ex.map(lambda n: REGISTRY[n].cross_validate(data, parts.get(n)), rest),
                        strict=True))
    models = {n: data.models[n] for n in names if n in data.models}
    data.models.clear()
    data.models.update(models | data.models)
    return {n: out[n] if n in out else done[n] for n in names}, data.models


def cross_validate_dense(
    q: Array, R: Array, S: Array, g: handeye.HandEye | Pair, fields: Fields, N: int, *,
    solver: calibrate.Solver = "shah",
    seed: int = 0, cv_max: int = CV_MAX, parts: dict[str, object] | None = None,
    E_fit: Array | None = None, region: Region | None = None,
) -> tuple[dict[str, PoseErrors], dict[str, ErrorModel]]:
    """Cross-validated errors of every corrector on training poses (dense data) and their error models.

    CV poses are a random subset; each is predicted without itself: global refitted without the CV
    poses, nearest-local from its N nearest other poses, fields leave-one-out; and the far
    cross-validation (calib.correctors.group_cv) leaves whole groups out. E_fit, region: the residuals
    about g and Region.of(q), if the caller has them."""
    cv = cv_subset(len(q), seed, cv_max)
    E_fit = fld.residuals(R, S, g.X, g.Y) if E_fit is None else E_fit
    return _cross_validate("dense", q, R, S, cv, Pair(g.X, g.Y), fields, E_fit, region, seed, parts,
                           N=N, solver=solver)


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
    return _cross_validate("campaign", q[train], R[train], S[train], cv, Pair(g.X, g.Y), fields, E_fit, None,
                           seed, parts, sol=sol, train=train)


def _cross_validate(kind: Literal["dense", "campaign"], q: Array, R: Array, S: Array, cv: np.ndarray, g: Pair,
                    fields: Fields, E_fit: Array, region: Region | None, seed: int,
                    parts: dict[str, object] | None, *, N: int = 16, solver: calibrate.Solver = "shah",
                    sol: calibrate.CampaignSolution | None = None, train: np.ndarray | None = None
                    ) -> tuple[dict[str, PoseErrors], dict[str, ErrorModel]]:
    """The CV data of training poses q, R, S (CV poses cv, residuals E_fit about g; region: Region.of(q)
    if the caller has it; N, solver, sol, train: CVData's) and every corrector's CV on it, the far CV
    beside the rest (they share nothing; one BLAS thread in every thread, calib.blas)."""
    with blas.single_thread(), ThreadPoolExecutor(max_workers=1) as ex:
        far = ex.submit(far_cv, q, E_fit, fields.gp, seed=seed)
        reg = Region.of(q) if region is None else region
        near = nearest_excluding(q, cv)
        gp_pred = None if fields.gp is None else fld.cv_predict(fields.gp, E_fit, cv)
        data = CVData(kind, q, R, S, cv, g, fields, reg, near, reg.inside(near), E_fit, gp_pred,
                      N=N, solver=solver, sol=sol, train=train, far=far.result())
        return _run(data, parts or {})


def cv_figures(cv: dict[str, PoseErrors]) -> dict[str, CorrectorSummary]:
    """The CV figures a table stores and eval shows (no per-pose arrays)."""
    glob = cv.get(GLOBAL)
    return {n: e.summary(glob, per_pose=False) for n, e in cv.items()}
