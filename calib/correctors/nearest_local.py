""""nearest-local": the paper's method, the table's local calibration nearest in joint space; a
degenerate local fit falls back to the global one (counted).

Predicted error: on a campaign, its disagreement with the GP field plus the field's variance
(local_vs_field: a campaign's targets lie outside their fiducials, where leaving a fiducial out never
looks; the GP is fitted for it); on dense data a cross-validated model of the rms error against the
Eq.-10 distance to the local calibration's joint centre, its bound factors by distance to the data
from the far cross-validation (calib.correctors.group_cv). The correction itself is calib.correct's
entry choice (uses_entries)."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np

from calib import calibrate, handeye
from calib.correctors.base import (
    AtJoints,
    CVData,
    FieldName,
    HeldOutData,
    NoPart,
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


def centre_distance(q: Array, q_members: Array, weights: Array | None = None) -> Array:
    """Eq.-10 distance (rad) of each query (M, n) to the joint centre (weighted mean) of its local
    calibration's poses (M, F, n): the feature of nearest-local's error model (a table entry's centre
    at run time)."""
    w = np.ones(q_members.shape[:2]) if weights is None else np.asarray(weights, dtype=float)
    c = (q_members * w[..., None]).sum(1) / w.sum(1)[:, None]
    return np.asarray(np.abs(q - c).sum(-1), dtype=float)


def leave_fiducial_out(sol: calibrate.CampaignSolution, cvp: np.ndarray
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


class NearestLocal(NoPart):
    name: ClassVar[str] = "nearest-local"
    needs: ClassVar[frozenset[FieldName]] = frozenset()
    varies: ClassVar[bool] = True
    uses_entries: ClassVar[bool] = True

    def cross_validate(self, data: CVData, part: object | None) -> PoseErrors:
        """Dense data: each CV pose from its N nearest other poses; a campaign: each CV fiducial by its
        own target's local calibration refitted without it."""
        g, glob = data.g, data.models["global"]
        if data.kind == "dense":
            he, nb = calibrate.dense_local(data.R, data.S, data.q, data.cv, data.N, exclude_self=True,
                                           solver=data.solver)
            deg = np.asarray(he.degenerate, dtype=bool)
            Xl, Yl, d = he.X, he.Y, centre_distance(data.q[data.cv], data.q[nb])
        else:
            assert data.sol is not None and data.train is not None
            Xl, Yl, deg, d = leave_fiducial_out(data.sol, data.train[data.cv])
        Xl = np.where(deg[:, None, None], g.X, Xl)
        Yl = np.where(deg[:, None, None], g.Y, Yl)
        el, pl = errors(data.R_cv, data.S_cv, Xl, Yl)
        ok = ~deg
        em = fit_error_model(d[ok], pl[ok], el[ok], cap=glob) if ok.sum() >= 3 else glob
        pp, pe = em.predict(d)
        if data.kind == "dense":  # a fallback is predicted as global
            gp_, ge = glob.predict(data.near)
            pp, pe = np.where(deg, gp_, pp), np.where(deg, ge, pe)
        if data.kind == "campaign" and data.gp_pred is not None:
            pred = local_vs_field(data.R_cv, Xl, Yl, g.X, g.Y, data.gp_pred)
            em, pp, pe = _from_field(el, pl, pred, deg, glob, data.near)
        far = _far(data) if data.kind == "dense" and em is not glob else None
        if far is not None and data.far is not None:  # factors by distance (non-degenerate poses)
            sets = [(data.near[ok], pl[ok], el[ok], *em.predict(d[ok]))]
            for m in data.far.sets():
                k = m & ~far[4]
                sets.append((far[0][k], far[1][k], far[2][k], *em.predict(far[3][k])))
            with_distance(em, sets)
        data.models[self.name] = em
        return pose_errors(el, pl, pp, pe, em, deg, data.region.inside(data.near), data.near)

    def judge(self, data: HeldOutData) -> PoseErrors:
        g, em = data.g, data.models[self.name]
        Xl = np.where(data.deg[:, None, None], g.X, data.Xl)
        Yl = np.where(data.deg[:, None, None], g.Y, data.Yl)
        el, pl = errors(data.R, data.S, Xl, Yl)
        if em.from_field:
            pp, pe = local_vs_field(data.R, Xl, Yl, g.X, g.Y, data.preds["gp"])
        else:
            pp, pe = em.predict(data.dth)
        glob = data.models["global"]
        gpp, gpe = glob.predict(data.near)
        out = pose_errors(el, pl, pp, pe, em, data.deg, data.inside, data.near)
        og = glob.output(gpp, gpe, data.near)  # a fallback is predicted as global
        for a, b in ((out.p_pred_mm, og[0]), (out.eta_pred_rad, og[1]), (out.bound95_p_mm, og[2]),
                     (out.bound95_eta_rad, og[3])):
            a[data.deg] = b[data.deg]
        return out

    def at(self, state: Fitted, q: Array, model: RobotModel | None) -> AtJoints:
        raise TypeError("nearest-local corrects through the table's entries (calib.correct)")

    def validate(self, v: DocChecker, correctors: dict[str, object], n: int) -> None:
        """Nothing of its own: its calibrations are the table's entries, its error model the shared one."""


def _from_field(el: Array, pl: Array, pred: tuple[Array, Array], deg: np.ndarray, glob: ErrorModel,
                near: Array) -> tuple[ErrorModel, Array, Array]:
    """nearest-local's error model from the field (bound factors over its non-degenerate CV poses) and its
    CV predictions, a fallback predicted as the global calibration."""
    pp, pe = pred
    ok = ~deg
    em = calibrated(ErrorModel(from_field=True), pl[ok], el[ok], pp[ok], pe[ok])
    gp_, ge = glob.predict(near)
    return em, np.where(deg, gp_, pp), np.where(deg, ge, pe)


def _far(data: CVData) -> tuple[Array, Array, Array, Array, np.ndarray] | None:
    """The far cross-validation of dense data: each left-out group's poses from their N nearest poses
    outside the group; (distance to the nearest such pose, p, eta, distance to the local calibration's
    joint centre, degenerate)."""
    f = data.far
    if f is None:
        return None
    X, Y = np.empty((len(f.idx), 4, 4)), np.empty((len(f.idx), 4, 4))
    deg = np.zeros(len(f.idx), dtype=bool)
    dc = np.zeros(len(f.idx))
    for grp in np.unique(f.group):
        sel = np.flatnonzero(f.group == grp)
        keep = f.kept(int(grp))
        if len(keep) < data.N:
            deg[sel] = True
            X[sel], Y[sel] = data.g.X, data.g.Y
            continue
        he, nb = calibrate.dense_local(data.R, data.S, data.q, f.idx[sel], data.N, candidates=keep,
                                       solver=data.solver)
        X[sel], Y[sel], deg[sel] = he.X, he.Y, np.asarray(he.degenerate, dtype=bool)
        dc[sel] = centre_distance(data.q[f.idx[sel]], data.q[nb])
    X = np.where(deg[:, None, None], data.g.X, X)
    Y = np.where(deg[:, None, None], data.g.Y, Y)
    eta, p = errors(data.R[f.idx], data.S[f.idx], X, Y)
    return f.near, p, eta, dc, deg
