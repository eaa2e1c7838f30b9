"""Batched rigid transforms as (..., 4, 4) float64 arrays; translations in mm, angles in radians.

Everything here broadcasts over leading axes so that callers never loop over poses.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]


def floats(x: ArrayLike) -> Array:
    """x as a float64 array (no copy when it is one): the typed result of numpy expressions."""
    return np.asarray(x, dtype=np.float64)


def bools(x: ArrayLike) -> Mask:
    """x as a bool array (no copy when it is one)."""
    return np.asarray(x, dtype=np.bool_)


def make(R: ArrayLike, t: ArrayLike) -> Array:
    """Homogeneous transforms from rotations (..., 3, 3) and translations (..., 3)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def identity(n: int | None = None) -> Array:
    """One identity transform, or a stack of n."""
    return np.eye(4) if n is None else np.tile(np.eye(4), (n, 1, 1))


def inv(T: ArrayLike) -> Array:
    """Inverse of rigid transforms, using R^T rather than a general matrix inverse."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def apply(T: ArrayLike, p: ArrayLike) -> Array:
    """Apply transforms (..., 4, 4) to points (..., 3)."""
    T = np.asarray(T, dtype=float)
    return floats(np.einsum("...ij,...j->...i", T[..., :3, :3], np.asarray(p, dtype=float)) + T[..., :3, 3])


def rotation_angle(R: ArrayLike) -> Array:
    """Angle of rotation matrices (..., 3, 3) in radians, robust near 0 and pi (Eq. 7 of the paper).

    Uses atan2(|vee(R - R^T)|/2, (tr R - 1)/2) rather than arccos, which loses precision for the
    hundredth-of-a-degree angles this project lives on.
    """
    R = np.asarray(R, dtype=float)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1
    )
    s = np.linalg.norm(w, axis=-1) / 2.0
    return floats(np.arctan2(s, c))


def relative_angle(Ra: ArrayLike, Rb: ArrayLike) -> Array:
    """Angle of Ra Rb^T: the rotation taking frame b onto frame a."""
    Ra = np.asarray(Ra, dtype=float)
    Rb = np.asarray(Rb, dtype=float)
    return rotation_angle(Ra @ np.swapaxes(Rb, -1, -2))


def project_to_so3(M: ArrayLike) -> Array:
    """Nearest rotation matrices (Frobenius) to (..., 3, 3) matrices, via SVD with det fixed to +1."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-1])
    D[..., -1] = d
    return floats((U * D[..., None, :]) @ Vt)


def from_rotvec(rotvec: ArrayLike, t: ArrayLike | None = None) -> Array:
    """Transforms from rotation vectors (..., 3) in radians and optional translations (..., 3) in mm."""
    rv = np.asarray(rotvec, dtype=float)
    R = Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(rv.shape[:-1] + (3, 3))
    return make(R, np.zeros(rv.shape) if t is None else t)


def to_rotvec(T: ArrayLike) -> Array:
    """Rotation vectors (..., 3) in radians of the rotation parts of transforms or rotation matrices."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    return floats(Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,)))


def exp_so3(w: ArrayLike) -> Array:
    """Rodrigues' formula, batched: rotation vectors (..., 3) → matrices (..., 3, 3).

    Pure numpy (no scipy object construction) because it sits inside solver inner loops.
    """
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-8
    th_safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th_safe) / th_safe)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th_safe)) / th_safe**2)
    return floats(np.eye(3) + a * K + b * (K @ K))


def skew(w: ArrayLike) -> Array:
    """Skew-symmetric matrices (..., 3, 3) of vectors (..., 3)."""
    w = np.asarray(w, dtype=float)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    return K


def rotvec_of(R: ArrayLike) -> Array:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3); pure numpy, accurate away from pi.

    For the small corrections of solver iterations; use to_rotvec (scipy) where angles near pi matter.
    """
    R = np.asarray(R, dtype=float)
    w = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1
    )
    s = np.linalg.norm(w, axis=-1) / 2.0
    th = np.arctan2(s, (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0)
    scale = np.where(s < 1e-12, 0.5, th / np.where(s < 1e-12, 1.0, 2.0 * s))
    return w * scale[..., None]
