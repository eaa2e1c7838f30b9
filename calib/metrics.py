"""The paper's metrics, vectorized: target errors (Eq. 4), relative-angle misalignment beta (Eq. 5),
deviation of local from global calibrations (Eq. 9, 10a-b), joint spread Delta theta (second Eq. 10),
the global-vs-local comparison of Sect. 5, and a holdout evaluation for dense data.

Radians and mm inside; `to_dict()` gives degrees and mm with unit-suffixed keys.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from calib import handeye, se3, triplet
from calib.dataset import PoseSet, group_members
from calib.errors import DataError
from calib.kinematics import joint_distance
from calib.rotations import quat_angle, quaternions
from calib.se3 import Array
from calib.summaries import RigidBodySummary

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
def _beta_q(qR: Array, qS: Array, i: ArrayLike, j: ArrayLike) -> Array:
    """beta_ij from the quaternions of the flange and sensor poses."""
    i, j = np.asarray(i), np.asarray(j)
    return _quat_angle_at(qS, i, j) - _quat_angle_at(qR, i, j)


def _quat_angle_at(q: Array, i: np.ndarray, j: np.ndarray) -> Array:
    """quat_angle(q[i], q[j]) (i, j broadcast), bit for bit, on the components of the quaternions: its
    norms over 4 numbers, summed in order as numpy's norm sums them, without the slow tiny reductions."""
    qa, qb = q[i], q[j]
    s = np.where(np.einsum("...i,...i->...", qa, qb) < 0.0, -1.0, 1.0)  # its sign choice, as it makes it
    qT = np.ascontiguousarray(q.T)
    a, b = qT[:, i], s * qT[:, j]
    d, e = a - b, a + b
    nd = np.sqrt(((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2]) + d[3] * d[3])
    ne = np.sqrt(((e[0] * e[0] + e[1] * e[1]) + e[2] * e[2]) + e[3] * e[3])
    return se3.floats(4.0 * np.arctan2(nd, ne))


def beta_all_pairs(R: ArrayLike, S: ArrayLike, block_pairs: int = 32_768) -> Array:
    """Strategy 1: beta of all J(J-1)/2 pairs i < j (rad), in triu row-major order.

    The angles come from Gram matrices of quaternion dot products (BLAS), as 2 acos|q_i.q_j|; pairs
    closer than 1 deg, where acos loses digits, are recomputed exactly."""
    return beta_all_pairs_q(quaternions(R), quaternions(S), block_pairs)


def beta_all_pairs_q(qR: Array, qS: Array, block_pairs: int = 32_768) -> Array:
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
    ids, tgt, members, weights = group_members(poses)
    if np.any(tgt < 0):
        raise DataError(f"targets {ids[tgt < 0].tolist()} have no target pose (fiducial 0)")
    return beta_groups(quaternions(R), quaternions(S), tgt, members, weights), weights, ids


def beta_groups(qR: Array, qS: Array, centre: np.ndarray, members: np.ndarray, weights: Array) -> Array:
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
    b = _beta_q(qR, qS, c[:, None], members)  # the centre's quaternions broadcast, not gathered F times
    n = pw.sum(1)
    mean = np.where(pw, b, 0.0).sum(1) / np.maximum(n, 1)
    var = np.where(pw, (b - mean[:, None]) ** 2, 0.0).sum(1) / np.maximum(n - 1, 1)
    return np.where(has_c & (n > 1), np.sqrt(var), np.nan)


def sigma_per_target(R: ArrayLike, S: ArrayLike, poses: PoseSet) -> tuple[np.ndarray, Array]:
    """Target ids and sigma_k (rad): the sample std of beta_kj over target k's fiducials (Fig. 13).

    Targets without a target pose (or with fewer than two fiducials) get NaN."""
    ids, tgt, members, weights = group_members(poses)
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




def rigid_summary(smr_mm: ArrayLike) -> RigidBodySummary:
    """Rigid-body check of the SMR triplets (Figs. 6-7) in report units."""
    rb = triplet.rigid_body(smr_mm)
    return {
        "distance_mean_mm": np.asarray(rb.mean_mm).tolist(),
        "distance_std_mm": np.asarray(rb.std_mm).tolist(),
        "std_over_mean": np.asarray(rb.ratio).tolist(),
        "psi_median_deg": float(np.degrees(rb.psi_median_rad)),
        "n_psi_outliers": int(np.size(rb.outliers)),
    }


def delta_theta(q_centre: ArrayLike, q_members: ArrayLike, weights: ArrayLike | None = None) -> Array:
    """Delta theta_k of the paper (second Eq. 10), radians: (1/F) sum_j sum_n |q_k(n) - q_kj(n)| over the
    F members of each group (centre (..., n), members (..., F, n)). The paper's 1/16 is 1/F for its 16
    fiducials; dividing by the actual count keeps groups with fewer fiducials comparable."""
    d = joint_distance(q_members, np.asarray(q_centre, dtype=float)[..., None, :])
    w = np.ones(d.shape) if weights is None else np.asarray(weights, dtype=float)
    return se3.floats((d * w).sum(-1) / w.sum(-1))
