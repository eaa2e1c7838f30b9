"""The paper's metrics, vectorized: target errors (Eq. 4), relative-angle misalignment beta (Eq. 5),
deviation of local from global calibrations (Eq. 9, 10a-b), joint spread Delta theta (second Eq. 10),
the global-vs-local comparison of Sect. 5, and a holdout evaluation for dense data.

Radians and mm inside; `to_dict()` gives degrees and mm with unit-suffixed keys.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from calib import calibrate, handeye, se3, triplet
from calib.dataset import PoseSet
from calib.kinematics import RobotModel
from calib.se3 import Array
from calib.table import CalibrationTable
from calib.triplet import PlateGeometry

SIGMA_THRESHOLD_DEG = 0.04  # Fig. 13 of the paper


# ---- Eq. 4 ------------------------------------------------------------------------------------
def target_errors(R_t: ArrayLike, S_t: ArrayLike, X: ArrayLike, Y: ArrayLike) -> tuple[Array, Array]:
    """eta_k (rad) and p_k (mm) at target poses (K, 4, 4) for one (X, Y) or one per target (K, 4, 4)."""
    R_t, S_t = np.asarray(R_t, dtype=float), np.asarray(S_t, dtype=float)
    X, Y = np.asarray(X, dtype=float), np.asarray(Y, dtype=float)
    if X.ndim == 2:
        return handeye.residuals(R_t, S_t, X, Y)
    eta, p = handeye.residuals(R_t[:, None], S_t[:, None], X, Y)
    return eta[:, 0], p[:, 0]


# ---- Eq. 5 ------------------------------------------------------------------------------------
def quaternions(T: ArrayLike) -> Array:
    """Unit quaternions (..., 4), (x, y, z, w), of the rotation parts of transforms or rotation matrices.

    Shepperd's method (as scipy's Rotation.from_matrix, without its per-call object overhead): of the
    four unnormalised candidates, the one with the largest diagonal term is well conditioned."""
    R = np.asarray(T, dtype=float)[..., :3, :3]
    m = {f"{i}{j}": R[..., i, j] for i in range(3) for j in range(3)}
    tr = m["00"] + m["11"] + m["22"]
    a, b, c = m["21"] - m["12"], m["02"] - m["20"], m["10"] - m["01"]
    e, f, g = m["01"] + m["10"], m["02"] + m["20"], m["12"] + m["21"]
    cand = np.stack([
        np.stack([1.0 + 2.0 * m["00"] - tr, e, f, a], axis=-1),
        np.stack([e, 1.0 + 2.0 * m["11"] - tr, g, b], axis=-1),
        np.stack([f, g, 1.0 + 2.0 * m["22"] - tr, c], axis=-1),
        np.stack([a, b, c, 1.0 + tr], axis=-1),
    ], axis=-2)  # (..., 4, 4): candidate k has 4 q_k^2 (times a common factor) at position k
    k = np.argmax(np.stack([m["00"], m["11"], m["22"], tr], axis=-1), axis=-1)
    q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_angle(qa: ArrayLike, qb: ArrayLike) -> Array:
    """Angle (rad) of the rotation between unit quaternions, 4 atan2(|a - b|, |a + b|) with b's sign
    chosen on a's side: exact near zero, where 2 acos(|a.b|) loses half the digits."""
    qa, qb = np.asarray(qa, dtype=float), np.asarray(qb, dtype=float)
    s = np.where(np.einsum("...i,...i->...", qa, qb) < 0.0, -1.0, 1.0)[..., None]
    return 4.0 * np.arctan2(np.linalg.norm(qa - s * qb, axis=-1), np.linalg.norm(qa + s * qb, axis=-1))


def beta_pairs(R: ArrayLike, S: ArrayLike, i: ArrayLike, j: ArrayLike) -> Array:
    """beta_ij = phi_ij - omega_ij (Eq. 5c) for given index pairs; no hand-eye calibration needed."""
    return _beta_q(quaternions(R), quaternions(S), i, j)


def _beta_q(qR: Array, qS: Array, i: ArrayLike, j: ArrayLike) -> Array:
    """beta_ij from the quaternions of the flange and sensor poses."""
    i, j = np.asarray(i), np.asarray(j)
    return quat_angle(qS[i], qS[j]) - quat_angle(qR[i], qR[j])


def beta_all_pairs(R: ArrayLike, S: ArrayLike, block_pairs: int = 32_768) -> Array:
    """Strategy 1: beta of all J(J-1)/2 pairs i < j (rad), in triu row-major order.

    The angles come from Gram matrices of quaternion dot products (BLAS), as 2 acos|q_i.q_j|; pairs
    closer than 1 deg, where acos loses digits, are recomputed exactly."""
    return _beta_all_q(quaternions(R), quaternions(S), block_pairs)


def _beta_all_q(qR: Array, qS: Array, block_pairs: int = 32_768) -> Array:
    """beta_all_pairs from quaternions, by blocks of rows i against columns j > i only.

    Small blocks halve the work (the lower triangle is never formed) and keep each product below the
    size at which the BLAS starts threads, whose start-up and contention cost more than the product."""
    J = len(qR)
    if J < 2:
        return np.empty(0)
    rows = max(1, min(block_pairs // J, J - 1))
    tri = np.triu(np.ones((rows, J - 1), dtype=bool))  # in a block from row s, column c is pose s + 1 + c
    parts = []
    for start in range(0, J - 1, rows):  # loop over blocks of rows, not over pairs
        stop = min(start + rows, J - 1)
        upper = tri[: stop - start, : J - start - 1]
        dS = np.abs((qS[start:stop] @ qS[start + 1 :].T)[upper])  # |q_i.q_j| = cos of half the angle
        dR = np.abs((qR[start:stop] @ qR[start + 1 :].T)[upper])
        b = np.arccos(np.minimum(dS, 1.0))
        b -= np.arccos(np.minimum(dR, 1.0))
        b *= 2.0
        near = (dS > _COS_HALF_DEG) | (dR > _COS_HALF_DEG)
        if near.any():  # same row-major order as the masked values, so positions line up
            i, j = np.nonzero(upper)
            i, j = i[near] + start, j[near] + start + 1
            b[near] = quat_angle(qS[i], qS[j]) - quat_angle(qR[i], qR[j])
        parts.append(b)
    return np.concatenate(parts)


_COS_HALF_DEG = np.cos(np.radians(0.5))  # |q_i.q_j| above this: the pair is within 1 deg


def beta_target_pairs(R: ArrayLike, S: ArrayLike, poses: PoseSet) -> tuple[Array, Array, np.ndarray]:
    """Strategy 2: beta_kj (K, F) of each target with its own fiducials, their weights (K, F), and ids."""
    ids, tgt, members, weights = calibrate.group_members(poses)
    if np.any(tgt < 0):
        raise ValueError(f"targets {ids[tgt < 0].tolist()} have no target pose (fiducial 0)")
    return _beta_groups(quaternions(R), quaternions(S), tgt, members, weights), weights, ids


def _beta_groups(qR: Array, qS: Array, centre: np.ndarray, members: np.ndarray, weights: Array) -> Array:
    """beta (K, F) between each group's centre pose and its members, NaN at padding."""
    b = _beta_q(qR, qS, np.broadcast_to(centre[:, None], members.shape), members)
    return np.where(weights > 0, b, np.nan)


def group_sigma(qR: Array, qS: Array, centre: np.ndarray, members: np.ndarray, weights: Array) -> Array:
    """sigma_k (rad, Fig. 13): sample std of beta between each group's centre pose and its other members.

    qR, qS are the quaternions (J, 4) of all flange and sensor poses (see quaternions); centre (K,) is a
    pose index or -1, members (K, F) pose indices with weights (K, F). NaN where there is no centre or
    fewer than two members besides it. The table's sigma and the comparison's are this one function."""
    has_c = centre >= 0
    c = np.where(has_c, centre, members[:, 0])
    pw = (weights > 0) & (members != c[:, None])
    b = _beta_q(qR, qS, np.broadcast_to(c[:, None], members.shape), members)
    n = pw.sum(1)
    mean = np.where(pw, b, 0.0).sum(1) / np.maximum(n, 1)
    var = np.where(pw, (b - mean[:, None]) ** 2, 0.0).sum(1) / np.maximum(n - 1, 1)
    return np.where(has_c & (n > 1), np.sqrt(var), np.nan)


def sigma_per_target(R: ArrayLike, S: ArrayLike, poses: PoseSet) -> tuple[np.ndarray, Array]:
    """Target ids and sigma_k (rad): the sample std of beta_kj over target k's fiducials (Fig. 13).

    Targets without a target pose (or with fewer than two fiducials) get NaN."""
    ids, tgt, members, weights = calibrate.group_members(poses)
    return ids, group_sigma(quaternions(R), quaternions(S), tgt, members, weights)


# ---- Eq. 9 and 10 -----------------------------------------------------------------------------
def deviations(X_k: ArrayLike, Y_k: ArrayLike, X0: ArrayLike, Y0: ArrayLike) -> dict[str, Array]:
    """kappa_X, kappa_Y (rad, Eq. 9) and Delta x, Delta y (mm, Eq. 10a,b) of local vs global."""
    X_k, Y_k = np.asarray(X_k, dtype=float), np.asarray(Y_k, dtype=float)
    X0, Y0 = np.asarray(X0, dtype=float), np.asarray(Y0, dtype=float)
    return {
        "kappa_X_rad": se3.relative_angle(X_k[..., :3, :3], X0[:3, :3]),
        "kappa_Y_rad": se3.relative_angle(Y_k[..., :3, :3], Y0[:3, :3]),
        "dx_mm": np.linalg.norm(X_k[..., :3, 3] - X0[:3, 3], axis=-1),
        "dy_mm": np.linalg.norm(Y_k[..., :3, 3] - Y0[:3, 3], axis=-1),
    }


delta_theta = calibrate.delta_theta


# ---- the comparison of Sect. 5 ----------------------------------------------------------------
@dataclass
class Comparison:
    """Global vs local at each target (radians/mm); to_dict() is the report-ready summary."""

    target_ids: np.ndarray
    eta_global_rad: Array
    p_global_mm: Array
    eta_local_rad: Array
    p_local_mm: Array
    kappa_X_rad: Array
    kappa_Y_rad: Array
    dx_mm: Array
    dy_mm: Array
    delta_theta_rad: Array
    sigma_rad: Array
    sigma_threshold_rad: float
    beta_all_std_rad: float
    beta_target_std_rad: float
    n_pairs_all: int
    degenerate: np.ndarray
    rigid: dict | None = None

    @property
    def flagged(self) -> np.ndarray:
        return (self.sigma_rad > self.sigma_threshold_rad) | self.degenerate

    @property
    def local_worse(self) -> np.ndarray:
        """Targets whose (observable) local calibration does worse than the global one in eta or p."""
        worse = (self.eta_local_rad > self.eta_global_rad) | (self.p_local_mm > self.p_global_mm)
        return worse & ~self.degenerate

    def to_dict(self) -> dict:
        """Summary in degrees and mm. Local figures are over the non-degenerate targets only: a degenerate
        local solve is unobservable, its errors are no measure of the method (they are listed per target)."""
        deg = np.degrees
        ok = ~self.degenerate
        med = lambda a: float(np.nanmedian(a)) if np.size(a) else None  # noqa: E731
        return {
            "n_targets": len(self.target_ids),
            "eta_global_median_deg": med(deg(self.eta_global_rad)),
            "p_global_median_mm": med(self.p_global_mm),
            "eta_local_median_deg": med(deg(self.eta_local_rad[ok])),
            "p_local_median_mm": med(self.p_local_mm[ok]),
            # the global calibration on the same (observable) targets as the local medians
            "eta_global_median_same_deg": med(deg(self.eta_global_rad[ok])),
            "p_global_median_same_mm": med(self.p_global_mm[ok]),
            "n_local_worse": int(self.local_worse.sum()),
            "local_worse_targets": self.target_ids[self.local_worse].tolist(),
            "n_degenerate": int(self.degenerate.sum()),
            "degenerate_targets": self.target_ids[self.degenerate].tolist(),
            "flagged_targets": self.target_ids[self.flagged].tolist(),
            "sigma_threshold_deg": float(deg(self.sigma_threshold_rad)),
            "beta_all_pairs_std_deg": float(deg(self.beta_all_std_rad)),
            "beta_target_pairs_std_deg": float(deg(self.beta_target_std_rad)),
            "n_pairs_all": self.n_pairs_all,
            "kappa_X_median_deg": med(deg(self.kappa_X_rad[ok])),
            "kappa_Y_median_deg": med(deg(self.kappa_Y_rad[ok])),
            "dx_median_mm": med(self.dx_mm[ok]),
            "dy_median_mm": med(self.dy_mm[ok]),
            "delta_theta_median_deg": med(deg(self.delta_theta_rad)),
            "rigid_body": self.rigid,
            "targets": [
                {"target": int(t), "eta_global_deg": float(deg(eg)), "p_global_mm": float(pg),
                 "eta_local_deg": float(deg(el)), "p_local_mm": float(pl),
                 "sigma_deg": None if np.isnan(s) else float(deg(s)),
                 "delta_theta_deg": float(deg(dt)), "flagged": bool(f), "degenerate": bool(dg)}
                for t, eg, pg, el, pl, s, dt, f, dg in zip(
                    self.target_ids, self.eta_global_rad, self.p_global_mm, self.eta_local_rad,
                    self.p_local_mm, self.sigma_rad, self.delta_theta_rad, self.flagged, self.degenerate,
                    strict=True)
            ],
        }


def rigid_summary(smr_mm: ArrayLike) -> dict:
    """Rigid-body check of the SMR triplets (Figs. 6-7) in report units."""
    rb = triplet.rigid_body(smr_mm)
    return {
        "distance_mean_mm": np.asarray(rb.mean_mm).tolist(),
        "distance_std_mm": np.asarray(rb.std_mm).tolist(),
        "std_over_mean": np.asarray(rb.ratio).tolist(),
        "psi_median_deg": float(np.degrees(rb.psi_median_rad)),
        "n_psi_outliers": int(np.size(rb.outliers)),
    }


def compare(
    poses: PoseSet,
    model: RobotModel,
    solver: calibrate.Solver = "shah",
    *,
    sigma_threshold_deg: float = SIGMA_THRESHOLD_DEG,
    plate: PlateGeometry | None = None,
) -> Comparison:
    """The paper's experiment on a target campaign: global from all fiducials vs each target's local."""
    sol = calibrate.solve_campaign(poses, model, plate, solver=solver)
    return comparison_of(sol, sigma_threshold_deg=sigma_threshold_deg)


def build_and_compare(
    poses: PoseSet,
    model: RobotModel,
    plate: PlateGeometry | None = None,
    *,
    solver: calibrate.Solver = "shah",
    loss: str = "linear",
    f_scale: float = 1.0,
    provenance: dict | str | None = None,
    sigma_threshold_deg: float = SIGMA_THRESHOLD_DEG,
    end_effector: str = "",
) -> tuple[CalibrationTable, Comparison]:
    """calibrate.build_table and compare from one solve: (CalibrationTable, Comparison)."""
    sol = calibrate.solve_campaign(poses, model, plate, solver=solver, loss=loss, f_scale=f_scale)
    tab = calibrate.table_of(sol, model, plate, provenance=provenance,
                             sigma_threshold_deg=sigma_threshold_deg, end_effector=end_effector)
    return tab, comparison_of(sol, sigma_threshold_deg=sigma_threshold_deg)


def comparison_of(sol: calibrate.CampaignSolution, *, sigma_threshold_deg: float = SIGMA_THRESHOLD_DEG
                  ) -> Comparison:
    """The comparison of Sect. 5 from an already solved campaign."""
    poses, R, g, loc = sol.poses, sol.R, sol.g, sol.local
    if np.any(loc.target_index < 0):
        raise ValueError(f"targets {loc.target_ids[loc.target_index < 0].tolist()} have no target pose")
    ti = loc.target_index
    eg, pg = target_errors(R[ti], poses.S[ti], g.X, g.Y)
    el, pl = target_errors(R[ti], poses.S[ti], loc.he.X, loc.he.Y)
    dev = deviations(loc.he.X, loc.he.Y, g.X, g.Y)
    b2 = _beta_groups(sol.q_R, sol.q_S, ti, loc.members, loc.weights)
    b1 = _beta_all_q(sol.q_R[sol.fiducials], sol.q_S[sol.fiducials])
    dth = delta_theta(poses.q_rad[ti], poses.q_rad[loc.members], loc.weights)
    return Comparison(
        target_ids=loc.target_ids.copy(), eta_global_rad=eg, p_global_mm=pg, eta_local_rad=el, p_local_mm=pl,
        kappa_X_rad=dev["kappa_X_rad"], kappa_Y_rad=dev["kappa_Y_rad"],
        dx_mm=dev["dx_mm"], dy_mm=dev["dy_mm"],
        delta_theta_rad=dth, sigma_rad=sol.sigma_rad.copy(),  # the table holds the same sigma
        sigma_threshold_rad=float(np.radians(sigma_threshold_deg)),
        beta_all_std_rad=float(np.std(b1, ddof=1)) if len(b1) > 1 else float("nan"),
        beta_target_std_rad=float(np.nanstd(b2[loc.weights > 0], ddof=1)),
        n_pairs_all=len(b1),
        degenerate=np.asarray(loc.he.degenerate, dtype=bool),
        rigid=None if poses.smr_mm is None else rigid_summary(poses.smr_mm),
    )


# ---- holdout on dense data --------------------------------------------------------------------
@dataclass
class Holdout:
    """Errors at H held-out poses: global (from all other poses) vs local (N nearest other poses)."""

    test_index: np.ndarray
    eta_global_rad: Array
    p_global_mm: Array
    eta_local_rad: Array
    p_local_mm: Array
    delta_theta_rad: Array
    degenerate: np.ndarray

    def to_dict(self) -> dict:
        ok = ~self.degenerate
        med_eta = float(np.degrees(np.median(self.eta_local_rad[ok]))) if ok.any() else None
        worse = (self.eta_local_rad > self.eta_global_rad) | (self.p_local_mm > self.p_global_mm)
        return {
            "n_test": len(self.test_index),
            "eta_global_median_deg": float(np.degrees(np.median(self.eta_global_rad))),
            "p_global_median_mm": float(np.median(self.p_global_mm)),
            "eta_local_median_deg": med_eta,
            "p_local_median_mm": float(np.median(self.p_local_mm[ok])) if ok.any() else None,
            # the global calibration on the same (observable) poses as the local medians
            "eta_global_median_same_deg": _median_or_none(np.degrees(self.eta_global_rad[ok])),
            "p_global_median_same_mm": _median_or_none(self.p_global_mm[ok]),
            "n_local_worse": int((worse & ok).sum()),
            "n_degenerate": int(self.degenerate.sum()),
            "delta_theta_median_deg": float(np.degrees(np.median(self.delta_theta_rad))),
        }


def _median_or_none(a: Array) -> float | None:
    return float(np.median(a)) if np.size(a) else None


def holdout_evaluation(poses: PoseSet, model: RobotModel, H: int, seed: int = 0, N: int = 16) -> Holdout:
    """H random test poses; global from all others; each test pose's local from its N nearest others."""
    if not 0 < H <= len(poses) - max(N, 3):
        raise ValueError(f"holdout of {H} poses needs at least {H + max(N, 3)} poses, have {len(poses)}")
    rng = np.random.default_rng(seed)
    test = np.sort(rng.choice(len(poses), size=H, replace=False))
    train = np.setdiff1d(np.arange(len(poses)), test)
    R = model.fk(poses.q_rad)
    g = calibrate.global_calibration(R, poses.S, np.isin(np.arange(len(poses)), train))
    he, nb = calibrate.dense_local(R, poses.S, poses.q_rad, test, N, candidates=train)
    eg, pg = target_errors(R[test], poses.S[test], g.X, g.Y)
    el, pl = target_errors(R[test], poses.S[test], he.X, he.Y)
    dth = delta_theta(poses.q_rad[test], poses.q_rad[nb])
    return Holdout(test, eg, pg, el, pl, dth, np.asarray(he.degenerate, dtype=bool))
