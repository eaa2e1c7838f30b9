"""The error model shared by every corrector: a predicted error and a 95 % bound from cross-validation.

Predicted rms errors e_p^2 = a_p + b_p d (mm^2), e_eta^2 = a_eta + b_eta d (rad^2) against an Eq.-10
joint distance d, fitted by non-negative least squares on cross-validated errors; or (from_variance, the
GP) the corrector's own predictive standard deviation; or (from_field) a local calibration's
disagreement with the GP field. Raw predictions are scaled by two factors of the same cross-validation:
c50, the median of achieved/raw, gives the predicted error, c95, the 95th percentile, the 95 % bound.

A raw prediction made next to the data says little of the error far from it (a GP's or the arm trend's
variance underestimates its error there): with the far cross-validation (calib.correctors.group_cv,
whole groups of poses left out) the factors are functions of the distance d to the nearest training
pose, fitted per band of d on both cross-validations and non-decreasing in d (by_distance).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypedDict

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import nnls

from calib.se3 import Array

# (predicted p mm, predicted eta rad, 95 % bound on p mm, on eta rad)
Output = tuple[Array, Array, Array, Array]


class ErrorModelDoc(TypedDict, total=False):
    """An error model as the table stores it (correctors.error_models.<name>); null = infinite."""

    a_p_mm2: float
    b_p_mm2_per_rad: float
    a_eta_rad2: float
    b_eta_rad2_per_rad: float
    c95_p: float
    c95_eta: float
    from_variance: bool
    from_field: bool
    cap_p_mm: float | None
    cap_eta_rad: float | None
    d_max_rad: float | None
    c50_p: float
    c50_eta: float
    by_distance: DistanceFactorsDoc | None
    snr_p: float
    snr_eta: float


class DistanceFactorsDoc(TypedDict):
    """The factors at knots of distance to the nearest training pose (rad), linear between them and
    constant beyond the ends."""

    d_rad: list[float]
    c50_p: list[float]
    c95_p: list[float]
    c50_eta: list[float]
    c95_eta: list[float]


@dataclass
class DistanceFactors:
    """c50 and c95 (p, eta) at knots d_rad (K,), each non-decreasing in d."""

    d_rad: Array
    c50_p: Array
    c95_p: Array
    c50_eta: Array
    c95_eta: Array

    def at(self, d: Array) -> tuple[Array, Array, Array, Array]:
        dd = np.asarray(d, dtype=float)
        def f(c: Array) -> Array:
            return np.asarray(np.interp(dd, self.d_rad, c), dtype=np.float64)
        return f(self.c50_p), f(self.c95_p), f(self.c50_eta), f(self.c95_eta)

    def to_dict(self) -> DistanceFactorsDoc:
        return {"d_rad": self.d_rad.tolist(), "c50_p": self.c50_p.tolist(), "c95_p": self.c95_p.tolist(),
                "c50_eta": self.c50_eta.tolist(), "c95_eta": self.c95_eta.tolist()}

    @classmethod
    def from_dict(cls, d: DistanceFactorsDoc) -> DistanceFactors:
        def a(x: list[float]) -> Array:
            return np.asarray(x, dtype=np.float64)
        return cls(a(d["d_rad"]), a(d["c50_p"]), a(d["c95_p"]), a(d["c50_eta"]), a(d["c95_eta"]))


@dataclass
class ErrorModel:
    """Predicted rms errors and the bound factors (see the module docstring); beyond d_max (outside the
    measured region) or above the caps the prediction is the caps: the global calibration's
    cross-validated rms, what a correction fading to it cannot exceed much."""

    a_p: float = 0.0
    b_p: float = 0.0
    a_eta: float = 0.0
    b_eta: float = 0.0
    c95_p: float = 2.8
    c95_eta: float = 2.8
    from_variance: bool = False
    cap_p: float = np.inf
    cap_eta: float = np.inf
    d_max: float = np.inf
    from_field: bool = False
    # the median of achieved / predicted in the same cross-validation: what turns a prediction into the
    # typical error reported (a GP's standard deviation, with the noise in it, is not a median error)
    c50_p: float = 1.0
    c50_eta: float = 1.0
    by_distance: DistanceFactors | None = None
    # the fallback's signal-to-noise rule (field): a component is applied only where the predicted
    # residual exceeds snr times its predicted error (else correcting is a coin toss against global)
    snr_p: float = 0.0
    snr_eta: float = 0.0

    def predict(self, d: ArrayLike) -> tuple[Array, Array]:
        dd = np.asarray(d, dtype=float)
        p, e = np.sqrt(self.a_p + self.b_p * dd), np.sqrt(self.a_eta + self.b_eta * dd)
        if not np.isfinite(self.cap_p):  # the global model itself
            return p, e
        far = dd > self.d_max
        return (np.where(far, self.cap_p, np.minimum(p, self.cap_p)),
                np.where(far, self.cap_eta, np.minimum(e, self.cap_eta)))

    def output(self, raw_p: Array, raw_eta: Array, d: Array | None = None) -> Output:
        """(predicted p, predicted eta, 95 % bound on p, on eta) from raw predictions at distances d (rad)
        to the nearest training pose: the cross-validated median and 95th-percentile factors (at d when
        the model has them by distance, else constant), so the bound is never below the prediction."""
        if d is None or self.by_distance is None:
            return self.c50_p * raw_p, self.c50_eta * raw_eta, self.c95_p * raw_p, self.c95_eta * raw_eta
        c50p, c95p, c50e, c95e = self.by_distance.at(d)
        return c50p * raw_p, c50e * raw_eta, c95p * raw_p, c95e * raw_eta

    def to_dict(self) -> ErrorModelDoc:
        def inf(x: float) -> float | None:
            return None if not np.isfinite(x) else float(x)
        return {"a_p_mm2": self.a_p, "b_p_mm2_per_rad": self.b_p, "a_eta_rad2": self.a_eta,
                "b_eta_rad2_per_rad": self.b_eta, "c95_p": self.c95_p, "c95_eta": self.c95_eta,
                "from_variance": self.from_variance, "from_field": self.from_field,
                "cap_p_mm": inf(self.cap_p), "cap_eta_rad": inf(self.cap_eta), "d_max_rad": inf(self.d_max),
                "c50_p": self.c50_p, "c50_eta": self.c50_eta,
                "by_distance": None if self.by_distance is None else self.by_distance.to_dict(),
                "snr_p": self.snr_p, "snr_eta": self.snr_eta}

    @classmethod
    def from_dict(cls, d: ErrorModelDoc) -> ErrorModel:
        def opt(x: float | None) -> float:
            return np.inf if x is None else float(x)
        bd = d.get("by_distance")
        return cls(float(d["a_p_mm2"]), float(d["b_p_mm2_per_rad"]), float(d["a_eta_rad2"]),
                   float(d["b_eta_rad2_per_rad"]), float(d["c95_p"]), float(d["c95_eta"]),
                   bool(d["from_variance"]), opt(d.get("cap_p_mm")), opt(d.get("cap_eta_rad")),
                   opt(d.get("d_max_rad")), bool(d.get("from_field", False)), float(d.get("c50_p", 1.0)),
                   float(d.get("c50_eta", 1.0)), None if bd is None else DistanceFactors.from_dict(bd),
                   float(d.get("snr_p", 0.0)), float(d.get("snr_eta", 0.0)))


def _fit_sq(d: Array, e: Array) -> tuple[float, float]:
    """e^2 ≈ a + b d, a, b >= 0 (non-negative least squares)."""
    A = np.stack([np.ones_like(d), d], axis=1)
    (a, b), _ = nnls(A, e**2)
    if a <= 0 and b <= 0:
        a = float(np.mean(e**2)) or 1e-12
    return float(a), float(b)


def factors(e: Array, pred: Array) -> tuple[float, float]:
    """Median and 95th percentile of achieved / predicted (1 and 2.8 without data)."""
    r = e / np.maximum(pred, 1e-300)
    return (float(np.median(r)), float(np.quantile(r, 0.95))) if len(r) else (1.0, 2.8)


def calibrated(m: ErrorModel, p: Array, eta: Array, pred_p: Array, pred_eta: Array) -> ErrorModel:
    """m with its median and 95 % factors from cross-validated errors and their raw predictions."""
    m.c50_p, m.c95_p = factors(p, pred_p)
    m.c50_eta, m.c95_eta = factors(eta, pred_eta)
    return m


def global_model(d: Array, p: Array, eta: Array, d_max: float) -> ErrorModel:
    """The global calibration's error model: its errors hardly depend on the distance to the data, so a
    constant rms (a = mean square, b = 0), with the region's d_max for the models it caps."""
    m = ErrorModel(float(np.mean(p**2)), 0.0, float(np.mean(eta**2)), 0.0, d_max=d_max)
    return calibrated(m, p, eta, *m.predict(d))


def fit_error_model(d: Array, p: Array, eta: Array, pred_p: Array | None = None,
                    pred_eta: Array | None = None, cap: ErrorModel | None = None) -> ErrorModel:
    """The error model from cross-validated errors (p mm, eta rad) at distances d; with pred_* (a GP's own
    predictions) only the bound factors are fitted. cap: the global calibration's model, whose rms caps
    this one's predictions (and replaces them beyond its d_max)."""
    if pred_p is not None and pred_eta is not None:
        return calibrated(ErrorModel(from_variance=True), p, eta, pred_p, pred_eta)
    a_p, b_p = _fit_sq(d, p)
    a_e, b_e = _fit_sq(d, eta)
    m = ErrorModel(a_p, b_p, a_e, b_e)
    if cap is not None:
        m.cap_p, m.cap_eta, m.d_max = np.sqrt(cap.a_p), np.sqrt(cap.a_eta), cap.d_max
    return calibrated(m, p, eta, *m.predict(d))


BAND_MIN = 40  # CV poses per band of distance at least (a 95th percentile of fewer is noise)
BANDS_MAX = 8


def distance_factors(d: Array, p: Array, eta: Array, pred_p: Array, pred_eta: Array) -> DistanceFactors:
    """The factors per band of distance d (equal-count bands of at least BAND_MIN poses, knots at their
    median distance), made non-decreasing in d (a bound must not tighten away from the data)."""
    d, p, eta = (np.asarray(a, dtype=float) for a in (d, p, eta))
    o = np.argsort(d, kind="stable")
    nb = int(np.clip(len(d) // BAND_MIN, 1, BANDS_MAX))
    bands = np.array_split(o, nb)
    knots = np.array([np.median(d[b]) for b in bands])
    f = np.array([[*factors(p[b], np.asarray(pred_p)[b]), *factors(eta[b], np.asarray(pred_eta)[b])]
                  for b in bands])  # (bands, 4): c50 p, c95 p, c50 eta, c95 eta
    f = np.maximum.accumulate(f, axis=0)
    return DistanceFactors(knots, f[:, 0], f[:, 1], f[:, 2], f[:, 3])


CVSet = tuple[Array, Array, Array, Array, Array]  # (distance rad, p, eta, raw predicted p, raw eta)


def with_distance(m: ErrorModel, sets: list[CVSet]) -> ErrorModel:
    """m with its factors by distance from cross-validated errors and raw predictions: per set of CV
    poses (the ordinary CV, the left-out groups, the isolated poses: each a kind of query), and at each
    distance the largest set's factor (a bound must hold for every kind of query, not on average over
    them), non-decreasing in d. Its constant factors (used where no distance is known) are the
    farthest band's, the safe side."""
    curves = [distance_factors(*st) for st in sets if len(st[0])]
    knots = np.unique(np.concatenate([c.d_rad for c in curves]))
    # a set says nothing below its nearest band (a far fold has no query next to the data)
    f = np.max([np.where(knots >= c.d_rad[0], np.stack(c.at(knots)), 0.0) for c in curves], axis=0)  # (4, K)
    f = np.maximum.accumulate(f, axis=1)
    m.by_distance = bd = DistanceFactors(knots, f[0], f[1], f[2], f[3])
    m.c50_p, m.c95_p = float(bd.c50_p[-1]), float(bd.c95_p[-1])
    m.c50_eta, m.c95_eta = float(bd.c50_eta[-1]), float(bd.c95_eta[-1])
    return m
