""""field": the global calibration times the residual field E(q) of calib.field by Gaussian-process
regression whose prior mean is the arm trend of calib.arm_trend (when the robot model is given). Its
predicted error is the GP's own predictive standard deviation (bound factors from cross-validation);
each component (rotation, translation) it predicts worse than the global calibration falls back to it
(component_fallback, counted)."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np

from calib import se3
from calib.correctors import fields
from calib.correctors.base import (
    AtJoints,
    CVData,
    FieldBased,
    FieldName,
    HeldOutData,
    component_fallback,
    errors,
)
from calib.correctors.coverage import PoseErrors
from calib.correctors.error_model import ErrorModel, fit_error_model
from calib.fileio import DocChecker
from calib.kinematics import RobotModel
from calib.se3 import Array

if TYPE_CHECKING:
    from calib.correctors.state import Fitted


class FieldGP(FieldBased):
    name: ClassVar[str] = "field"
    needs: ClassVar[frozenset[FieldName]] = frozenset({"gp"})
    varies: ClassVar[bool] = True
    uses_entries: ClassVar[bool] = False

    def cross_validate(self, data: CVData, part: object | None) -> PoseErrors:
        """The bound factors are fitted on the field's own errors; the figures are those of what it
        returns (after the component fallback)."""
        pr, g = data.gp_pred, data.g
        assert pr is not None
        ef, pf = errors(data.R_cv, data.S_cv, g.X @ pr.E, g.Y)
        pp, pe = np.sqrt(pr.pos_var_mm2), np.sqrt(pr.rot_var_rad2)
        data.models[self.name] = em = fit_error_model(data.near, pf, ef, pp, pe)
        glob = data.models["global"]
        E, o, fb = component_fallback(pr.E, em.output(pp, pe), glob.output(*glob.predict(data.near)))
        ef, pf = errors(data.R_cv, data.S_cv, g.X @ E, g.Y)
        return PoseErrors(ef, pf, o[1], o[0], o[2], o[3], fb, np.asarray(data.inside, dtype=bool))

    def judge(self, data: HeldOutData) -> PoseErrors:
        pr, glob = data.preds["gp"], data.models["global"]
        pp, pe = np.sqrt(pr.pos_var_mm2), np.sqrt(pr.rot_var_rad2)
        E, out, fb = component_fallback(pr.E, data.models[self.name].output(pp, pe),
                                        glob.output(*glob.predict(data.near)))
        ef, pf = errors(data.R, data.S, data.g.X @ E, data.g.Y)
        return PoseErrors(ef, pf, out[1], out[0], out[2], out[3], fb, np.asarray(data.inside, dtype=bool))

    def raw(self, state: Fitted, q: Array, model: RobotModel | None) -> tuple[Array, Array, Array, Array]:
        assert state.field_gp is not None
        pr = state.field_gp.predict(q)
        return state.X0 @ pr.E, np.sqrt(pr.pos_var_mm2), np.sqrt(pr.rot_var_rad2), pr.nearest_rad

    def at(self, state: Fitted, q: Array, model: RobotModel | None) -> AtJoints:
        """With the per-component fallback to the global calibration (component_fallback)."""
        Xq, pp, pe, near = self.raw(state, q, model)
        out = state.error_models.get(self.name, ErrorModel()).output(pp, pe)
        glob = state.error_models["global"]
        E, out, fb = component_fallback(se3.inv(state.X0) @ Xq, out, glob.output(*glob.predict(near)))
        return AtJoints(state.X0 @ E, state.Y0, out, fb)

    def validate(self, v: DocChecker, correctors: dict[str, object], n: int) -> None:
        fields.check_params(v, correctors, "gp", n)
