""""global": one (X_0, Y_0) everywhere, the reference every other corrector is judged against; its
predicted error is the cross-validated rms (constant: its errors hardly depend on the distance to the
data)."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np

from calib import calibrate
from calib.correctors.base import AtJoints, CVData, FieldName, HeldOutData, NoPart, Pair, errors, pose_errors
from calib.correctors.coverage import PoseErrors
from calib.correctors.error_model import global_model, with_distance
from calib.fileio import DocChecker
from calib.kinematics import RobotModel
from calib.se3 import Array

if TYPE_CHECKING:
    from calib.correctors.state import Fitted


class Global(NoPart):
    name: ClassVar[str] = "global"
    needs: ClassVar[frozenset[FieldName]] = frozenset()
    varies: ClassVar[bool] = False
    uses_entries: ClassVar[bool] = False

    def cross_validate(self, data: CVData, part: object | None) -> PoseErrors:
        """Dense data: refitted without the CV poses; a campaign: as fitted (its leave-one-out change is
        negligible)."""
        g = data.g
        if data.kind == "dense":
            rest = np.setdiff1d(np.arange(len(data.q)), data.cv)
            if len(rest) >= 3:
                he = calibrate.global_calibration(data.R[rest], data.S[rest], solver=data.solver)
                g = Pair(he.X, he.Y)
        eg, pg = errors(data.R_cv, data.S_cv, g.X, g.Y)
        data.models[self.name] = em = global_model(data.near, pg, eg, data.region.max_rad)
        if data.far is not None:  # its errors far from the data are larger (a pose's own residual)
            f = data.far
            egf, pgf = errors(data.R[f.idx], data.S[f.idx], data.g.X, data.g.Y)
            with_distance(em, [(data.near, pg, eg, *em.predict(data.near))]
                          + [(f.near[m], pgf[m], egf[m], *em.predict(f.near[m])) for m in f.sets()])
        return pose_errors(eg, pg, *em.predict(data.near), em, np.zeros(len(data.cv)),
                           data.region.inside(data.near), data.near)

    def judge(self, data: HeldOutData) -> PoseErrors:
        eg, pg = errors(data.R, data.S, data.g.X, data.g.Y)
        em = data.models[self.name]
        return pose_errors(eg, pg, *em.predict(data.near), em, np.zeros(len(data.q)), data.inside, data.near)

    def at(self, state: Fitted, q: Array, model: RobotModel | None) -> AtJoints:
        em = state.error_models[self.name]
        X = np.broadcast_to(state.X0, (len(q), 4, 4))
        near = state.region.nearest(q)
        return AtJoints(X, state.Y0, em.output(*em.predict(near), near),
                        np.zeros(len(q), dtype=bool))

    def validate(self, v: DocChecker, correctors: dict[str, object], n: int) -> None:
        """Nothing of its own: X_0, Y_0 are the table's global block, its error model the shared one."""
