"""Hand-eye (robot-world) calibration R_j X ≈ Y S_j: the paper's Eqs. 1, 3a, 3b and 4.

R_j flange pose in the robot base (forward kinematics), X flange → end effector, Y sensor → robot base,
S_j end effector in the sensor frame.

shah: the closed form of Shah (2013), "Solving the robot-world/hand-eye calibration problem using the
Kronecker product", J. Mech. Robot. 5(3). From R_j X = Y S_j, Y = R_j X S_j^T, and with column-major
vec(A B C) = (C^T ⊗ A) vec(B):  vec(Y) = (S_j ⊗ R_j) vec(X). Summed over poses, K = sum_j w_j S_j ⊗ R_j
satisfies K vec(X) = W vec(Y): vec(X), vec(Y) are the leading right/left singular vectors of K. X is
scaled to det +1 and projected on SO(3); Y is then the orthogonal Procrustes fit of sum_j w_j R_j X S_j^T.
The translations solve Eq. 3b, R_j x - y = Y s_j - r_j, by linear least squares (6x6 normal equations).
Everything is batched over leading axes (groups), padded groups carry weight 0.

Observability: if all relative rotations R_i^-1 R_j share one axis a (flange frame), the rotation about
a and the translation along a are not determined; with nearly identical rotations nothing is. Such
problems are reported (DegenerateCalibration / flags) instead of returning a silently wrong answer.

refine: joint nonlinear least squares (scipy least_squares) over X and Y on raw SMR points or on 6-DOF
residuals; positions then also fix rotations that the decoupled closed form leaves weak.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from calib import se3
from calib.errors import DataError
from calib.rotations import chordal_mean, mean_weights
from calib.se3 import Array
from calib.triplet import PlateGeometry

TRANSLATION_RCOND = 1e-9  # eigenvalue ratio of the translation normal equations at which a direction is lost
MAX_TRANSLATION_MM = 1e6  # 10x the readers' plausible range (calib.fileio.POSITION_LIMIT_MM)
MIN_ROTATION_DEG = 0.5  # rms relative rotation below which no rotation is observable


class DegenerateCalibration(DataError):
    """The poses cannot determine X and Y; `direction` is the unobservable axis (flange frame) if known."""

    def __init__(self, message: str, direction: ArrayLike | None = None) -> None:
        super().__init__(message)
        self.direction = None if direction is None else np.asarray(direction, dtype=float)


@dataclass
class HandEye:
    """Solutions X (..., 4, 4), Y (..., 4, 4) with their fit quality over the poses used."""

    X: Array
    Y: Array
    rot_rms_rad: Array
    pos_rms_mm: Array
    n_poses: np.ndarray
    degenerate: np.ndarray
    reasons: list[str]
    method: str
    directions: Array | None = None  # (..., 3) unobservable axis in the flange frame, NaN where none


# ---- inputs ---------------------------------------------------------------------------------------
def _inputs(R: ArrayLike, S: ArrayLike, weights: ArrayLike | None) -> tuple[Array, Array, Array]:
    R = np.asarray(R, dtype=float)
    S = np.asarray(S, dtype=float)
    if R.ndim < 3 or R.shape[-2:] != (4, 4) or S.shape != R.shape:
        raise ValueError(f"R and S must both be (..., J, 4, 4); got R {R.shape}, S {S.shape}")
    bounds = [_abs_max(R), _abs_max(S)]  # (translation, rotation entry) each; NaN/inf propagate
    if not np.all(np.isfinite(bounds)):
        raise DataError("R and S contain non-finite values")
    # LAPACK's eigh/SVD may never return on values near the float range: bound them (mm, a tracker reads
    # up to ~80 m; the rotation blocks are near-orthonormal, |entry| <= 1 + noise)
    for name, (t, M) in zip(("R", "S"), bounds, strict=True):
        if t > MAX_TRANSLATION_MM or M > 1.5:
            raise DataError(f"{name} holds implausible transforms (|t| up to {t:.3g} mm, rotation "
                             f"entries up to {M:.3g}): translations must be within "
                             f"±{MAX_TRANSLATION_MM:g} mm")
    w = np.ones(R.shape[:-2]) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != R.shape[:-2]:
        raise ValueError(f"weights must be {R.shape[:-2]}, got {w.shape}")
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("weights must be finite and non-negative")
    return R, S, w


def _abs_max(T: Array) -> tuple[float, float]:
    """max |t| and max |rotation entry| of transforms (..., 4, 4) (0 when empty; NaN if any entry is).

    Column maxima and minima of rows of k transforms (k up to 16, as divides their number), folded to
    16: reductions over many short blocks are slow."""
    if T.size == 0:
        return 0.0, 0.0
    n = T.size // 16
    k = next(k for k in (16, 8, 4, 2, 1) if n % k == 0)
    flat = T.reshape(-1, 16 * k)
    m = np.maximum(flat.max(axis=0), -flat.min(axis=0)).reshape(k, 16).max(axis=0).reshape(4, 4)
    if not np.isfinite(m).all():  # NaN or inf anywhere (the homogeneous row included)
        return float("nan"), float("nan")
    return float(m[:3, 3].max()), float(m[:3, :3].max())


def _rmul(A: Array, M: Array) -> Array:
    """A_j @ M for stacks A (..., J, k, k), M (..., k, k): one (Jk, k) @ (k, k) product per problem.

    numpy's broadcast matmul of many tiny matrices is several times slower than this reshaped form.
    """
    return (A.reshape(A.shape[:-3] + (-1, A.shape[-1])) @ M).reshape(A.shape)


def _lmul(M: Array, A: Array) -> Array:
    """M @ A_j for stacks A (..., J, k, k), M (..., k, k)."""
    return np.swapaxes(_rmul(np.swapaxes(A, -1, -2), np.swapaxes(M, -1, -2)), -1, -2)


def _fmt(v: Array) -> str:
    return "[" + ", ".join(f"{x:.2f}" for x in v) + "]"


# ---- observability of the rotation part ------------------------------------------------------------
def rotation_spread(R: ArrayLike, weights: ArrayLike | None = None) -> tuple[Array, Array, Array]:
    """How widely the flange rotations (..., J, 3|4, 3|4) differ, from the scatter of log(M^T R_j).

    M is the chordal mean. Returns (rms angle (...,) rad, axis spread (...,) rad = atan(sqrt(l2/l1)) of
    the scatter eigenvalues l1 >= l2, dominant axis (..., 3) in the flange frame).
    """
    rms, spread, axis, _ = _spread(R, weights)
    return rms, spread, axis


def _spread(R: ArrayLike, weights: ArrayLike | None = None, Rc: Array | None = None
            ) -> tuple[Array, Array, Array, Array]:
    """rotation_spread and the chordal mean M it is measured from (Rc: R's _components if at hand)."""
    R = np.asarray(R, dtype=float)[..., :3, :3]
    w = np.ones(R.shape[:-2]) if weights is None else np.asarray(weights, dtype=float)
    W = np.maximum(w.sum(axis=-1), 1e-300)
    if R.ndim == 4 and R.shape[1] <= R.shape[0]:  # many small groups: see _grouped_scatter
        M, C = _grouped_scatter(R, w, _components(R) if Rc is None else Rc)
    else:
        M = chordal_mean(R, w)
        v = se3.rotvec_of(_lmul(np.swapaxes(M, -1, -2), R))
        C = np.einsum("...j,...ja,...jb->...ab", w, v, v)
    lam, vec = np.linalg.eigh(C / W[..., None, None])
    lam = np.maximum(lam, 0.0)
    rms = np.sqrt(lam.sum(axis=-1))
    spread = np.arctan2(np.sqrt(lam[..., 1]), np.sqrt(lam[..., 2]))
    return rms, spread, _canonical(vec[..., :, 2]), M


def _grouped_scatter(R: Array, w: Array, Rc: Array) -> tuple[Array, Array]:
    """chordal_mean M (B, 3, 3) of R (B, J, 3, 3) (Rc: its _components) and the scatter
    sum_j w_j v_j v_j^T (B, 3, 3) of v_j = log(M^T R_j) (se3.rotvec_of), on components summed pose by
    pose: einsum's values, bit for bit."""
    wT = np.ascontiguousarray(w.T)  # (J, B)
    wn = np.ascontiguousarray(mean_weights(R, w).T)
    M = _project(_sum_poses(wn * Rc).transpose(2, 0, 1))
    Q = _components(_lmul(np.swapaxes(M, -1, -2), R))  # (3, 3, J, B)
    u = [Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]]
    s = np.sqrt((u[0] * u[0] + u[1] * u[1]) + u[2] * u[2]) / 2.0
    th = np.arctan2(s, (((Q[0, 0] + Q[1, 1]) + Q[2, 2]) - 1.0) / 2.0)
    small = s < 1e-12
    scale = np.where(small, 0.5, th / np.where(small, 1.0, 2.0 * s))
    v = np.stack([c * scale for c in u])  # (3, J, B)
    C = _sum_poses((wT * v)[:, None] * v[None])  # (3, 3, B)
    return M, C.transpose(2, 0, 1)


def _canonical(axis: Array) -> Array:
    """Sign convention for reported axes: largest component positive."""
    k = np.argmax(np.abs(axis), axis=-1)
    s = np.sign(np.take_along_axis(axis, k[..., None], axis=-1))
    return axis * np.where(s == 0, 1.0, s)


# ---- the closed form -------------------------------------------------------------------------------
def shah(
    R: ArrayLike,
    S: ArrayLike,
    weights: ArrayLike | None = None,
    on_degenerate: Literal["raise", "flag"] = "raise",
    min_axis_spread_deg: float = 2.0,
    *,
    min_rotation_deg: float = MIN_ROTATION_DEG,
    translation_rcond: float = TRANSLATION_RCOND,
) -> HandEye:
    """Shah's Kronecker solution of R_j X = Y S_j for R, S (..., J, 4, 4), batched over leading axes.

    weights (..., J) >= 0 (0 drops a pose). on_degenerate="raise" raises DegenerateCalibration for the
    first degenerate problem; "flag" returns every solution with degenerate/reasons set (the translation
    along an unobservable axis is then set so that the tool offset has no component along it).
    """
    _check_mode(on_degenerate)
    R, S, w = _inputs(R, S, weights)
    return _shah(R, S, w, weights is None, on_degenerate, min_axis_spread_deg, min_rotation_deg,
                 translation_rcond)


def shah_groups(
    R: ArrayLike,
    S: ArrayLike,
    members: ArrayLike,
    on_degenerate: Literal["raise", "flag"] = "raise",
    min_axis_spread_deg: float = 2.0,
    *,
    min_rotation_deg: float = MIN_ROTATION_DEG,
    translation_rcond: float = TRANSLATION_RCOND,
) -> HandEye:
    """shah(R[members], S[members]) for poses R, S (n, 4, 4) and groups members (..., J) of indices into
    them (dense tables: every pose in ~16 groups), the poses in a group checked once, not once per group."""
    _check_mode(on_degenerate)
    R, S = np.asarray(R, dtype=float), np.asarray(S, dtype=float)
    if R.ndim != 3 or S.shape != R.shape:
        raise ValueError(f"shah_groups takes one set of poses R, S (n, 4, 4), got R {R.shape}, S {S.shape}")
    idx = np.asarray(members, dtype=np.intp)
    used = np.zeros(len(R), dtype=bool)
    used[idx] = True
    _inputs(R[used], S[used], None)
    return _shah(R[idx], S[idx], np.ones(idx.shape), True, on_degenerate, min_axis_spread_deg,
                 min_rotation_deg, translation_rcond)


def _check_mode(on_degenerate: str) -> None:
    if on_degenerate not in ("raise", "flag"):
        raise ValueError(f"on_degenerate must be 'raise' or 'flag', got {on_degenerate!r}")


def _shah(R: Array, S: Array, w: Array, unit: bool, on_degenerate: str, min_axis_spread_deg: float,
          min_rotation_deg: float, translation_rcond: float) -> HandEye:
    """shah on checked inputs; unit: every weight is 1."""
    lead = R.shape[:-3]
    J = R.shape[-3]
    if J == 0 or 0 in lead:
        raise DegenerateCalibration(f"degenerate hand-eye calibration: no poses (R has shape {R.shape})")
    R = R.reshape((-1, J, 4, 4))
    S = S.reshape((-1, J, 4, 4))
    w = w.reshape((-1, J))
    B = len(R)
    Rr, Sr = R[..., :3, :3], S[..., :3, :3]
    W = w.sum(axis=-1)
    n = np.count_nonzero(w > 0, axis=-1)

    # rotations: K vec(X) = W vec(Y) with K = sum_j w_j S_j ⊗ R_j (column-major vec)
    # (a stacked matmul over the pose axis, then the Kronecker index order (a, c), (b, d))
    Rrc, Src = np.ascontiguousarray(Rr), np.ascontiguousarray(Sr)  # the copies the reshapes would make
    wS = Src if unit else w[..., None, None] * Src  # unit weights: the products would change no value
    K = np.swapaxes(wS.reshape(B, J, 9), -1, -2) @ Rrc.reshape(B, J, 9)
    K = K.reshape(B, 3, 3, 3, 3).transpose(0, 1, 3, 2, 4).reshape(B, 9, 9)
    # leading right singular vector = top eigenvector of K^T K (a 9x9 eigh is much cheaper than an SVD)
    _, E = np.linalg.eigh(np.swapaxes(K, -1, -2) @ K)
    Xm = E[:, :, -1].reshape(B, 3, 3).transpose(0, 2, 1)  # un-vec (column-major)
    det = np.linalg.det(Xm)
    Xm = Xm * (np.sign(det) / np.cbrt(np.maximum(np.abs(det), 1e-300)))[:, None, None]
    Xr = _project(Xm)
    # Y: orthogonal Procrustes fit of sum_j w_j R_j X S_j^T (the sum as one (3, 3J) @ (3J, 3) product)
    A = _rmul(Rrc, Xr) if unit else w[..., None, None] * _rmul(Rrc, Xr)
    Yr = _project(
        A.transpose(0, 2, 1, 3).reshape(B, 3, 3 * J) @ Sr.transpose(0, 1, 3, 2).reshape(B, 3 * J, 3)
    )

    # translations: [R_j, -I] [x; y] = Y s_j - r_j, normal equations per problem
    # many small groups: the flange poses' rotation and translation entries, each contiguous (see _components)
    Rc = _components(R[..., :3, :]) if J <= B else None
    sumRt, g = _translation_sums(Rr, R[..., :3, 3], S[..., :3, 3], Yr, w, Rc)
    N = np.zeros((B, 6, 6))
    N[:, :3, :3] = W[:, None, None] * np.eye(3)
    N[:, 3:, 3:] = W[:, None, None] * np.eye(3)
    N[:, :3, 3:] = -sumRt
    N[:, 3:, :3] = -np.swapaxes(sumRt, -1, -2)
    lam, V = np.linalg.eigh(N)  # ascending
    lmax = np.maximum(lam[:, -1], 1e-300)
    keep = lam > translation_rcond * lmax[:, None]
    coef = np.where(keep, np.einsum("bki,bk->bi", V, g) / np.where(keep, lam, 1.0), 0.0)
    sol = np.einsum("bki,bi->bk", V, coef)
    # a lost direction v = (a, R a): choose its amount so that x has no component along a
    lost_x = V[:, :3, 0]
    lost = ~keep[:, 0]
    c = -np.einsum("ba,ba->b", sol[:, :3], lost_x) / np.maximum(np.einsum("ba,ba->b", lost_x, lost_x), 1e-300)
    sol = sol + np.where(lost, c, 0.0)[:, None] * V[:, :, 0]

    # rotations about one axis a: the translation along (a, M a) is (nearly) free; put x · a = 0 rather
    # than fitting noise (that is what sends the tool hundreds of metres away on real data)
    rms, spread, axis, M = _spread(Rr, w, None if Rc is None else Rc[:, :3])
    min_spread = np.deg2rad(min_axis_spread_deg)
    one_axis = (spread < min_spread) & ~lost
    c = np.where(one_axis, -np.einsum("ba,ba->b", sol[:, :3], axis), 0.0)
    sol = sol + c[:, None] * np.concatenate([axis, np.einsum("bac,bc->ba", M, axis)], axis=-1)

    X = se3.make(Xr, sol[:, :3])
    Y = se3.make(Yr, sol[:, 3:])

    # observability verdicts
    reasons = [""] * B
    directions = np.full((B, 3), np.nan)
    degenerate = (n < 3) | (rms < np.deg2rad(min_rotation_deg)) | (spread < min_spread) | lost
    for b in np.flatnonzero(degenerate):  # messages for the flagged problems only
        if n[b] < 3:
            reasons[b] = f"only {n[b]} poses (at least 3 with different rotations are needed)"
        elif rms[b] < np.deg2rad(min_rotation_deg):
            reasons[b] = (
                f"rotations are nearly identical (rms {np.rad2deg(rms[b]):.3f} deg < {min_rotation_deg} deg):"
                " neither the rotations nor the translations of X and Y are observable; add poses that"
                " rotate the tool"
            )
        elif spread[b] < min_spread:
            a = _canonical(axis[b])
            directions[b] = a
            reasons[b] = (
                f"rotations share one axis (spread {np.rad2deg(spread[b]):.2f} deg"
                f" < {min_axis_spread_deg} deg): the rotation about and the translation along {_fmt(a)}"
                " (flange frame) are not observable; add poses that tilt the tool"
            )
        else:
            a = _canonical(lost_x[b] / max(np.linalg.norm(lost_x[b]), 1e-300))
            directions[b] = a
            reasons[b] = (
                f"the translation system is rank deficient (eigenvalue ratio {lam[b, 0] / lmax[b]:.1e}):"
                f" the translation along {_fmt(a)} (flange frame) is not observable; add poses that tilt"
                " the tool"
            )
    if on_degenerate == "raise" and degenerate.any():
        first = int(np.flatnonzero(degenerate)[0])
        where = f"problem {first}: " if B > 1 or lead else ""
        d = None if np.isnan(directions[first, 0]) else directions[first]
        raise DegenerateCalibration(f"degenerate hand-eye calibration: {where}{reasons[first]}", d)

    eta, p = residuals(R, S, X, Y)
    Wsafe = np.maximum(W, 1e-300)
    return HandEye(
        X=X.reshape(lead + (4, 4)),
        Y=Y.reshape(lead + (4, 4)),
        rot_rms_rad=np.sqrt(np.einsum("bj,bj->b", w, eta**2) / Wsafe).reshape(lead),
        pos_rms_mm=np.sqrt(np.einsum("bj,bj->b", w, p**2) / Wsafe).reshape(lead),
        n_poses=n.reshape(lead),
        degenerate=degenerate.reshape(lead),
        reasons=reasons,
        method="shah",
        directions=directions.reshape(lead + (3,)),
    )


def _translation_sums(Rr: Array, r: Array, s: Array, Yr: Array, w: Array, Rc: Array | None
                      ) -> tuple[Array, Array]:
    """sum_j w_j R_j^T (B, 3, 3) and the right-hand side g (B, 6) of the translation normal equations,
    rhs_j = Y s_j - r_j, for Rr (B, J, 3, 3), r, s (B, J, 3), Yr (B, 3, 3), w (B, J); Rc: the
    _components (3, 4, J, B) of [Rr r] for many small groups, None for the einsum path.

    Many small groups: on components summed pose by pose as einsum sums "bac,bjc->bja", "bj,bjca->bac",
    "bj,bjca,bjc->ba" and "bj,bja->ba" (the same values, bit for bit), without its slow loops over tiny
    blocks; few large groups (a global calibration): einsum."""
    B, J = w.shape
    if Rc is None:
        rhs1 = np.einsum("bac,bjc->bja", Yr, s) - r
        g1 = [np.einsum("bj,bjca,bjc->ba", w, Rr, rhs1), -np.einsum("bj,bja->ba", w, rhs1)]
        return np.einsum("bj,bjca->bac", w, Rr), np.concatenate(g1, axis=-1)
    wT = np.ascontiguousarray(w.T)  # (J, B)
    sc, rc = _components(s[..., None])[:, 0], Rc[:, 3]  # (3, J, B)
    Yc = Yr.transpose(1, 2, 0)[:, :, None]  # (3, 3, 1, B)
    rhs = np.stack([((Yc[a, 0] * sc[0] + Yc[a, 1] * sc[1]) + Yc[a, 2] * sc[2]) - rc[a] for a in range(3)])
    wR = wT * Rc[:, :3]  # (c, a, J, B): w_j R_j[c, a]
    sumRt = _sum_poses(wR).transpose(2, 1, 0)
    wRr = wR * rhs[:, None]
    g_x = np.zeros((3, B))  # sum_j sum_c w_j R_j[c, a] rhs_j[c], pose by pose, c fastest
    for j in range(J):  # a loop over a group's members, not over poses
        for c in range(3):
            g_x = g_x + wRr[c, :, j]
    g_y = -_sum_poses(wT * rhs)
    return sumRt, np.concatenate([g_x, g_y]).T


def _sum_poses(P: Array) -> Array:
    """P (..., J, B) summed over its pose axis J in order from 0, as einsum sums (numpy's sum would pair
    them, other digits)."""
    acc = np.zeros(P.shape[:-2] + P.shape[-1:])
    for j in range(P.shape[-2]):  # a group's members, not poses
        acc = acc + P[..., j, :]
    return acc


def _project(M: Array) -> Array:
    """se3.project_to_so3 with one product U V^T where det(U V^T) > 0 (nearly always): the same values."""
    U, _, Vt = np.linalg.svd(M)
    P = U @ Vt
    d = np.sign(np.linalg.det(P))
    flip = d != 1.0
    if flip.any():
        D = np.ones(U.shape[:-1])
        D[..., -1] = d
        P[flip] = (U[flip] * D[flip][..., None, :]) @ Vt[flip]
    return se3.floats(P)


# ---- errors of Eq. 4 -------------------------------------------------------------------------------
def residuals(R: ArrayLike, S: ArrayLike, X: ArrayLike, Y: ArrayLike) -> tuple[Array, Array]:
    """Per-pose orientation error eta (..., J) rad (Eq. 4a) and position error p (..., J) mm (Eq. 4b).

    R, S (..., J, 4, 4); X, Y (..., 4, 4) broadcast over the pose axis.
    """
    R = np.asarray(R, dtype=float)
    S = np.asarray(S, dtype=float)
    RX, YS = np.broadcast_arrays(_rmul(R, np.asarray(X, dtype=float)), _lmul(np.asarray(Y, dtype=float), S))
    shape = RX.shape[:-2]
    RX, YS = _components(RX[..., :3, :]), _components(YS[..., :3, :])
    eta = _angle_between(YS[:, :3], RX[:, :3])
    d = RX[:, 3] - YS[:, 3]
    p = np.sqrt((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2])
    return (np.ascontiguousarray(eta.T).reshape(shape), np.ascontiguousarray(p.T).reshape(shape))


def _components(T: Array) -> Array:
    """T (..., J, a, b) as a contiguous (a, b, J, L), L the leading axes flattened: elementwise work on
    whole entries, not on tiny strided blocks. Transposed by blocks that stay in cache."""
    T = T.reshape((-1,) + T.shape[-3:]) if T.ndim >= 3 else T[None, None]
    J, a, b = T.shape[-3:]
    out = np.empty((a, b, J, len(T)))
    step = max(1, 4096 // max(J, 1))
    for i in range(0, len(T), step):  # blocks of problems, not poses
        out[..., i : i + step] = T[i : i + step].transpose(2, 3, 1, 0)
    return out


def _angle_between(A: Array, B: Array) -> Array:
    """Rotation angle of A B^T from components A, B (3, 3, ...) without forming the products: trace and
    vee part elementwise (the sums in numpy's order for a (..., 3, 3) block: its results, bit for bit)."""
    P = A * B
    tr = (((P[0, 0] + P[0, 1]) + (P[0, 2] + P[1, 0])) + ((P[1, 1] + P[1, 2]) + (P[2, 0] + P[2, 1]))) + P[2, 2]
    w = []
    for i, k in ((1, 2), (2, 0), (0, 1)):
        e = B[i] * A[k] - B[k] * A[i]
        w.append((e[0] + e[1]) + e[2])
    s = np.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2) / 2.0
    return se3.floats(np.arctan2(s, (tr - 1.0) / 2.0))


# ---- joint nonlinear refinement --------------------------------------------------------------------
# Parameters z = [wx, tx, wy, ty]: X = (exp(wx) X0_R, X0_t + tx), Y = (exp(wy) Y0_R, Y0_t + ty).
def _unpack(z: Array, X0: Array, Y0: Array) -> tuple[Array, Array]:
    X = se3.make(se3.exp_so3(z[0:3]) @ X0[:3, :3], X0[:3, 3] + z[3:6])
    Y = se3.make(se3.exp_so3(z[6:9]) @ Y0[:3, :3], Y0[:3, 3] + z[9:12])
    return X, Y


def _left_jacobian(w: Array) -> Array:
    """d exp(w + d) = [J_l(w) d]^ exp(w): the left Jacobian of SO(3)."""
    th = float(np.linalg.norm(w))
    K = se3.skew(w)
    if th < 1e-8:
        return se3.floats(np.eye(3) + 0.5 * K)
    return se3.floats(np.eye(3) + (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * (K @ K))


class _Problem:
    """Residuals and their analytic Jacobian for one refinement problem (all poses at once)."""

    def __init__(self, R: Array, S: Array, X0: Array, Y0: Array, sw: Array, rot_weight_mm: float,
                 P: Array | None, g: Array | None) -> None:
        self.R, self.S, self.X0, self.Y0, self.sw = R, S, X0, Y0, sw
        self.k, self.P, self.g = rot_weight_mm, P, g

    def fun(self, z: Array) -> Array:
        X, Y = _unpack(z, self.X0, self.Y0)
        if self.P is not None and self.g is not None:  # SMR points: both or neither (refine checks)
            T = _lmul(se3.inv(Y), _rmul(self.R, X))  # predicted S_j
            r = se3.apply(T[:, None], self.g) - self.P
            return (r * self.sw[:, None, None]).ravel()
        RX, YS = _rmul(self.R, X), _lmul(Y, self.S)
        e_p = RX[:, :3, 3] - YS[:, :3, 3]
        e_r = se3.rotvec_of(YS[:, :3, :3] @ np.swapaxes(RX[:, :3, :3], -1, -2)) * self.k
        return (np.concatenate([e_p, e_r], axis=-1) * self.sw[:, None]).ravel()

    def jac(self, z: Array) -> Array:
        X, Y = _unpack(z, self.X0, self.Y0)
        Jx, Jy = _left_jacobian(z[0:3]), _left_jacobian(z[6:9])
        Rr, Yr = self.R[:, :3, :3], Y[:3, :3]
        n = len(Rr)
        if self.P is not None and self.g is not None:
            m = len(self.g)
            Xg = self.g @ X[:3, :3].T  # (m, 3)
            u = np.einsum("jab,ib->jia", Rr, Xg + X[:3, 3]) + (self.R[:, None, :3, 3] - Y[:3, 3])
            YtR = Yr.T @ Rr  # (n, 3, 3)
            D = np.empty((n, m, 3, 12))
            D[..., 0:3] = -np.einsum("jab,ibc->jiac", YtR, se3.skew(Xg)) @ Jx
            D[..., 3:6] = YtR[:, None]
            D[..., 6:9] = np.einsum("ab,jibc->jiac", Yr.T, se3.skew(u)) @ Jy
            D[..., 9:12] = -Yr.T
            return (D * self.sw[:, None, None, None]).reshape(n * m * 3, 12)
        RX, YS = _rmul(self.R, X), _lmul(Y, self.S)
        e = se3.rotvec_of(YS[:, :3, :3] @ np.swapaxes(RX[:, :3, :3], -1, -2))
        E = se3.skew(e)
        th = np.linalg.norm(e, axis=-1)[:, None, None]
        small = th < 1e-6
        ths = np.where(small, 1.0, th)
        c2 = np.where(small, 1.0 / 12.0, 1.0 / ths**2 - (1 + np.cos(ths)) / (2 * ths * np.sin(ths)))
        EE = c2 * (E @ E)
        D = np.zeros((n, 2, 3, 12))
        D[:, 0, :, 3:6] = Rr
        D[:, 0, :, 6:9] = se3.skew(YS[:, :3, 3] - Y[:3, 3]) @ Jy
        D[:, 0, :, 9:12] = -np.eye(3)
        # M = Y_R S_R X_R^T R_R^T = exp([e]): rotvec(exp(a) M) ~ e + J_l^-1(e) a,
        # rotvec(M exp(c)) ~ e + J_r^-1(e) c, and turning X_R by exp(phi) gives c = -R_j phi
        D[:, 1, :, 0:3] = -self.k * ((np.eye(3) + 0.5 * E + EE) @ Rr @ Jx)
        D[:, 1, :, 6:9] = self.k * ((np.eye(3) - 0.5 * E + EE) @ Jy)
        return (D * self.sw[:, None, None, None]).reshape(n * 6, 12)


def refine(
    R: ArrayLike,
    S: ArrayLike,
    X0: ArrayLike,
    Y0: ArrayLike,
    *,
    smr_mm: ArrayLike | None = None,
    plate: PlateGeometry | None = None,
    loss: str = "linear",
    f_scale: float = 1.0,
    rot_weight_mm: float = 1000.0,
    prior: HandEye | tuple[ArrayLike, ArrayLike] | None = None,
    weights: ArrayLike | None = None,
    min_axis_spread_deg: float = 2.0,
    max_nfev: int = 100,
) -> HandEye:
    """Joint least-squares refinement of one problem R, S (J, 4, 4) from X0, Y0 (4, 4).

    With smr_mm (J, 3, 3) and plate, residuals are SMR positions Y^-1 R_j X g_i - P_ji (mm, tracker =
    sensor frame, g_i the plate points in the EE frame of S, i.e. relative to the tool point); otherwise
    the position error (mm) and rotation vector (rad x rot_weight_mm) of R_j X vs Y S_j. loss/f_scale are
    scipy's robust losses. If the rotations share one axis, the translation along it (x along a, y along
    the matching base direction) is not observable: it is kept at its value in `prior` (else X0, Y0) and
    said so in reasons, never fitted to noise.
    """
    R, S, w = _inputs(R, S, weights)
    if R.ndim != 3:
        raise ValueError(f"refine solves one problem: R and S must be (J, 4, 4), got {R.shape}")
    X0 = np.asarray(X0, dtype=float).reshape(4, 4)
    Y0 = np.asarray(Y0, dtype=float).reshape(4, 4)
    use = w > 0
    n = int(use.sum())
    if n < 3:
        raise DegenerateCalibration(f"degenerate hand-eye calibration: only {n} poses (at least 3 needed)")
    if (smr_mm is None) != (plate is None):
        raise ValueError("refine on SMR points needs both smr_mm and plate")
    P = g = None
    if smr_mm is not None and plate is not None:  # both or neither (checked above)
        P = np.asarray(smr_mm, dtype=float)
        if P.shape != (len(R), 3, 3):
            raise ValueError(f"smr_mm must be ({len(R)}, 3, 3), got {P.shape}")
        P = P[use]
        g = plate.points_mm - plate.tool_mm  # points in the EE frame whose origin is the tool point
    Ru, Su = R[use], S[use]
    prob = _Problem(Ru, Su, X0, Y0, np.sqrt(w[use]), rot_weight_mm, P, g)

    # unobservable translation along a shared rotation axis: keep it at the prior
    z0 = np.zeros(12)
    basis = np.eye(12)
    reason = ""
    direction = np.full(3, np.nan)
    rms, spread, axis = rotation_spread(Ru)
    if spread < np.deg2rad(min_axis_spread_deg) or rms < np.deg2rad(MIN_ROTATION_DEG):
        a = axis
        # x · a is held; y moves freely, so the nearly free pair (x along a, y along R_j a) is pinned
        fixed = np.concatenate([np.zeros(3), a, np.zeros(6)])
        source = "initial value"
        if prior is not None:
            Xp, _ = (prior.X, prior.Y) if isinstance(prior, HandEye) else prior
            shift = (np.asarray(Xp, dtype=float).reshape(4, 4)[:3, 3] - X0[:3, 3]) @ a
            z0 = z0 + shift * fixed
            source = "prior"
        kept = (X0[:3, 3] + z0[3:6]) @ a
        U, _, _ = np.linalg.svd(np.eye(12) - np.outer(fixed, fixed))
        basis = U[:, :11]
        direction = a
        if rms < np.deg2rad(MIN_ROTATION_DEG):
            why = (f"rotations are nearly identical (rms {np.rad2deg(rms):.3f} deg < {MIN_ROTATION_DEG} deg):"
                   " the rotations of X and Y are not observable either, and")
        else:
            why = (f"rotations share one axis (spread {np.rad2deg(spread):.2f} deg"
                   f" < {min_axis_spread_deg} deg):")
        reason = (
            f"{why} the translation along {_fmt(a)} (flange frame) is not observable; kept the tool offset"
            f" along it at {kept:.3f} mm ({source}); add poses that tilt the tool"
        )

    res = least_squares(
        lambda u: prob.fun(z0 + basis @ u), np.zeros(basis.shape[1]),
        jac=lambda u: prob.jac(z0 + basis @ u) @ basis,
        loss=loss, f_scale=f_scale, method="trf", x_scale="jac", max_nfev=max_nfev,
    )
    X, Y = _unpack(z0 + basis @ res.x, X0, Y0)
    eta, p = residuals(Ru, Su, X, Y)
    W = w[use].sum()
    return HandEye(
        X=X,
        Y=Y,
        rot_rms_rad=np.asarray(np.sqrt(np.sum(w[use] * eta**2) / W)),
        pos_rms_mm=np.asarray(np.sqrt(np.sum(w[use] * p**2) / W)),
        n_poses=np.asarray(n),
        degenerate=np.asarray(reason != ""),
        reasons=[reason],
        method=f"refine-{'points' if smr_mm is not None else '6dof'}-{loss}",
        directions=direction,
    )
