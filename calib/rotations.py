"""Averages of rotations.

The paper (Sect. 4.2, Eq. 8) averages the orientations C_j of the registered SMR triplets "as in [35]":
Moakher (2002), "Means and averaging in the group of rotations", SIAM J. Matrix Anal. Appl. 24(1).
Moakher's Riemannian (geodesic, Karcher) mean minimises sum_j w_j d(M, R_j)^2 with d the rotation
angle of M^T R_j; it differs from the chordal (projected arithmetic) mean once the spread is large or
skewed. It is computed here by the fixed-point iteration M <- M exp(mean_j w_j log(M^T R_j)), started at
the chordal mean, batched over leading axes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from calib import se3
from calib.se3 import Array


def chordal_mean(R: ArrayLike, weights: ArrayLike | None = None) -> Array:
    """Projected arithmetic mean of rotations (..., J, 3, 3): the nearest rotation to sum_j w_j R_j."""
    R = np.asarray(R, dtype=float)
    return _chordal(R, mean_weights(R, weights))


def _chordal(R: Array, w: Array) -> Array:
    """chordal_mean with checked, normalised weights."""
    return se3.project_to_so3(np.einsum("...j,...jab->...ab", w, R))


def karcher_mean(
    R: ArrayLike, weights: ArrayLike | None = None, tol: float = 1e-12, max_iter: int = 50
) -> Array:
    """Geodesic (Karcher, Riemannian L2) mean of rotations (..., J, 3, 3) → (..., 3, 3).

    weights (..., J) need not be normalised; 0 drops a pose (padded groups). A group with no weight at
    all gets the identity. tol is the norm (radians) of the last update at which iteration stops.
    """
    R = np.asarray(R, dtype=float)
    w = mean_weights(R, weights)
    M = _chordal(R, w)
    for _ in range(max_iter):
        # log(M^T R_j) in the tangent space at M; weighted mean is the Newton step of Moakher's Eq. (3.12)
        v = se3.rotvec_of(np.swapaxes(M, -1, -2)[..., None, :, :] @ R)
        step = np.einsum("...j,...ja->...a", w, v)
        M = M @ se3.exp_so3(step)
        if np.max(np.linalg.norm(step, axis=-1), initial=0.0) < tol:
            break
    return M


def psi_angles(R: ArrayLike, mean: ArrayLike) -> Array:
    """Angles (..., J) in radians of R_j mean^T (the paper's Eq. 8 deviations psi_j)."""
    R = np.asarray(R, dtype=float)
    return se3.rotation_angle(R @ np.swapaxes(np.asarray(mean, dtype=float), -1, -2)[..., None, :, :])


def mean_weights(R: Array, weights: ArrayLike | None) -> Array:
    """The weights of chordal_mean and karcher_mean: normalised to sum 1 per group; all-zero groups become
    uniform zeros (identity mean)."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must be (..., J, 3, 3), got shape {R.shape}")
    shape = R.shape[:-2]
    w = np.ones(shape) if weights is None else np.broadcast_to(np.asarray(weights, dtype=float), shape)
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("rotation weights must be finite and non-negative")
    total = w.sum(axis=-1, keepdims=True)
    return np.where(total > 0, w / np.where(total > 0, total, 1.0), 0.0)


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
    return se3.floats(q / np.linalg.norm(q, axis=-1, keepdims=True))


def quat_angle(qa: ArrayLike, qb: ArrayLike) -> Array:
    """Angle (rad) of the rotation between unit quaternions, 4 atan2(|a - b|, |a + b|) with b's sign
    chosen on a's side: exact near zero, where 2 acos(|a.b|) loses half the digits."""
    qa, qb = np.asarray(qa, dtype=float), np.asarray(qb, dtype=float)
    s = np.where(np.einsum("...i,...i->...", qa, qb) < 0.0, -1.0, 1.0)[..., None]
    angle = 4.0 * np.arctan2(np.linalg.norm(qa - s * qb, axis=-1), np.linalg.norm(qa + s * qb, axis=-1))
    return se3.floats(angle)
