"""The residual fields shared by the field correctors (calib.field): fitted once on the training poses
about the global calibration, stored once in the table (correctors.field and the field_* arrays), each
field corrector checking its own params block."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from calib import arm_trend, blas
from calib import field as fld
from calib.correctors.base import Fields
from calib.fileio import JOINT_LIMIT_DEG, POSITION_LIMIT_MM, DocChecker, short
from calib.kinematics import RobotModel
from calib.se3 import Array


def fit_fields(q: Array, R: Array, S: Array, X0: Array, Y0: Array, *, gp: bool = True,
               model: RobotModel | None = None) -> Fields:
    """The IDW and (if gp) GP residual fields of training poses about the global calibration; with the
    robot model the GP's prior mean is the arm trend (calib.arm_trend)."""
    E = fld.residuals(R, S, X0, Y0)
    with blas.single_thread(), ThreadPoolExecutor(max_workers=1) as ex:  # the IDW field beside the GP
        idw = ex.submit(idw_field, q, E)
        gpf = gp_field(q, E, X0, model) if gp else None
        return Fields(idw.result(), gpf)


def idw_field(q: Array, E: Array) -> fld.ResidualField:
    """The IDW field of residuals E (J, 4, 4) at joints q."""
    return fld.fit(q, E, "idw")


def gp_field(q: Array, E: Array, X0: Array, model: RobotModel | None, k: int = 48, fit_max: int = 400
             ) -> fld.ResidualField:
    """The GP field of residuals E (J, 4, 4) about X0 at joints q: k neighbours per prediction, its
    hyper-parameters fitted on fit_max poses, its prior mean the arm trend with the robot model."""
    return fld.fit(q, E, "gp", k=k, fit_max=fit_max, arm=None if model is None else (model, X0))


def check_params(v: DocChecker, correctors: dict[str, object], key: str, n: int) -> None:
    """correctors.field.<key> ("idw" or "gp"), when present: the field's params (calib.field)."""
    fd = correctors.get("field")
    if fd is None:
        return
    prm = v.obj(fd, "correctors.field").get(key)
    if prm is not None:
        _field_params(v, prm, key, n, f"correctors.field.{key}")


def _field_params(v: DocChecker, x: object, method: str, n: int, f: str) -> None:
    p = v.obj(x, f)
    if v.key(p, "method", f) != method:
        raise v.fail(f"{f}.method", f"must be {method!r}")
    v.int(v.key(p, "k", f), f"{f}.k", lo=1)
    v.num(v.key(p, "idw_power", f), f"{f}.idw_power", 100.0, lo=0.0)
    if p.get("prior_dist_deg") is not None:
        v.num(p["prior_dist_deg"], f"{f}.prior_dist_deg", JOINT_LIMIT_DEG * n, lo=0.0)
    v.vec(v.key(p, "base_rotvec_rad", f), 3, f"{f}.base_rotvec_rad", np.pi)
    for g in ("gp_translation", "gp_rotation"):
        gp = p.get(g)
        if gp is None:
            if method == "gp":
                raise v.fail(f"{f}.{g}", "is missing")
            continue
        _gp_params(v, v.obj(gp, f"{f}.{g}"), n, f"{f}.{g}")
    t = p.get("trend")
    if t is not None:
        if method != "gp":
            raise v.fail(f"{f}.trend", "belongs to the gp field only")
        _trend_params(v, v.obj(t, f"{f}.trend"), n, f"{f}.trend")


def _gp_params(v: DocChecker, gp: dict[str, object], n: int, q: str) -> None:
    if v.key(gp, "kernel", q) not in ("matern32", "matern52", "rbf"):
        raise v.fail(f"{q}.kernel", f"is not a known kernel: {short(gp['kernel'])}")
    ell = v.vec(v.key(gp, "length_scales_deg", q), n, f"{q}.length_scales_deg", 1e9)
    if (ell <= 0).any():
        raise v.fail(f"{q}.length_scales_deg", "must be positive")
    for k in ("signal_var", "noise_var"):
        if v.num(v.key(gp, k, q), f"{q}.{k}", 1e12, lo=0.0) <= 0:
            raise v.fail(f"{q}.{k}", "must be positive")
    v.vec(v.key(gp, "mean", q), 3, f"{q}.mean", POSITION_LIMIT_MM)
    if gp.get("short_var") is not None:
        v.num(gp["short_var"], f"{q}.short_var", 1e12, lo=0.0)
    ratio = gp.get("short_ratio")
    if ratio is not None and not 0 < v.num(ratio, f"{q}.short_ratio", 1.0):
        raise v.fail(f"{q}.short_ratio", "must be in (0, 1]")


def _trend_params(v: DocChecker, t: dict[str, object], n: int, q: str) -> None:
    h = v.int(v.key(t, "harmonics", q), f"{q}.harmonics", lo=0)
    if h > 32:
        raise v.fail(f"{q}.harmonics", f"must be <= 32, got {h}")
    want = int(arm_trend.n_params(n, h))
    if v.int(v.key(t, "n_params", q), f"{q}.n_params", lo=1) != want:
        raise v.fail(f"{q}.n_params", f"must be {want} for {n} joints and {h} harmonics")
    v.num(v.key(t, "lambda_rel", q), f"{q}.lambda_rel", 1e6, lo=0.0)
    used = t.get("harmonics_used")
    if used is not None and v.int(used, f"{q}.harmonics_used", lo=0) > h:
        raise v.fail(f"{q}.harmonics_used", f"must be at most harmonics ({h})")
    axes = t.get("gravity_axes_used")
    if axes is not None and v.int(axes, f"{q}.gravity_axes_used", lo=1) not in (1, 3):
        raise v.fail(f"{q}.gravity_axes_used", "must be 1 or 3")
