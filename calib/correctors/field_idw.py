""""field-idw": the global calibration times the residual field E(q) of calib.field interpolated by
inverse-distance weighting; never degenerate, defined everywhere (it fades to the identity far from the
data). Predicted error: on a campaign, its disagreement with the GP field plus its variance (the GP is
fitted for it); on dense data a cross-validated model of the rms error against the distance to the
nearest measured pose, its bound factors by distance from the far cross-validation."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np

from calib import field as fld
from calib.correctors import fields
from calib.correctors.base import (
    AtJoints,
    CVData,
    FieldBased,
    FieldName,
    HeldOutData,
    errors,
    local_vs_field,
    pose_errors,
)
from calib.correctors.coverage import PoseErrors
from calib.correctors.error_model import ErrorModel, calibrated, fit_error_model, with_distance
from calib.fileio import DocChecker
from calib.kinematics import RobotModel
from calib.se3 import Array

if TYPE_CHECKING:
    from calib.correctors.state import Fitted


class FieldIDW(FieldBased):
    name: ClassVar[str] = "field-idw"
    needs: ClassVar[frozenset[FieldName]] = frozenset({"idw"})
    varies: ClassVar[bool] = True
    uses_entries: ClassVar[bool] = False

    def cross_validate(self, data: CVData, part: object | None) -> PoseErrors:
        assert data.fields.idw is not None
        g = data.g
        pr = fld.cv_predict(data.fields.idw, data.E_fit, data.cv)
        ef, pf = errors(data.R_cv, data.S_cv, g.X @ pr.E, g.Y)
        if data.kind == "campaign" and data.gp_pred is not None:
            pp, pe = local_vs_field(data.R_cv, g.X @ pr.E, g.Y, g.X, g.Y, data.gp_pred)
            em = calibrated(ErrorModel(from_field=True), pf, ef, pp, pe)
        else:
            em = fit_error_model(data.near, pf, ef, cap=data.models["global"])
            pp, pe = em.predict(data.near)
            f = data.far
            if f is not None:  # factors by distance on both CVs
                Ef = np.empty((len(f.idx), 4, 4))
                grps = np.unique(f.group)
                # each fold's fade distance as its own fit would find it, from one neighbour search
                radii = fld.region_radii(data.q, [f.kept(int(g)) for g in grps])
                for grp, r in zip(grps, radii, strict=True):
                    sel, keep = np.flatnonzero(f.group == grp), f.kept(int(grp))
                    fk = fld.fit(data.q[keep], data.E_fit[keep], "idw", prior_dist_rad=2.0 * r)
                    Ef[sel] = fk.predict(data.q[f.idx[sel]]).E
                eff, pff = errors(data.R[f.idx], data.S[f.idx], g.X @ Ef, g.Y)
                with_distance(em, [(data.near, pf, ef, pp, pe)]
                              + [(f.near[m], pff[m], eff[m], *em.predict(f.near[m])) for m in f.sets()])
        data.models[self.name] = em
        return pose_errors(ef, pf, pp, pe, em, np.zeros(len(data.cv)), data.inside, data.near)

    def judge(self, data: HeldOutData) -> PoseErrors:
        g, em, pr = data.g, data.models[self.name], data.preds["idw"]
        ef, pf = errors(data.R, data.S, g.X @ pr.E, g.Y)
        if em.from_field:
            pp, pe = local_vs_field(data.R, g.X @ pr.E, g.Y, g.X, g.Y, data.preds["gp"])
        else:
            pp, pe = em.predict(pr.nearest_rad)
        return pose_errors(ef, pf, pp, pe, em, np.zeros(len(data.q)), data.inside, pr.nearest_rad)

    def raw(self, state: Fitted, q: Array, model: RobotModel | None) -> tuple[Array, Array, Array, Array]:
        """model: the robot's, for an error model judged against the GP field (from_field)."""
        assert state.field_idw is not None
        pr = state.field_idw.predict(q)
        em = state.error_models.get(self.name, ErrorModel())
        Xq = state.X0 @ pr.E
        if em.from_field and state.field_gp is not None and model is not None:
            pp, pe = local_vs_field(model.fk(q), Xq, state.Y0, state.X0, state.Y0, state.field_gp.predict(q))
        else:
            pp, pe = em.predict(pr.nearest_rad)
        return Xq, pp, pe, pr.nearest_rad

    def at(self, state: Fitted, q: Array, model: RobotModel | None) -> AtJoints:
        Xq, pp, pe, near = self.raw(state, q, model)
        em = state.error_models.get(self.name, ErrorModel())
        return AtJoints(Xq, state.Y0, em.output(pp, pe, near), np.zeros(len(Xq), dtype=bool))

    def validate(self, v: DocChecker, correctors: dict[str, object], n: int) -> None:
        fields.check_params(v, correctors, "idw", n)
