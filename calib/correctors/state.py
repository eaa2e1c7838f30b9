"""Correctors: every way this package turns measured poses into a correction, behind one API.

A corrector fitted on measured poses gives, at joints q, the calibration pair (X(q), Y(q)) for which
Y(q) S = R(q) X(q) (so a commanded sensor pose T_S maps to the flange pose Y(q) T_S X(q)^-1), a
predicted position and orientation error, whether q lies in the measured region, and whether it fell
back to the global calibration:

- "global": one (X_0, Y_0).
- "nearest-local": the paper's method; a degenerate local fit falls back to the global one (counted).
- "field-idw", "field": the global calibration times the residual field E(q) of calib.field, by
  inverse-distance weighting or by Gaussian-process regression whose prior mean is the arm trend of
  calib.arm_trend (when the robot model is given). Never degenerate, defined everywhere.
- "auto": the corrector with the lowest cross-validated median position error on the training data.

Predicted errors: the GP's predictive standard deviation ("field"); for nearest-local and field-idw,
when the GP field is fitted, their disagreement with it plus its variance (local_vs_field: a
campaign's targets lie outside their fiducials, where leaving a fiducial out never looks); else a
cross-validated model of the rms error against an Eq.-10 joint distance d (the distance to the nearest
measured pose; for nearest-local the distance to the local calibration's joint centre), e^2 = a + b d
fitted by non-negative least squares. These raw predictions are scaled by two factors of the same
cross-validation: c50, the median of achieved/raw, gives the predicted error, c95, the 95th percentile,
the 95 % bound. A query is outside the measured region when its nearest measured pose is farther than
calib.field.region_radius (REGION_FACTOR times the 99th percentile of the measured poses' distances to
their (n+1)-th nearest neighbour). Everything is fitted on training poses only; evaluation code hands
test poses to `predict` only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import nnls
from scipy.spatial import cKDTree

from calib import arm_trend, calibrate, handeye, metrics, se3
from calib import field as fld
from calib.dataset import PoseSet
from calib.kinematics import RobotModel
from calib.se3 import Array
from calib.table import CORRECTOR_CHOICES, CORRECTOR_NAMES, CalibrationTable

NAMES = CORRECTOR_NAMES  # ("global", "nearest-local", "field-idw", "field"), the table's names
CHOICES = CORRECTOR_CHOICES  # NAMES + "auto"
CV_MAX = 300  # training poses used for cross-validation
REGION_FACTOR = 1.5
# bands of Eq.-10 distance to the nearest training pose (deg) for coverage_by_distance: a repeat of a
# measured pose, then < 20, 20-40 and > 40 deg from every measured pose
REPEAT_DEG = 0.03
BAND_EDGES_DEG = (0.0, REPEAT_DEG, 20.0, 40.0, None)


def check_name(name: str, allow_all: bool = False) -> None:
    ok = (*CHOICES, "all") if allow_all else CHOICES
    if name not in ok:
        raise ValueError(f"unknown corrector '{name}' (choose from {', '.join(ok)})")


@dataclass
class ErrorModel:
    """Predicted rms errors e_p^2 = a_p + b_p d (mm^2), e_eta^2 = a_eta + b_eta d (rad^2) and the 95 %
    bound factors; from_variance: the predictions come from the corrector's own variance (GP);
    from_field: nearest-local's or field-idw's come from their disagreement with the GP field
    (local_vs_field); c50 and c95 turn raw predictions into the reported ones (output)."""

    a_p: float = 0.0
    b_p: float = 0.0
    a_eta: float = 0.0
    b_eta: float = 0.0
    c95_p: float = 2.8
    c95_eta: float = 2.8
    from_variance: bool = False
    # beyond d_max (outside the measured region) or above the caps the prediction is the caps: the
    # global calibration's cross-validated rms, what a correction fading to it cannot exceed much
    cap_p: float = np.inf
    cap_eta: float = np.inf
    d_max: float = np.inf
    from_field: bool = False
    # the median of achieved / predicted in the same cross-validation: what turns a prediction into the
    # typical error reported (a GP's standard deviation, with the noise in it, is not a median error)
    c50_p: float = 1.0
    c50_eta: float = 1.0

    def predict(self, d: ArrayLike) -> tuple[Array, Array]:
        d = np.asarray(d, dtype=float)
        p, e = np.sqrt(self.a_p + self.b_p * d), np.sqrt(self.a_eta + self.b_eta * d)
        if not np.isfinite(self.cap_p):  # the global model itself
            return p, e
        far = d > self.d_max
        return np.where(far, self.cap_p, np.minimum(p, self.cap_p)), np.where(far, self.cap_eta,
                                                                            np.minimum(e, self.cap_eta))

    def output(self, raw_p: Array, raw_eta: Array) -> tuple[Array, Array, Array, Array]:
        """(predicted p, predicted eta, 95 % bound on p, on eta) from raw predictions: the cross-validated
        median and 95th-percentile factors, so the bound is never below the prediction."""
        return self.c50_p * raw_p, self.c50_eta * raw_eta, self.c95_p * raw_p, self.c95_eta * raw_eta

    def to_dict(self) -> dict:
        inf = lambda x: None if not np.isfinite(x) else float(x)  # noqa: E731
        return {"a_p_mm2": self.a_p, "b_p_mm2_per_rad": self.b_p, "a_eta_rad2": self.a_eta,
                "b_eta_rad2_per_rad": self.b_eta, "c95_p": self.c95_p, "c95_eta": self.c95_eta,
                "from_variance": self.from_variance, "from_field": self.from_field,
                "cap_p_mm": inf(self.cap_p), "cap_eta_rad": inf(self.cap_eta), "d_max_rad": inf(self.d_max),
                "c50_p": self.c50_p, "c50_eta": self.c50_eta}

    @classmethod
    def from_dict(cls, d: dict) -> ErrorModel:
        opt = lambda k: np.inf if d.get(k) is None else float(d[k])  # noqa: E731
        return cls(float(d["a_p_mm2"]), float(d["b_p_mm2_per_rad"]), float(d["a_eta_rad2"]),
                   float(d["b_eta_rad2_per_rad"]), float(d["c95_p"]), float(d["c95_eta"]),
                   bool(d["from_variance"]), opt("cap_p_mm"), opt("cap_eta_rad"), opt("d_max_rad"),
                   bool(d.get("from_field", False)), float(d.get("c50_p", 1.0)), float(d.get("c50_eta", 1.0)))


def _fit_sq(d: Array, e: Array) -> tuple[float, float]:
    """e^2 ≈ a + b d, a, b >= 0 (non-negative least squares)."""
    A = np.stack([np.ones_like(d), d], axis=1)
    (a, b), _ = nnls(A, e**2)
    if a <= 0 and b <= 0:
        a = float(np.mean(e**2)) or 1e-12
    return float(a), float(b)


def _global_model(d: Array, p: Array, eta: Array, reg: Region) -> ErrorModel:
    """The global calibration's error model: its errors hardly depend on the distance to the data, so a
    constant rms (a = mean square, b = 0), with the region's d_max for the models it caps."""
    m = ErrorModel(float(np.mean(p**2)), 0.0, float(np.mean(eta**2)), 0.0, d_max=reg.max_rad)
    return _calibrated(m, p, eta, *m.predict(d))


def _factors(e: Array, pred: Array) -> tuple[float, float]:
    """Median and 95th percentile of achieved / predicted (1 and 2.8 without data)."""
    r = e / np.maximum(pred, 1e-300)
    return (float(np.median(r)), float(np.quantile(r, 0.95))) if len(r) else (1.0, 2.8)


def _calibrated(m: ErrorModel, p: Array, eta: Array, pred_p: Array, pred_eta: Array) -> ErrorModel:
    """m with its median and 95 % factors from cross-validated errors and their raw predictions."""
    m.c50_p, m.c95_p = _factors(p, pred_p)
    m.c50_eta, m.c95_eta = _factors(eta, pred_eta)
    return m


def fit_error_model(d: Array, p: Array, eta: Array, pred_p: Array | None = None,
                    pred_eta: Array | None = None, cap: ErrorModel | None = None) -> ErrorModel:
    """The error model from cross-validated errors (p mm, eta rad) at distances d; with pred_* (a GP's own
    predictions) only the bound factors are fitted. cap: the global calibration's model, whose rms caps
    this one's predictions (and replaces them beyond its d_max)."""
    if pred_p is not None and pred_eta is not None:
        return _calibrated(ErrorModel(from_variance=True), p, eta, pred_p, pred_eta)
    a_p, b_p = _fit_sq(d, p)
    a_e, b_e = _fit_sq(d, eta)
    m = ErrorModel(a_p, b_p, a_e, b_e)
    if cap is not None:
        m.cap_p, m.cap_eta, m.d_max = np.sqrt(cap.a_p), np.sqrt(cap.a_eta), cap.d_max
    return _calibrated(m, p, eta, *m.predict(d))


@dataclass
class PoseErrors:
    """Per-pose achieved and predicted errors of one corrector at test (or CV) poses."""

    eta_rad: Array
    p_mm: Array
    eta_pred_rad: Array
    p_pred_mm: Array
    bound95_p_mm: Array
    bound95_eta_rad: Array
    fallback: np.ndarray
    in_region: np.ndarray
    nearest_rad: Array | None = None  # Eq.-10 distance of each pose to the nearest training pose

    def coverage_by_distance(self) -> list[dict]:
        """The 95 % bounds' coverage (p, eta) and median p per band of distance to the nearest training
        pose (BAND_EDGES_DEG): a bound must hold far from the data too, not only on average."""
        d = np.degrees(np.asarray(self.nearest_rad, dtype=float))
        out = []
        for lo, hi in zip(BAND_EDGES_DEG[:-1], BAND_EDGES_DEG[1:], strict=True):
            sel = (d >= lo) & (d < (np.inf if hi is None else hi))
            n = int(sel.sum())
            out.append({
                "from_deg": lo, "to_deg": hi, "n": n,
                "bound95_coverage": float(np.mean(self.p_mm[sel] <= self.bound95_p_mm[sel])) if n else None,
                "eta_bound95_coverage": float(np.mean(self.eta_rad[sel] <= self.bound95_eta_rad[sel]))
                if n else None,
                "p_median_mm": float(np.median(self.p_mm[sel])) if n else None})
        return out

    def summary(self, glob: PoseErrors | None, per_pose: bool = True) -> dict:
        """Figures over ALL poses (fallbacks included and counted)."""
        n = len(self.p_mm)
        worse = np.zeros(n, dtype=bool) if glob is None else (
            (self.eta_rad > glob.eta_rad) | (self.p_mm > glob.p_mm))
        out = {
            "n": n, "n_fallback": int(self.fallback.sum()),
            "eta_median_deg": float(np.degrees(np.median(self.eta_rad))) if n else None,
            "p_median_mm": float(np.median(self.p_mm)) if n else None,
            "p_p90_mm": float(np.quantile(self.p_mm, 0.9)) if n else None,
            "n_worse_than_global": int(worse.sum()),
            "bound95_coverage": float(np.mean(self.p_mm <= self.bound95_p_mm)) if n else None,
            "eta_bound95_coverage": float(np.mean(self.eta_rad <= self.bound95_eta_rad)) if n else None,
            "p_pred_median_mm": float(np.median(self.p_pred_mm)) if n else None,
            "n_outside_region": int((~self.in_region).sum()),
        }
        if self.nearest_rad is not None:
            far = np.degrees(self.nearest_rad) >= REPEAT_DEG  # no repeat of a training pose
            out |= {"n_no_repeat": int(far.sum()),
                    "p_median_no_repeat_mm": float(np.median(self.p_mm[far])) if far.any() else None,
                    "eta_median_no_repeat_deg": float(np.degrees(np.median(self.eta_rad[far])))
                    if far.any() else None,
                    "coverage_by_distance": self.coverage_by_distance()}
        if per_pose:
            out["per_pose"] = {
                "p_mm": self.p_mm.tolist(), "eta_deg": np.degrees(self.eta_rad).tolist(),
                "p_pred_mm": self.p_pred_mm.tolist(), "eta_pred_deg": np.degrees(self.eta_pred_rad).tolist(),
                "bound95_p_mm": self.bound95_p_mm.tolist(), "fallback": self.fallback.tolist(),
                "in_region": self.in_region.tolist()}
        return out


def _errors(R: Array, S: Array, X: Array, Y: Array) -> tuple[Array, Array]:
    X, Y = np.asarray(X, dtype=float), np.asarray(Y, dtype=float)
    if X.ndim == 2:
        X = np.broadcast_to(X, (len(R), 4, 4))
    if Y.ndim == 2:
        Y = np.broadcast_to(Y, (len(R), 4, 4))
    return metrics.target_errors(R, S, X, Y)


def _pose_errors(eta: Array, p: Array, pred_p: Array, pred_eta: Array, em: ErrorModel, fallback: Array,
                 in_region: Array) -> PoseErrors:
    pp, pe, bp, be = em.output(pred_p, pred_eta)
    return PoseErrors(eta, p, pe, pp, bp, be, np.asarray(fallback, dtype=bool),
                      np.asarray(in_region, dtype=bool))


def local_vs_field(R: Array, Xl: Array, Yl: Array, X0: Array, Y0: Array, gp: fld.FieldPrediction
                   ) -> tuple[Array, Array]:
    """Raw predicted errors (p mm, eta rad) of calibrations Xl, Yl ((M, 4, 4) or one) at flange poses R
    (M, 4, 4): how far they put the plate from where the GP field's prediction gp at the same joints says
    it is (X_0 E(q), Y_0), plus the field's own variance. A local calibration is one constant correction,
    and its fiducials say nothing of how the truth varies beyond them (the paper's pattern leaves the
    target outside its fiducials); the field, fitted on the same poses, does."""
    Sf = se3.inv(Y0) @ R @ (X0 @ gp.E)
    e, p = _errors(R, Sf, Xl, Yl)
    return np.sqrt(p**2 + gp.pos_var_mm2), np.sqrt(e**2 + gp.rot_var_rad2)


def _local_from_field(el: Array, pl: Array, pred: tuple[Array, Array], deg: np.ndarray, glob: ErrorModel,
                      near: Array) -> tuple[ErrorModel, Array, Array]:
    """nearest-local's error model from the field (bound factors over its non-degenerate CV poses) and its
    CV predictions, a fallback predicted as the global calibration."""
    pp, pe = pred
    ok = ~deg
    em = _calibrated(ErrorModel(from_field=True), pl[ok], el[ok], pp[ok], pe[ok])
    gp_, ge = glob.predict(near)
    return em, np.where(deg, gp_, pp), np.where(deg, ge, pe)


# ---- the measured region ------------------------------------------------------------------------
@dataclass
class Region:
    """Measured joints and the nearest-pose distance (Eq. 10, rad) beyond which a query is outside."""

    q_rad: Array
    max_rad: float

    @classmethod
    def of(cls, q: Array, factor: float = REGION_FACTOR) -> Region:
        q = np.asarray(q, dtype=float)
        return cls(q, fld.region_radius(q, factor))

    def nearest(self, q: Array) -> Array:
        d, _ = self._tree.query(np.asarray(q, dtype=float).reshape(-1, self.q_rad.shape[1]), k=1, p=1)
        return np.asarray(d, dtype=float)

    def inside(self, d: Array) -> np.ndarray:
        return np.asarray(d) <= self.max_rad

    def __post_init__(self) -> None:
        self._tree = cKDTree(self.q_rad)


# ---- the fitted state -----------------------------------------------------------------------------
@dataclass
class Fitted:
    """Everything the correctors need at run time, fitted on training poses (a table stores it)."""

    X0: Array
    Y0: Array
    region: Region
    field_idw: fld.ResidualField | None
    field_gp: fld.ResidualField | None
    error_models: dict[str, ErrorModel] = field(default_factory=dict)
    cv: dict[str, dict] = field(default_factory=dict)  # name → CV figures
    auto: str = "nearest-local"

    def predict_field(self, name: str, q: Array, model: RobotModel | None = None
                      ) -> tuple[Array, Array, Array, Array]:
        """X(q) = X_0 E(q) (M, 4, 4), raw predicted p (mm), eta (rad), nearest distance (rad); model: the
        robot's, for a field-idw error model judged against the GP field (from_field). No fallback."""
        f = self.field_gp if name == "field" else self.field_idw
        pr = f.predict(q)
        em = self.error_models.get(name, ErrorModel())
        Xq = self.X0 @ pr.E
        if name == "field":
            pp, pe = np.sqrt(pr.pos_var_mm2), np.sqrt(pr.rot_var_rad2)
        elif em.from_field and self.field_gp is not None and model is not None:
            pp, pe = local_vs_field(model.fk(q), Xq, self.Y0, self.X0, self.Y0, self.field_gp.predict(q))
        else:
            pp, pe = em.predict(pr.nearest_rad)
        return Xq, pp, pe, pr.nearest_rad

    def field_correction(self, name: str, q: Array, model: RobotModel | None = None
                         ) -> tuple[Array, tuple[Array, Array, Array, Array], np.ndarray]:
        """X(q) (M, 4, 4) with the field's per-component fallback (component_fallback), the reported
        (predicted p, predicted eta, bound p, bound eta) and the fallback flags."""
        Xq, pp, pe, near = self.predict_field(name, q, model)
        out = self.error_models.get(name, ErrorModel()).output(pp, pe)
        if name != "field":
            return Xq, out, np.zeros(len(Xq), dtype=bool)
        glob = self.error_models["global"]
        E, out, fb = component_fallback(se3.inv(self.X0) @ Xq, out, glob.output(*glob.predict(near)))
        return self.X0 @ E, out, fb


def component_fallback(E: Array, out: tuple[Array, Array, Array, Array],
                       out_global: tuple[Array, Array, Array, Array]
                       ) -> tuple[Array, tuple[Array, Array, Array, Array], np.ndarray]:
    """The field's residual E (M, 4, 4) with each component that it predicts worse than the global
    calibration does dropped: its rotation where its predicted eta exceeds the global one's, its
    translation where its predicted p does (the plate's origin does not move with E's rotation, so the
    two are independent). Far from the data the field's rotation is an extrapolation of the trend that
    is worse than none at a third of such poses; its own variance says where. out, out_global: (predicted
    p, predicted eta, bound p, bound eta); returns E, the reported figures and whether any component
    fell back (n_fallback)."""
    fb_p, fb_e = out[0] > out_global[0], out[1] > out_global[1]
    E = np.array(E, dtype=float)
    E[fb_e, :3, :3] = np.eye(3)
    E[fb_p, :3, 3] = 0.0
    pick = lambda i, fb: np.where(fb, out_global[i], out[i])  # noqa: E731
    return E, (pick(0, fb_p), pick(1, fb_e), pick(2, fb_p), pick(3, fb_e)), fb_p | fb_e


def fit_fields(q: Array, R: Array, S: Array, X0: Array, Y0: Array, *, gp: bool = True, k: int = 48,
               fit_max: int = 400, model: RobotModel | None = None
               ) -> tuple[fld.ResidualField, fld.ResidualField | None]:
    """The IDW and (if gp) GP residual fields of training poses about the global calibration; with the
    robot model the GP's prior mean is the arm trend (calib.arm_trend)."""
    E = fld.residuals(R, S, X0, Y0)
    idw = fld.fit(q, E, "idw")
    arm = None if model is None else (model, X0)
    return idw, (fld.fit(q, E, "gp", k=k, fit_max=fit_max, arm=arm) if gp else None)


def _cv_subset(n: int, seed: int, cv_max: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=min(cv_max, n), replace=False))


def cross_validate_dense(
    q: Array, R: Array, S: Array, g: handeye.HandEye, fields: tuple, N: int, *, solver: str = "shah",
    seed: int = 0, cv_max: int = CV_MAX,
) -> tuple[dict[str, PoseErrors], dict[str, ErrorModel]]:
    """Cross-validated errors of every corrector on training poses (dense data) and their error models.

    CV poses are a random subset; each is predicted without itself: global refitted without the CV
    poses, nearest-local from its N nearest other poses, fields leave-one-out."""
    J = len(q)
    cv = _cv_subset(J, seed, cv_max)
    rest = np.setdiff1d(np.arange(J), cv)
    reg = Region.of(q)
    near = _nearest_excluding(q, cv)
    out: dict[str, PoseErrors] = {}
    models: dict[str, ErrorModel] = {}
    g_cv = calibrate.global_calibration(R[rest], S[rest], solver=solver) if len(rest) >= 3 else g
    eg, pg = _errors(R[cv], S[cv], g_cv.X, g_cv.Y)
    models["global"] = em = _global_model(near, pg, eg, reg)
    out["global"] = _pose_errors(eg, pg, *em.predict(near), em, np.zeros(len(cv)), reg.inside(near))
    he, nb = calibrate.dense_local(R, S, q, cv, N, exclude_self=True, solver=solver)
    deg = np.asarray(he.degenerate, dtype=bool)
    Xl = np.where(deg[:, None, None], g.X, he.X)
    Yl = np.where(deg[:, None, None], g.Y, he.Y)
    el, pl = _errors(R[cv], S[cv], Xl, Yl)
    dth = centre_distance(q[cv], q[nb])
    ok = ~deg
    em = fit_error_model(dth[ok], pl[ok], el[ok], cap=models["global"]) if ok.sum() >= 3 else models["global"]
    pp, pe = em.predict(dth)
    gp_, ge = models["global"].predict(near)
    pp, pe = np.where(deg, gp_, pp), np.where(deg, ge, pe)  # a fallback is predicted as global
    fcv, pr = _cv_fields(cv, R[cv], S[cv], fld.residuals(R, S, g.X, g.Y), g, fields, models, near,
                         reg.inside(near))
    if pr is not None:
        pred = local_vs_field(R[cv], Xl, Yl, g.X, g.Y, pr)
        em, pp, pe = _local_from_field(el, pl, pred, deg, models["global"], near)
    models["nearest-local"] = em
    out["nearest-local"] = _pose_errors(el, pl, pp, pe, em, deg, reg.inside(near))
    out.update(fcv)
    return out, models


def _cv_fields(cv: np.ndarray, R: Array, S: Array, E_fit: Array, g: handeye.HandEye, fields: tuple,
               models: dict[str, ErrorModel], near: Array, inside: np.ndarray
               ) -> tuple[dict[str, PoseErrors], fld.FieldPrediction | None]:
    """The fields' cross-validated errors at CV poses (cv: indices into the poses the fields were fitted
    on, whose residuals are E_fit; R, S: the CV poses') and their error models (added to `models`): the
    GP's own variance for "field"; for "field-idw" its disagreement with the GP field when there is one
    (local_vs_field), else a fitted error-vs-distance model; and the GP field's CV prediction (None
    without it)."""
    out: dict[str, PoseErrors] = {}
    idw, gpf = fields
    gp_pred = None if gpf is None else fld.cv_predict(gpf, E_fit, cv)
    for name, f in (("field-idw", idw), ("field", gpf)):
        if f is None:
            continue
        pr = gp_pred if name == "field" else fld.cv_predict(f, E_fit, cv)
        ef, pf = _errors(R, S, g.X @ pr.E, g.Y)
        if name == "field":
            pp, pe = np.sqrt(pr.pos_var_mm2), np.sqrt(pr.rot_var_rad2)
            models[name] = em = fit_error_model(near, pf, ef, pp, pe)
            # the factors are fitted on the field's own errors; the figures are those of what it returns
            glob = models["global"]
            E, o, fb = component_fallback(pr.E, em.output(pp, pe), glob.output(*glob.predict(near)))
            ef, pf = _errors(R, S, g.X @ E, g.Y)
            out[name] = PoseErrors(ef, pf, o[1], o[0], o[2], o[3], fb, np.asarray(inside, dtype=bool))
            continue
        elif gp_pred is not None:
            pp, pe = local_vs_field(R, g.X @ pr.E, g.Y, g.X, g.Y, gp_pred)
            em = _calibrated(ErrorModel(from_field=True), pf, ef, pp, pe)
        else:
            em = fit_error_model(near, pf, ef, cap=models["global"])
            pp, pe = em.predict(near)
        models[name] = em
        out[name] = _pose_errors(ef, pf, pp, pe, em, np.zeros(len(cv)), inside)
    return out, gp_pred


def _nearest_excluding(q: Array, idx: Array) -> Array:
    d, i = cKDTree(q).query(q[idx], k=2, p=1)
    return np.where(i[:, 0] == idx, d[:, 1], d[:, 0])


def choose_auto(cv: dict[str, PoseErrors]) -> str:
    """The corrector with the lowest CV median position error (ties: lower median eta)."""
    return min(cv, key=lambda n: (float(np.median(cv[n].p_mm)), float(np.median(cv[n].eta_rad))))


def cv_figures(cv: dict[str, PoseErrors]) -> dict[str, dict]:
    """The CV figures a table stores and eval shows (no per-pose arrays)."""
    glob = cv.get("global")
    return {n: e.summary(glob, per_pose=False) for n, e in cv.items()}


# ---- hold-out on dense data -------------------------------------------------------------------------
@dataclass
class CorrectorHoldout:
    """Per-corrector errors at the H test poses of a hold-out, plus the CV figures of the training."""

    test_index: np.ndarray
    errors: dict[str, PoseErrors]
    cv: dict[str, dict]
    auto: str

    def to_dict(self, per_pose: bool = True) -> dict:
        glob = self.errors["global"]
        out = {n: e.summary(glob, per_pose) for n, e in self.errors.items()}
        if "auto" in out:
            out["auto"]["chosen"] = self.auto
        return out


def holdout(
    q: Array, R: Array, S: Array, test: np.ndarray, *, N: int = 16, solver: str = "shah",
    names: tuple[str, ...] = CHOICES, seed: int = 0, cv_max: int = CV_MAX, model: RobotModel | None = None,
) -> CorrectorHoldout:
    """Every corrector fitted on the non-test poses and judged on ALL test poses (fallbacks counted);
    model: the robot's, for the field's arm trend."""
    J = len(q)
    train = np.setdiff1d(np.arange(J), test)
    g = calibrate.global_calibration(R[train], S[train], solver=solver)
    need_gp = "field" in names or "auto" in names
    fields = fit_fields(q[train], R[train], S[train], g.X, g.Y, gp=need_gp, model=model)
    cv, models = cross_validate_dense(q[train], R[train], S[train], g, fields, N, solver=solver, seed=seed,
                                      cv_max=cv_max)
    auto = choose_auto(cv)
    he, nb = calibrate.dense_local(R, S, q, test, N, candidates=train, solver=solver)
    return _judged(test, q[test], R[test], S[test], g, he.X, he.Y, np.asarray(he.degenerate, dtype=bool),
                   centre_distance(q[test], q[nb]), fields, models, Region.of(q[train]), cv, auto, names)


# ---- a target campaign ------------------------------------------------------------------------------
def campaign(sol: calibrate.CampaignSolution, *, names: tuple[str, ...] = CHOICES, seed: int = 0,
             cv_max: int = CV_MAX, model: RobotModel | None = None) -> CorrectorHoldout:
    """Every corrector at the target poses of a campaign, fitted on the fiducials only (the targets are
    the test poses, as in the paper); nearest-local is each target's own local calibration."""
    poses, R, g, loc = sol.poses, sol.R, sol.g, sol.local
    if np.any(loc.target_index < 0):
        raise ValueError(f"targets {loc.target_ids[loc.target_index < 0].tolist()} have no target pose")
    q, S = poses.q_rad, poses.S
    test = loc.target_index
    train = np.flatnonzero(sol.fiducials)
    need_gp = "field" in names or "auto" in names
    fields = fit_fields(q[train], R[train], S[train], g.X, g.Y, gp=need_gp, model=model)
    cv, models = cross_validate_campaign(sol, fields, seed=seed, cv_max=cv_max)
    dth = centre_distance(q[test], q[loc.members], loc.weights)
    return _judged(test, q[test], R[test], S[test], g, loc.he.X, loc.he.Y,
                   np.asarray(loc.he.degenerate, dtype=bool), dth, fields, models, Region.of(q[train]), cv,
                   choose_auto(cv), names)


def _judged(test: np.ndarray, q_t: Array, Rt: Array, St: Array, g: handeye.HandEye, Xl: Array, Yl: Array,
            deg: np.ndarray, dth: Array, fields: tuple, models: dict[str, ErrorModel], reg: Region,
            cv: dict[str, PoseErrors], auto: str, names: tuple[str, ...]) -> CorrectorHoldout:
    """Every corrector's errors and predictions at test poses (joints q_t, flange Rt, sensor St): global,
    the local calibrations Xl, Yl (degenerate ones fall back to global, counted), the fields."""
    near = reg.nearest(q_t)
    inside = reg.inside(near)
    none = np.zeros(len(test))
    err: dict[str, PoseErrors] = {}
    eg, pg = _errors(Rt, St, g.X, g.Y)
    gpp, gpe = models["global"].predict(near)
    err["global"] = _pose_errors(eg, pg, gpp, gpe, models["global"], none, inside)
    Xl, Yl = np.where(deg[:, None, None], g.X, Xl), np.where(deg[:, None, None], g.Y, Yl)
    el, pl = _errors(Rt, St, Xl, Yl)
    preds = {name: f.predict(q_t) for name, f in zip(("field-idw", "field"), fields, strict=True)
             if f is not None}
    if models["nearest-local"].from_field:
        pp, pe = local_vs_field(Rt, Xl, Yl, g.X, g.Y, preds["field"])
    else:
        pp, pe = models["nearest-local"].predict(dth)
    err["nearest-local"] = _pose_errors(el, pl, np.where(deg, gpp, pp), np.where(deg, gpe, pe),
                                        models["nearest-local"], deg, inside)
    glob_out = models["global"].output(gpp, gpe)
    for name, pr in preds.items():
        if name == "field":
            pp, pe = np.sqrt(pr.pos_var_mm2), np.sqrt(pr.rot_var_rad2)
            E, out, fb = component_fallback(pr.E, models[name].output(pp, pe), glob_out)
            ef, pf = _errors(Rt, St, g.X @ E, g.Y)
            err[name] = PoseErrors(ef, pf, out[1], out[0], out[2], out[3], fb, np.asarray(inside, dtype=bool))
            continue
        ef, pf = _errors(Rt, St, g.X @ pr.E, g.Y)
        if models[name].from_field:
            pp, pe = local_vs_field(Rt, g.X @ pr.E, g.Y, g.X, g.Y, preds["field"])
        else:
            pp, pe = models[name].predict(pr.nearest_rad)
        err[name] = _pose_errors(ef, pf, pp, pe, models[name], none, inside)
    for e in err.values():
        e.nearest_rad = near
    err["auto"] = err[auto]
    kept = {n: err[n] for n in CHOICES if n in names or n == "global"}
    return CorrectorHoldout(test, kept, cv_figures(cv), auto)


def cross_validate_campaign(sol: calibrate.CampaignSolution, fields: tuple, *, seed: int = 0,
                            cv_max: int = CV_MAX) -> tuple[dict[str, PoseErrors], dict[str, ErrorModel]]:
    """Cross-validated errors on a campaign's fiducials: global as fitted (its leave-one-out change is
    negligible), nearest-local refitted without the fiducial (its own target's), fields leave-one-out;
    fields are those fitted on the fiducials."""
    q, S, R, g = sol.poses.q_rad, sol.poses.S, sol.R, sol.g
    train = np.flatnonzero(sol.fiducials)
    reg = Region.of(q[train])
    cv_idx = _cv_subset(len(train), seed, cv_max)
    cvp = train[cv_idx]
    near_cv = _nearest_excluding(q[train], cv_idx)
    cv: dict[str, PoseErrors] = {}
    models: dict[str, ErrorModel] = {}
    eg, pg = _errors(R[cvp], S[cvp], g.X, g.Y)
    models["global"] = em = _global_model(near_cv, pg, eg, reg)
    cv["global"] = _pose_errors(eg, pg, *em.predict(near_cv), em, np.zeros(len(cvp)), reg.inside(near_cv))
    # nearest-local: each CV fiducial predicted by its own target's local calibration refitted without it
    lofo_X, lofo_Y, deg_cv, d_cv = _leave_fiducial_out(sol, cvp)
    el, pl = _errors(R[cvp], S[cvp], np.where(deg_cv[:, None, None], g.X, lofo_X),
                     np.where(deg_cv[:, None, None], g.Y, lofo_Y))
    ok = ~deg_cv
    glob = models["global"]
    em = fit_error_model(d_cv[ok], pl[ok], el[ok], cap=glob) if ok.sum() >= 3 else glob
    pp, pe = em.predict(d_cv)
    fcv, pr = _cv_fields(cv_idx, R[cvp], S[cvp], fld.residuals(R[train], S[train], g.X, g.Y), g, fields,
                         models, near_cv, reg.inside(near_cv))
    if pr is not None:
        Xl = np.where(deg_cv[:, None, None], g.X, lofo_X)
        Yl = np.where(deg_cv[:, None, None], g.Y, lofo_Y)
        pred = local_vs_field(R[cvp], Xl, Yl, g.X, g.Y, pr)
        em, pp, pe = _local_from_field(el, pl, pred, deg_cv, glob, near_cv)
    models["nearest-local"] = em
    cv["nearest-local"] = _pose_errors(el, pl, pp, pe, em, deg_cv, reg.inside(near_cv))
    cv.update(fcv)
    return cv, models


def _leave_fiducial_out(sol: calibrate.CampaignSolution, cvp: np.ndarray
                        ) -> tuple[Array, Array, np.ndarray, Array]:
    """For each CV fiducial: its target's local calibration without it (batched Shah), degenerate flags,
    and the Eq.-10 mean distance (Δθ) of the remaining fiducials to it."""
    loc, q = sol.local, sol.poses.q_rad
    members, weights = loc.members, loc.weights
    hit = (members[None] == cvp[:, None, None]) & (weights[None] > 0)  # (C, K, F)
    k = np.argmax(hit.any(axis=2), axis=1)
    mem = members[k]
    w = np.where(mem == cvp[:, None], 0.0, weights[k])
    he = handeye.shah(sol.R[mem], sol.poses.S[mem], weights=w, on_degenerate="flag")
    return he.X, he.Y, np.asarray(he.degenerate, dtype=bool), centre_distance(q[cvp], q[mem], w)


def centre_distance(q: Array, q_members: Array, weights: Array | None = None) -> Array:
    """Eq.-10 distance (rad) of each query (M, n) to the joint centre (weighted mean) of its local
    calibration's poses (M, F, n): the feature of nearest-local's error model (a table entry's centre
    at run time)."""
    w = np.ones(q_members.shape[:2]) if weights is None else np.asarray(weights, dtype=float)
    c = (q_members * w[..., None]).sum(1) / w.sum(1)[:, None]
    return np.abs(q - c).sum(-1)


# ---- the state a table stores -------------------------------------------------------------------------
@dataclass
class _Global:
    X: Array
    Y: Array


def fit_state(poses: PoseSet, model: RobotModel, X0: Array, Y0: Array, *, N: int = 16, solver: str = "shah",
              seed: int = 0, plate: object | None = None, gp: bool = True) -> Fitted:
    """Every corrector's run-time state from measured poses: fields over all poses (a campaign's GP
    hyper-parameters fitted on its fiducials, as its cross-validation), error models and CV figures."""
    q, S = poses.q_rad, poses.S
    R = model.fk(q)
    if poses.has_targets:
        sol = calibrate.solve_campaign(poses, model, plate, solver=solver)
        tr = np.flatnonzero(sol.fiducials)
        fields = fit_fields(q[tr], R[tr], S[tr], sol.g.X, sol.g.Y, gp=gp, model=model)
        cv, models = cross_validate_campaign(sol, fields, seed=seed)
        # fitted on the fiducials, the fields interpolate every measured pose (targets included)
        idw, gpf = (None if f is None else fld.with_data(f, q, fld.residuals(R, S, X0, Y0)) for f in fields)
    else:
        fields = fit_fields(q, R, S, X0, Y0, gp=gp, model=model)
        cv, models = cross_validate_dense(q, R, S, _Global(X0, Y0), fields, N, solver=solver, seed=seed)
        idw, gpf = (None if f is None else fld.without_fit_data(f) for f in fields)
    return Fitted(np.asarray(X0), np.asarray(Y0), Region.of(q), idw, gpf, models, cv_figures(cv),
                  choose_auto(cv))


def state_to_json(f: Fitted, default: str) -> tuple[dict, dict[str, Array]]:
    """The table's "correctors" block and its arrays (for the npz): the measured joints (deg) and
    residuals (mm / deg); with an arm trend also the GP's residuals about it and the trend's
    coefficients and covariance (residual units per parameter, see calib.arm_trend)."""
    fd = f.field_idw or f.field_gp
    doc = {
        "default": default, "auto": f.auto,
        "region": {"nearest_max_deg": float(np.degrees(f.region.max_rad))},
        "error_models": {n: m.to_dict() for n, m in f.error_models.items()},
        "cross_validation": f.cv,
        "field": None if fd is None else {
            "idw": None if f.field_idw is None else f.field_idw.params(),
            "gp": None if f.field_gp is None else f.field_gp.params()},
    }
    arrays = {} if fd is None else {
        "field_q_deg": np.degrees(fd.q_rad), "field_t_mm": fd.v[:, :3],
        "field_rotvec_deg": np.degrees(fd.v[:, 3:])}
    if f.field_gp is not None and f.field_gp.trend is not None:
        t = f.field_gp.trend
        vg = f.field_gp.v
        arrays |= {"field_gp_t_mm": vg[:, :3], "field_gp_rotvec_deg": np.degrees(vg[:, 3:]),
                   "field_trend_beta": t.beta, "field_trend_cov": t.cov}
    return doc, arrays


def state_from_json(doc: dict, arrays: dict[str, Array], X0: Array, Y0: Array,
                    model: RobotModel | None = None) -> Fitted:
    """Inverse of state_to_json (the table loader has validated types and shapes); a field with an arm
    trend needs the robot model."""
    fdoc = doc.get("field")
    idw = gpf = None
    q = np.radians(np.asarray(arrays["field_q_deg"], dtype=float))
    if fdoc is not None:
        v = np.concatenate([arrays["field_t_mm"], np.radians(arrays["field_rotvec_deg"])], axis=1)
        idw = None if fdoc.get("idw") is None else fld.ResidualField.from_params(q, v, fdoc["idw"])
        gdoc = fdoc.get("gp")
        if gdoc is not None and gdoc.get("trend") is not None:
            if model is None:
                raise ValueError("the table's residual field has an arm trend: the robot model is needed")
            tp = gdoc["trend"]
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
    return Fitted(X0, Y0, region, idw, gpf, models, doc.get("cross_validation", {}), doc["auto"])


def attach(table: CalibrationTable, poses: PoseSet, model: RobotModel, default: str, *, N: int = 16,
           solver: str = "shah", seed: int = 0) -> CalibrationTable:
    """Fit every corrector's state on the table's poses and store it in the table, `default` being the
    corrector `correct` uses unless told otherwise (the GP only when field or auto needs it)."""
    check_name(default)
    f = fit_state(poses, model, table.X0, table.Y0, N=N, solver=solver, seed=seed,
                  plate=poses.meta.get("plate"), gp=default in ("field", "auto"))
    table.correctors, table.arrays = state_to_json(f, default)
    table.__dict__.pop("_fitted", None)
    return table


def state_of(table: CalibrationTable, model: RobotModel | None = None) -> Fitted | None:
    """The table's fitted corrector state (built once per table object), None for a plain table; model:
    the robot's (the table has checked it), which a field with an arm trend evaluates."""
    if table.correctors is None:
        return None
    cached = table.__dict__.get("_fitted")
    if cached is None:
        cached = state_from_json(table.correctors, table.arrays, table.X0, table.Y0, model)
        table.__dict__["_fitted"] = cached
    return cached
