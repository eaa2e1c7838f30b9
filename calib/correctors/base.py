"""The Corrector protocol and what every corrector shares: the data it is fitted, cross-validated and
judged on (FitData, CVData, HeldOutData), its correction at joints (AtJoints) and the helpers all use.

A corrector fitted on measured poses gives, at joints q, the calibration pair (X(q), Y(q)) for which
Y(q) S = R(q) X(q) (so a commanded sensor pose T_S maps to the flange pose Y(q) T_S X(q)^-1), a
predicted position and orientation error with its 95 % bound, and whether it fell back to the global
calibration. Everything is fitted on training poses only; evaluation hands test poses to `judge` only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Literal, Protocol

import numpy as np

from calib import calibrate, metrics, se3
from calib import field as fld
from calib.correctors.coverage import PoseErrors
from calib.correctors.error_model import ErrorModel, Output
from calib.correctors.region import Region
from calib.kinematics import RobotModel
from calib.se3 import Array

if TYPE_CHECKING:
    from calib.correctors.group_cv import FarCV
    from calib.correctors.state import Fitted
    from calib.fileio import DocChecker

# the shared residual fields a corrector may need: "idw" (inverse-distance) and "gp" (Gaussian process)
FieldName = Literal["idw", "gp"]
JSONDoc = dict[str, object]


@dataclass
class Fields:
    """The residual fields of calib.field fitted on the training poses (None where not needed)."""

    idw: fld.ResidualField | None = None
    gp: fld.ResidualField | None = None


@dataclass
class Pair:
    """A calibration: X flange -> end effector, Y sensor -> robot base ((4, 4) or (M, 4, 4))."""

    X: Array
    Y: Array


@dataclass
class FitData:
    """Training poses (joints q, flange R, sensor S) about the global calibration, the shared fields and
    the robot model (the field's arm trend): what a corrector's own state is fitted on."""

    q: Array
    R: Array
    S: Array
    g: Pair
    fields: Fields
    model: RobotModel | None = None


@dataclass
class CVData:
    """A cross-validation on training poses: cv indexes the CV poses among the fitted poses (q, R, S,
    whose residuals are E_fit); near, inside: their distance to the nearest other training pose and
    whether that is within the region. kind "dense": every pose predicted without itself; "campaign":
    a target campaign's fiducials (sol, train: their indices among sol's poses). Correctors run in
    registry order and add their error model to `models` (global first: it caps the others) and may
    read the GP field's CV prediction (gp_pred, None where the GP is not fitted: only for field and
    auto, so nearest-local's and field-idw's predicted errors differ with and without them)."""

    kind: Literal["dense", "campaign"]
    q: Array
    R: Array
    S: Array
    cv: np.ndarray
    g: Pair
    fields: Fields
    region: Region
    near: Array
    inside: np.ndarray
    E_fit: Array
    gp_pred: fld.FieldPrediction | None
    N: int = 16
    solver: calibrate.Solver = "shah"
    sol: calibrate.CampaignSolution | None = None
    train: np.ndarray | None = None
    models: dict[str, ErrorModel] = field(default_factory=dict)
    far: FarCV | None = None  # the far cross-validation (whole groups left out), None: too few groups

    @property
    def R_cv(self) -> Array:
        return np.asarray(self.R[self.cv], dtype=float)

    @property
    def S_cv(self) -> Array:
        return np.asarray(self.S[self.cv], dtype=float)


@dataclass
class HeldOutData:
    """Held-out test poses (joints q, flange R, sensor S) and what the training gave: the global
    calibration g, the local calibrations of the test poses (Xl, Yl; deg: degenerate ones, which fall
    back to g; dth: the distance to their joint centre), the fields and their predictions at q
    (preds: "idw", "gp"), the error models, the distance to the nearest training pose (near) and
    whether it is inside the region."""

    q: Array
    R: Array
    S: Array
    g: Pair
    Xl: Array
    Yl: Array
    deg: np.ndarray
    dth: Array
    fields: Fields
    preds: dict[str, fld.FieldPrediction]
    models: dict[str, ErrorModel]
    near: Array
    inside: np.ndarray
    parts: dict[str, object] = field(default_factory=dict)
    model: RobotModel | None = None


@dataclass
class AtJoints:
    """A corrector's correction at joints q (M poses): X (M, 4, 4), Y ((4, 4) or (M, 4, 4)), the reported
    (predicted p, predicted eta, bound p, bound eta) and whether it fell back to the global one."""

    X: Array
    Y: Array
    out: Output
    fallback: np.ndarray


class Corrector(Protocol):
    """One way of turning measured poses into a correction (a module of this package, one registry line).

    name: its name in tables, `build/eval/correct --corrector`; needs: the shared fields it uses (fitted
    for it); varies: its correction
    depends on the joints (False: one constant pair, no fixed-point iteration in `correct`);
    uses_entries: it corrects through the table's local entries (nearest-local), not `at`."""

    name: ClassVar[str]
    needs: ClassVar[frozenset[FieldName]]
    varies: ClassVar[bool]
    uses_entries: ClassVar[bool]

    def fit(self, data: FitData) -> object | None:
        """Its own state beyond the shared fields (None: it has none), stored in the table's part."""
        ...

    def cross_validate(self, data: CVData, part: object | None) -> PoseErrors:
        """Its errors and predictions at the CV poses, each predicted without itself; adds its error
        model to data.models."""
        ...

    def judge(self, data: HeldOutData) -> PoseErrors:
        """Its achieved errors and predictions at held-out test poses."""
        ...

    def at(self, state: Fitted, q: Array, model: RobotModel | None) -> AtJoints:
        """The correction at joints q (M, n) from the table's state."""
        ...

    def part_to_json(self, part: object) -> JSONDoc:
        """Its part of the table (correctors.parts.<name>), plain JSON."""
        ...

    def part_from_json(self, doc: JSONDoc) -> object:
        """Inverse of part_to_json (validated before)."""
        ...

    def validate(self, v: DocChecker, correctors: JSONDoc, n: int) -> None:
        """Check its part of a table's correctors block (n joints); raise v.fail(...) naming the field."""
        ...


# ---- helpers every corrector uses -------------------------------------------------------------------
def errors(R: Array, S: Array, X: Array, Y: Array) -> tuple[Array, Array]:
    """Eq. 4 (eta rad, p mm) of calibration X, Y (one or per pose) at flange R and sensor S poses."""
    Xa, Ya = np.asarray(X, dtype=float), np.asarray(Y, dtype=float)
    if Xa.ndim == 2:
        Xa = np.broadcast_to(Xa, (len(R), 4, 4))
    if Ya.ndim == 2:
        Ya = np.broadcast_to(Ya, (len(R), 4, 4))
    eta, p = metrics.target_errors(R, S, Xa, Ya)
    return np.asarray(eta, dtype=float), np.asarray(p, dtype=float)


def pose_errors(eta: Array, p: Array, pred_p: Array, pred_eta: Array, em: ErrorModel, fallback: Array,
                in_region: Array, near: Array | None = None) -> PoseErrors:
    """PoseErrors from achieved errors and raw predictions, reported through the error model (near: the
    poses' distance to the nearest training pose, for factors by distance)."""
    pp, pe, bp, be = em.output(pred_p, pred_eta, near)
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
    e, p = errors(R, Sf, Xl, Yl)
    return np.sqrt(p**2 + gp.pos_var_mm2), np.sqrt(e**2 + gp.rot_var_rad2)


def residual_size(E: Array) -> tuple[Array, Array]:
    """The size of residuals E (M, 4, 4): translation norm (mm: the global calibration's p where E is
    the truth) and rotation angle (rad, its eta)."""
    Ea = np.asarray(E, dtype=float)
    return np.linalg.norm(Ea[:, :3, 3], axis=-1), np.linalg.norm(se3.rotvec_of(Ea[:, :3, :3]), axis=-1)


def component_fallback(E: Array, out: Output, out_global: Output, snr: tuple[float, float] = (0.0, 0.0)
                       ) -> tuple[Array, Output, np.ndarray]:
    """The field's residual E (M, 4, 4) with each component that it predicts worse than the global
    calibration does dropped: its rotation where its predicted eta exceeds the global one's, its
    translation where its predicted p does (the plate's origin does not move with E's rotation, so the
    two are independent). Far from the data the field's rotation is an extrapolation of the trend that
    is worse than none at a third of such poses; its own variance says where. out, out_global: (predicted
    p, predicted eta, bound p, bound eta); returns E, the reported figures and whether any component
    fell back (n_fallback). snr (p, eta): a component also falls back where the residual it predicts is
    smaller than snr times its predicted error: there correcting is as likely to hurt as to help (the
    global calibration's error is that residual's size)."""
    size_p, size_e = residual_size(E)
    fb_p = (out[0] > out_global[0]) | (size_p < snr[0] * out[0])
    fb_e = (out[1] > out_global[1]) | (size_e < snr[1] * out[1])
    Ea = np.array(E, dtype=float)
    Ea[fb_e, :3, :3] = np.eye(3)
    Ea[fb_p, :3, 3] = 0.0

    def pick(i: int, fb: np.ndarray) -> Array:
        return np.where(fb, out_global[i], out[i])
    return Ea, (pick(0, fb_p), pick(1, fb_e), pick(2, fb_p), pick(3, fb_e)), np.asarray(fb_p | fb_e)


class NoPart:
    """Mixin of the correctors whose state is the shared one (fields, entries, error models): no part."""

    def fit(self, data: FitData) -> object | None:
        return None

    def part_to_json(self, part: object) -> JSONDoc:
        raise TypeError(f"{type(self).__name__} has no table part")

    def part_from_json(self, doc: JSONDoc) -> object:
        raise TypeError(f"{type(self).__name__} has no table part")


class FieldBased(NoPart):
    """A corrector X(q) = X_0 E(q), Y = Y_0 over a residual field: `raw` gives X(q) with its raw
    predictions and the distance to the nearest measured pose, before any fallback."""

    def raw(self, state: Fitted, q: Array, model: RobotModel | None) -> tuple[Array, Array, Array, Array]:
        """(X(q) (M, 4, 4), raw predicted p mm, eta rad, nearest distance rad)."""
        raise NotImplementedError
