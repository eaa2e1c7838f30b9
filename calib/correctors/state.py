"""The correctors' fitted state a table stores: the measured region, the shared residual fields, every
corrector's error model, cross-validated figures and own part, auto's choice; to and from the table's
"correctors" block and arrays (calib.table documents the format and validates it)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TypedDict, cast

import numpy as np

from calib import arm_trend, blas, calibrate
from calib import field as fld
from calib.correctors import registry
from calib.correctors.base import AtJoints, FieldBased, FitData, Pair
from calib.correctors.crossval import (
    cross_validate_campaign,
    cv_figures,
    fit_and_cross_validate_dense,
    fit_parts,
)
from calib.correctors.error_model import ErrorModel, ErrorModelDoc
from calib.correctors.fields import fit_fields
from calib.correctors.region import Region
from calib.dataset import PoseSet
from calib.errors import InputError
from calib.kinematics import RobotModel
from calib.se3 import Array
from calib.summaries import CorrectorSummary
from calib.triplet import PlateGeometry

if TYPE_CHECKING:
    from calib.table import CalibrationTable


class RegionDoc(TypedDict):
    nearest_max_deg: float


class FieldDoc(TypedDict):
    """The residual fields' params (calib.field.ResidualField.params), null where not fitted."""

    idw: dict[str, object] | None
    gp: dict[str, object] | None


class _CorrectorsCore(TypedDict):
    default: str
    auto: str
    region: RegionDoc
    error_models: dict[str, ErrorModelDoc]
    field: FieldDoc | None


class CorrectorsDoc(_CorrectorsCore, total=False):
    """The table's "correctors" block; parts: the own state of correctors that have one (by name)."""

    cross_validation: dict[str, CorrectorSummary]
    parts: dict[str, dict[str, object]]


@dataclass
class Fitted:
    """Everything the correctors need at run time, fitted on training poses (a table stores it)."""

    X0: Array
    Y0: Array
    region: Region
    field_idw: fld.ResidualField | None
    field_gp: fld.ResidualField | None
    error_models: dict[str, ErrorModel] = field(default_factory=dict)
    cv: dict[str, CorrectorSummary] = field(default_factory=dict)  # name → CV figures
    auto: str = registry.DEFAULT
    parts: dict[str, object] = field(default_factory=dict)  # name → a corrector's own state

    def correction(self, name: str, q: Array, model: RobotModel | None = None) -> AtJoints:
        """Corrector `name`'s correction at joints q (M, n): X(q), Y(q), reported predictions, fallback."""
        return registry.get(name).at(self, q, model)

    def predict_field(self, name: str, q: Array, model: RobotModel | None = None
                      ) -> tuple[Array, Array, Array, Array]:
        """A field corrector's X(q) = X_0 E(q) (M, 4, 4), raw predicted p (mm), eta (rad), nearest distance
        (rad), no fallback; model: the robot's, for an error model judged against the GP field."""
        c = registry.get(name)
        if not isinstance(c, FieldBased):
            raise InputError(f"corrector '{name}' is no residual field")
        return c.raw(self, q, model)


def fit_state(poses: PoseSet, model: RobotModel, X0: Array, Y0: Array, *, N: int = 16,
              solver: calibrate.Solver = "shah",
              seed: int = 0, plate: PlateGeometry | None = None, gp: bool = True, R: Array | None = None
              ) -> Fitted:
    """Every corrector's run-time state from measured poses: fields over all poses (a campaign's GP
    hyper-parameters fitted on its fiducials, as its cross-validation), error models and CV figures.
    R: the flange poses model.fk(poses.q_rad), if the caller has them."""
    with blas.single_thread():  # the fit runs its own threads (calib.blas)
        return _fit_state(poses, model, X0, Y0, N, solver, seed, plate, gp,
                          model.fk(poses.q_rad) if R is None else R)


def _fit_state(poses: PoseSet, model: RobotModel, X0: Array, Y0: Array, N: int, solver: calibrate.Solver,
               seed: int, plate: PlateGeometry | None, gp: bool, R: Array) -> Fitted:
    q, S = poses.q_rad, poses.S
    region = Region.of(q)
    if poses.has_targets:
        sol = calibrate.solve_campaign(poses, model, plate, solver=solver)
        tr = np.flatnonzero(sol.fiducials)
        fields = fit_fields(q[tr], R[tr], S[tr], sol.g.X, sol.g.Y, gp=gp, model=model)
        parts = fit_parts(FitData(q[tr], R[tr], S[tr], Pair(sol.g.X, sol.g.Y), fields, model))
        cv, models = cross_validate_campaign(sol, fields, seed=seed, parts=parts)
        # fitted on the fiducials, the fields interpolate every measured pose (targets included)
        E = fld.residuals(R, S, X0, Y0)
        idw, gpf = (None if f is None else fld.with_data(f, q, E) for f in (fields.idw, fields.gp))
    else:
        fields, parts, cv, models = fit_and_cross_validate_dense(
            q, R, S, Pair(X0, Y0), N, gp=gp, model=model, solver=solver, seed=seed, region=region)
        idw, gpf = (None if f is None else fld.without_fit_data(f) for f in (fields.idw, fields.gp))
    from calib.correctors import auto
    return Fitted(np.asarray(X0), np.asarray(Y0), region, idw, gpf, models, cv_figures(cv),
                  auto.choose(cv), parts)


def state_to_json(f: Fitted, default: str) -> tuple[CorrectorsDoc, dict[str, Array]]:
    """The table's "correctors" block and its arrays (for the npz): the measured joints (deg) and
    residuals (mm / deg); with an arm trend also the GP's residuals about it and the trend's
    coefficients and covariance (residual units per parameter, see calib.arm_trend)."""
    fd = f.field_idw or f.field_gp
    doc: CorrectorsDoc = {
        "default": default, "auto": f.auto,
        "region": {"nearest_max_deg": float(np.degrees(f.region.max_rad))},
        "error_models": {n: m.to_dict() for n, m in f.error_models.items()},
        "cross_validation": f.cv,
        "field": None if fd is None else {
            "idw": None if f.field_idw is None else f.field_idw.params(),
            "gp": None if f.field_gp is None else f.field_gp.params()},
    }
    if f.parts:
        doc["parts"] = {n: registry.get(n).part_to_json(p) for n, p in f.parts.items()}
    arrays: dict[str, Array] = {} if fd is None else {
        "field_q_deg": np.degrees(fd.q_rad), "field_t_mm": fd.v[:, :3],
        "field_rotvec_deg": np.degrees(fd.v[:, 3:])}
    if f.field_gp is not None and f.field_gp.trend is not None:
        t = f.field_gp.trend
        vg = f.field_gp.v
        arrays |= {"field_gp_t_mm": vg[:, :3], "field_gp_rotvec_deg": np.degrees(vg[:, 3:]),
                   "field_trend_beta": t.beta, "field_trend_cov": t.cov}
    return doc, arrays


def state_from_json(doc: CorrectorsDoc, arrays: dict[str, Array], X0: Array, Y0: Array,
                    model: RobotModel | None = None) -> Fitted:
    """Inverse of state_to_json (the table loader has validated types and shapes); a field with an arm
    trend needs the robot model."""
    fdoc = doc.get("field")
    idw = gpf = None
    q = np.radians(np.asarray(arrays["field_q_deg"], dtype=float))
    if fdoc is not None:
        v = np.concatenate([arrays["field_t_mm"], np.radians(arrays["field_rotvec_deg"])], axis=1)
        idoc = fdoc.get("idw")
        idw = None if idoc is None else fld.ResidualField.from_params(q, v, idoc)
        gdoc = fdoc.get("gp")
        if gdoc is not None and gdoc.get("trend") is not None:
            if model is None:
                raise InputError("the table's residual field has an arm trend: the robot model is needed")
            tp = cast(dict[str, float], gdoc["trend"])
            trend = arm_trend.ArmTrend(np.asarray(arrays["field_trend_beta"], dtype=float),
                                       np.asarray(arrays["field_trend_cov"], dtype=float),
                                       int(tp["harmonics"]), float(tp["lambda_rel"]), model, np.asarray(X0),
                                       int(tp.get("harmonics_used", tp["harmonics"])),
                                       int(tp.get("gravity_axes_used", len(arm_trend.GRAVITY_AXES))))
            vg = np.concatenate([arrays["field_gp_t_mm"], np.radians(arrays["field_gp_rotvec_deg"])], axis=1)
            gpf = fld.ResidualField.from_params(q, vg, gdoc, trend)
        elif gdoc is not None:
            gpf = fld.ResidualField.from_params(q, v, gdoc)
    region = Region(q, float(np.radians(doc["region"]["nearest_max_deg"])))
    models = {n: ErrorModel.from_dict(m) for n, m in doc["error_models"].items()}
    parts = {n: registry.get(n).part_from_json(p) for n, p in doc.get("parts", {}).items()}
    return Fitted(X0, Y0, region, idw, gpf, models, doc.get("cross_validation", {}), doc["auto"], parts)


def attach(table: CalibrationTable, poses: PoseSet, model: RobotModel, default: str, *, N: int = 16,
           solver: calibrate.Solver = "shah", seed: int = 0) -> CalibrationTable:
    """Fit every corrector's state on the table's poses and store it in the table, `default` being the
    corrector `correct` uses unless told otherwise (the GP only when the default or auto needs it)."""
    from calib.correctors.holdout_eval import needs_gp
    registry.check_name(default)
    f = fit_state(poses, model, table.X0, table.Y0, N=N, solver=solver, seed=seed,
                  plate=poses.meta.get("plate"), gp=needs_gp((default,), poses.has_targets))
    table.correctors, table.arrays = state_to_json(f, default)
    table.__dict__.pop("_fitted", None)
    return table


def build_dense(poses: PoseSet, model: RobotModel, default: str, *, N: int = 16,
                solver: calibrate.Solver = "shah", seed: int = 0, **table_opts: Any) -> CalibrationTable:
    """calibrate.build_dense_table(poses, model, N=N, solver=solver, **table_opts) then attach(..., default,
    N=N, solver=solver, seed=seed): the same table, its local calibrations solved in a thread beside the
    correctors' state (both need only the global calibration; numpy, LAPACK and the k-d trees free the
    GIL, so on 2 cores the table fills the state's serial stretches)."""
    from calib.correctors.holdout_eval import needs_gp
    registry.check_name(default)
    if poses.has_targets:
        raise InputError("a target campaign: calibrate.build_table, then attach")
    calibrate.check_dense_solver(solver)
    R = model.fk(poses.q_rad)
    g = calibrate.global_calibration(R, poses.S)
    # one BLAS thread in both threads, set before they start (calib.blas)
    with blas.single_thread(), ThreadPoolExecutor(max_workers=1) as ex:
        table = ex.submit(calibrate.dense_table_of, poses, model, R, g, N=N, solver=solver, **table_opts)
        f = fit_state(poses, model, g.X, g.Y, N=N, solver=solver, seed=seed,
                      gp=needs_gp((default,), poses.has_targets), R=R)
        tab = table.result()
    tab.correctors, tab.arrays = state_to_json(f, default)
    return tab


def state_of(table: CalibrationTable, model: RobotModel | None = None) -> Fitted | None:
    """The table's fitted corrector state (built once per table object), None for a plain table; model:
    the robot's (the table has checked it), which a field with an arm trend evaluates."""
    if table.correctors is None:
        return None
    cached = table.__dict__.get("_fitted")
    if not isinstance(cached, Fitted):
        cached = state_from_json(table.correctors, table.arrays, table.X0, table.Y0, model)
        table.__dict__["_fitted"] = cached
    return cached
