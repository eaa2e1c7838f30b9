""""field": the global calibration times the residual field E(q) of calib.field by Gaussian-process
regression whose prior mean is the arm trend of calib.arm_trend (when the robot model is given). Its
predicted error is the GP's own predictive standard deviation (bound factors from cross-validation);
each component (rotation, translation) it predicts worse than the global calibration, or whose correction
is too small against its predicted error to help at 95 % of poses (SNR_MIN), falls back to it
(component_fallback, counted)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar

import numpy as np
from scipy.stats import norm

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
    residual_size,
)
from calib.correctors.coverage import PoseErrors
from calib.correctors.error_model import ErrorModel, fit_error_model, with_distance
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
        """The bound factors are fitted on the field's own errors, by distance with the far
        cross-validation; the fallback's signal-to-noise rule on both; the figures are those of what it
        returns (after the component fallback) at the ordinary CV poses."""
        pr, g = data.gp_pred, data.g
        assert pr is not None
        ef, pf = errors(data.R_cv, data.S_cv, g.X @ pr.E, g.Y)
        pp, pe = np.sqrt(pr.pos_var_mm2), np.sqrt(pr.rot_var_rad2)
        data.models[self.name] = em = fit_error_model(data.near, pf, ef, pp, pe)
        glob = data.models["global"]
        sets: list[tuple[Array | np.ndarray, ...]] = [(pr.E, data.near, data.cv, ef, pf, pp, pe)]
        far = data.far
        if far is not None and far.gp is not None:
            fp = far.gp
            eff, pff = errors(data.R[far.idx], data.S[far.idx], g.X @ fp.E, g.Y)
            ppf, pef = np.sqrt(fp.pos_var_mm2), np.sqrt(fp.rot_var_rad2)
            sets += [(fp.E[m], far.near[m], far.idx[m], eff[m], pff[m], ppf[m], pef[m]) for m in far.sets()]
            with_distance(em, [(data.near, pf, ef, pp, pe)]
                          + [(far.near[m], pff[m], eff[m], ppf[m], pef[m]) for m in far.sets()])
            em.snr_p, em.snr_eta = choose_snr(sets, em, glob, data)
        else:
            em.snr_p = em.snr_eta = SNR_MIN
        og = glob.output(*glob.predict(data.near), data.near)
        E, o, fb = component_fallback(pr.E, em.output(pp, pe, data.near), og, (em.snr_p, em.snr_eta))
        ef, pf = errors(data.R_cv, data.S_cv, g.X @ E, g.Y)
        return PoseErrors(ef, pf, o[1], o[0], o[2], o[3], fb, np.asarray(data.inside, dtype=bool))

    def judge(self, data: HeldOutData) -> PoseErrors:
        pr, glob, em = data.preds["gp"], data.models["global"], data.models[self.name]
        pp, pe = np.sqrt(pr.pos_var_mm2), np.sqrt(pr.rot_var_rad2)
        d = pr.nearest_rad
        og = glob.output(*glob.predict(data.near), data.near)
        E, out, fb = component_fallback(pr.E, em.output(pp, pe, d), og, (em.snr_p, em.snr_eta))
        ef, pf = errors(data.R, data.S, data.g.X @ E, data.g.Y)
        return PoseErrors(ef, pf, out[1], out[0], out[2], out[3], fb, np.asarray(data.inside, dtype=bool))

    def raw(self, state: Fitted, q: Array, model: RobotModel | None) -> tuple[Array, Array, Array, Array]:
        assert state.field_gp is not None
        pr = state.field_gp.predict(q)
        return state.X0 @ pr.E, np.sqrt(pr.pos_var_mm2), np.sqrt(pr.rot_var_rad2), pr.nearest_rad

    def at(self, state: Fitted, q: Array, model: RobotModel | None) -> AtJoints:
        """With the per-component fallback to the global calibration (component_fallback)."""
        Xq, pp, pe, near = self.raw(state, q, model)
        em = state.error_models.get(self.name, ErrorModel())
        out = em.output(pp, pe, near)
        glob = state.error_models["global"]
        E, out, fb = component_fallback(se3.inv(state.X0) @ Xq, out, glob.output(*glob.predict(near), near),
                                        (em.snr_p, em.snr_eta))
        return AtJoints(state.X0 @ E, state.Y0, out, fb)

    def validate(self, v: DocChecker, correctors: dict[str, object], n: int) -> None:
        fields.check_params(v, correctors, "gp", n)


WORSE_MAX = 0.05  # share of poses (each kind of CV apart) a component may leave worse than global
# A correction r_hat of a true residual r_hat - e, e its error as a measurement sees it (isotropic, rms s:
# s / sqrt 3 per component):
# corrected, a pose is off by |e|, uncorrected by |r_hat - e|; the former is the larger when e's component
# along r_hat exceeds |r_hat| / 2, with probability Phi(-(|r_hat| / s) sqrt(3) / 2). Below SNR_MIN that
# exceeds WORSE_MAX, whatever the CV saw: a query unlike every CV query (the far split, a joint range
# never measured) is held to it too.
SNR_MIN = float(2.0 * norm.ppf(1.0 - WORSE_MAX) / np.sqrt(3.0))
SNR_GRID = np.concatenate([[SNR_MIN], np.arange(2.0, 3.01, 0.25)])


def choose_snr(sets: Sequence[tuple[Array | np.ndarray, ...]], em: ErrorModel, glob: ErrorModel, data: CVData
               ) -> tuple[float, float]:
    """The smallest signal-to-noise thresholds (p, eta; SNR_GRID, from SNR_MIN) for which, in the ordinary
    and in the far cross-validation each, at most WORSE_MAX of the poses are left worse than the global
    calibration in that component (component_fallback's rule with them)."""
    out: list[float] = []
    for comp in (0, 1):  # p, eta
        ok = np.ones(len(SNR_GRID), dtype=bool)
        for E, d, idx, e_f, p_f, pp, pe in sets:
            eg, pg = errors(data.R[idx], data.S[idx], data.g.X, data.g.Y)
            o, og = em.output(pp, pe, d), glob.output(*glob.predict(d), d)
            size = residual_size(E)[comp]
            mine, ref = (p_f, pg) if comp == 0 else (e_f, eg)
            base = o[comp] > og[comp]
            fb = base[None, :] | (size[None, :] < SNR_GRID[:, None] * o[comp][None, :])
            ok &= np.mean(~fb & (mine > ref)[None, :], axis=1) <= WORSE_MAX
        out.append(float(SNR_GRID[np.argmax(ok)]) if ok.any() else float(SNR_GRID[-1]))
    return out[0], out[1]
