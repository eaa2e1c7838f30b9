"""The error model shared by every corrector: a predicted error and a 95 % bound from cross-validation.

Predicted rms errors e_p^2 = a_p + b_p d (mm^2), e_eta^2 = a_eta + b_eta d (rad^2) against an Eq.-10
joint distance d, fitted by non-negative least squares on cross-validated errors; or (from_variance, the
GP) the corrector's own predictive standard deviation; or (from_field) a local calibration's
disagreement with the GP field. Raw predictions are scaled by two factors of the same cross-validation:
c50, the median of achieved/raw, gives the predicted error, c95, the 95th percentile, the 95 % bound.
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

    def predict(self, d: ArrayLike) -> tuple[Array, Array]:
        dd = np.asarray(d, dtype=float)
        p, e = np.sqrt(self.a_p + self.b_p * dd), np.sqrt(self.a_eta + self.b_eta * dd)
        if not np.isfinite(self.cap_p):  # the global model itself
            return p, e
        far = dd > self.d_max
        return (np.where(far, self.cap_p, np.minimum(p, self.cap_p)),
                np.where(far, self.cap_eta, np.minimum(e, self.cap_eta)))

    def output(self, raw_p: Array, raw_eta: Array) -> Output:
        """(predicted p, predicted eta, 95 % bound on p, on eta) from raw predictions: the cross-validated
        median and 95th-percentile factors, so the bound is never below the prediction."""
        return self.c50_p * raw_p, self.c50_eta * raw_eta, self.c95_p * raw_p, self.c95_eta * raw_eta

    def to_dict(self) -> ErrorModelDoc:
        def inf(x: float) -> float | None:
            return None if not np.isfinite(x) else float(x)
        return {"a_p_mm2": self.a_p, "b_p_mm2_per_rad": self.b_p, "a_eta_rad2": self.a_eta,
                "b_eta_rad2_per_rad": self.b_eta, "c95_p": self.c95_p, "c95_eta": self.c95_eta,
                "from_variance": self.from_variance, "from_field": self.from_field,
                "cap_p_mm": inf(self.cap_p), "cap_eta_rad": inf(self.cap_eta), "d_max_rad": inf(self.d_max),
                "c50_p": self.c50_p, "c50_eta": self.c50_eta}

    @classmethod
    def from_dict(cls, d: ErrorModelDoc) -> ErrorModel:
        def opt(x: float | None) -> float:
            return np.inf if x is None else float(x)
        return cls(float(d["a_p_mm2"]), float(d["b_p_mm2_per_rad"]), float(d["a_eta_rad2"]),
                   float(d["b_eta_rad2_per_rad"]), float(d["c95_p"]), float(d["c95_eta"]),
                   bool(d["from_variance"]), opt(d.get("cap_p_mm")), opt(d.get("cap_eta_rad")),
                   opt(d.get("d_max_rad")), bool(d.get("from_field", False)), float(d.get("c50_p", 1.0)),
                   float(d.get("c50_eta", 1.0)))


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
