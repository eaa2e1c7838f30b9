"""The residual field: what the global calibration misses, as a function of the joints.

At measured pose j the residual E_j = (R_j X_0)^-1 Y_0 S_j is the end-effector pose as measured, seen
from where the global calibration puts it (flange/plate frame): the identity for a perfect robot. It is
stored as a 6-vector (translation mm, rotation vector rad). At a query joint vector q the residual is
interpolated from the measured poses around q in joint space, and the corrected model is
Y_0 S = R(q) X_0 E(q), i.e. a per-query X(q) = X_0 E(q) with the global Y_0.

Two interpolators:
- "idw": inverse-distance weighting of the k nearest poses by the paper's Eq.-10 distance sum |dq|;
  rotations averaged on SO(3) (weighted Karcher mean); beyond a distance D (twice the measured
  region's radius, region_radius) the field fades to the identity (the global calibration) by
  r^4 / (1 + r^4), r = nearest distance / D, instead of copying a far pose's residual.
- "gp": Gaussian-process regression (kriging) with an anisotropic Matern-3/2 kernel (or Matern-5/2,
  RBF) on the joints, one GP for the translation and one for the rotation (3 components each, isotropic
  within the group), prior mean the group's mean residual. Length scales, signal and noise variances
  maximise the log marginal likelihood (analytic gradient, scipy L-BFGS-B) on a subsample of at most
  `fit_max` poses; prediction is a local GP on the k nearest poses in the kernel's metric, so 12,000
  poses stay fast. Rotations
  live in the tangent space of SO(3) at the residuals' Karcher mean (residuals are ~0.1 deg, where that
  chart is exact to ~1e-7 rad). The predictive variance (noise included: it is what a measurement of
  the corrected pose sees) is the predicted error.
  With the arm's model (fit(..., arm=(model, X0))) the GP's prior mean is calib.arm_trend's linear
  model of the arm's errors (universal kriging): the GP interpolates what that trend leaves, the
  predicted residual is trend o GP and the trend's coefficient uncertainty adds to the variance. Far
  from the data the field then falls back to the trend, not to the bare global calibration.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache, partial
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from calib import arm_trend, blas, lapack, rotations, se3
from calib.errors import DataError, InputError
from calib.kinematics import RobotModel
from calib.se3 import Array

METHODS = ("gp", "idw")
KERNELS = ("matern32", "matern52", "rbf")
ELL_MAX_RAD = float(np.radians(30.0))  # the longest length scale of a GP about the arm trend (see fit)
PARALLEL_MIN = 32  # queries from which a GP prediction runs its two groups in two threads
GP_BLOCK = 64  # queries per block of a local GP prediction


def residuals(R: ArrayLike, S: ArrayLike, X0: ArrayLike, Y0: ArrayLike) -> Array:
    """Residual transforms E_j = (R_j X_0)^-1 Y_0 S_j (J, 4, 4)."""
    R, S = np.asarray(R, dtype=float), np.asarray(S, dtype=float)
    return np.asarray(se3.inv(R @ np.asarray(X0, dtype=float)) @ (np.asarray(Y0, dtype=float) @ S))


def to_vec(E: Array) -> Array:
    """(J, 4, 4) → (J, 6): translation mm, rotation vector rad."""
    return np.concatenate([E[..., :3, 3], se3.rotvec_of(E[..., :3, :3])], axis=-1)


def from_vec(v: Array) -> Array:
    """(J, 6) → (J, 4, 4)."""
    return se3.make(se3.exp_so3(v[..., 3:]), v[..., :3])


@dataclass
class GroupGP:
    """One GP over a 3-vector output, prior mean `mean`, covariance
    signal_var k(|dq / ell|) + short_var k(|dq / (short_ratio ell)|) + noise_var delta: a long-scale
    field plus a short-scale one (what varies between poses a few degrees apart, or between repeats of
    a pose), so that the noise term is the measurement noise, not the structure the long scale misses."""

    ell_rad: Array  # (n,)
    signal_var: float
    noise_var: float
    mean: Array  # (3,)
    kernel: str = "matern32"
    short_var: float = 0.0
    short_ratio: float = 1.0

    def cov(self, sq: Array) -> Array:
        """Covariance at squared scaled distances sq = |dq / ell|^2."""
        c = kernel(sq, self.kernel)[0]
        c *= self.signal_var  # in place: the local GP's blocks evaluate this on every pair
        if self.short_var:
            s = kernel(sq / self.short_ratio**2, self.kernel)[0]
            s *= self.short_var
            c += s
        return c

    @property
    def prior_var(self) -> float:
        return self.signal_var + self.short_var

    def to_dict(self) -> dict[str, Any]:
        return {"kernel": self.kernel, "length_scales_deg": np.degrees(self.ell_rad).tolist(),
                "signal_var": self.signal_var, "noise_var": self.noise_var, "mean": self.mean.tolist(),
                "short_var": self.short_var, "short_ratio": self.short_ratio}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GroupGP:
        return cls(np.radians(np.asarray(d["length_scales_deg"], dtype=float)), float(d["signal_var"]),
                   float(d["noise_var"]), np.asarray(d["mean"], dtype=float), str(d["kernel"]),
                   float(d.get("short_var", 0.0)), float(d.get("short_ratio", 1.0)))


@dataclass
class FieldPrediction:
    """Interpolated residuals at M queries and the field's own uncertainty (NaN for idw)."""

    E: Array  # (M, 4, 4)
    pos_var_mm2: Array  # (M,) predictive variance of the position (sum of the 3 components), noise incl.
    rot_var_rad2: Array  # (M,)
    nearest_rad: Array  # (M,) Eq.-10 distance of the nearest measured pose


@dataclass
class ResidualField:
    """Measured joints (J, n) and residual 6-vectors (J, 6) about the tangent base `base_R`."""

    q_rad: Array
    v: Array  # (J, 6): translation mm, log(base_R^T R_E) rad
    base_R: Array  # (3, 3)
    method: str = "gp"
    k: int = 48
    gp_t: GroupGP | None = None
    gp_r: GroupGP | None = None
    idw_power: float = 2.0
    prior_dist_rad: float = np.inf  # idw: D, the distance beyond which the field fades to the identity
    trend: arm_trend.ArmTrend | None = None  # gp: the prior mean; v is then the residual it leaves
    periodic: bool = False  # gp: kernel distance per joint 2 sin(dq/2) (q and q + 2 pi the same state)

    def __post_init__(self) -> None:
        self._l1: cKDTree | None = None  # built on first use; cv_predict's folds share their parent's
        self._trees: dict[int, cKDTree] = {}
        self._x_fit = embed(self.q_rad, self.periodic)

    @property
    def _tree_l1(self) -> cKDTree:
        if self._l1 is None:
            self._l1 = cKDTree(self.q_rad)
        return self._l1

    def _share_trees(self, other: ResidualField) -> None:
        """Use other's search trees (the same poses and hyper-parameters: a cross-validation fold)."""
        self._l1, self._trees = other._tree_l1, other._trees

    def params(self) -> dict[str, Any]:
        """The fitted parameters (JSON-able); the arrays are q_rad and v."""
        return {"method": self.method, "k": self.k, "idw_power": self.idw_power,
                "prior_dist_deg": None if not np.isfinite(self.prior_dist_rad) else
                float(np.degrees(self.prior_dist_rad)),
                "base_rotvec_rad": se3.rotvec_of(self.base_R).tolist(),
                "gp_translation": None if self.gp_t is None else self.gp_t.to_dict(),
                "gp_rotation": None if self.gp_r is None else self.gp_r.to_dict(),
                "trend": None if self.trend is None else self.trend.params(), "periodic": self.periodic}

    @classmethod
    def from_params(cls, q_rad: Array, v: Array, p: dict[str, Any], trend: arm_trend.ArmTrend | None = None
                    ) -> ResidualField:
        """Inverse of params() with the arrays; a field with a trend needs it (calib.correctors rebuilds it
        from the table's coefficients and the robot model)."""
        if p.get("trend") is not None and trend is None:
            raise InputError("this residual field has an arm trend: its coefficients and the robot model "
                             "are needed")
        gt, gr = p.get("gp_translation"), p.get("gp_rotation")
        return cls(np.asarray(q_rad, dtype=float), np.asarray(v, dtype=float),
                   se3.exp_so3(np.asarray(p["base_rotvec_rad"], dtype=float)), p["method"], int(p["k"]),
                   None if gt is None else GroupGP.from_dict(gt),
                   None if gr is None else GroupGP.from_dict(gr), float(p["idw_power"]),
                   np.inf if p.get("prior_dist_deg") is None else float(np.radians(p["prior_dist_deg"])),
                   trend if p.get("trend") is not None else None, bool(p.get("periodic", False)))

    def nearest(self, q: ArrayLike) -> Array:
        """Eq.-10 distance (rad) of each query to the nearest measured pose."""
        d, _ = self._tree_l1.query(np.asarray(q, dtype=float).reshape(-1, self.q_rad.shape[1]), k=1, p=1)
        return np.asarray(d, dtype=float)

    def predict(self, q: ArrayLike, exclude: ArrayLike | None = None) -> FieldPrediction:
        """Residuals at joints q (M, n); exclude (M,) drops one measured pose per query (leave-one-out)."""
        q = np.asarray(q, dtype=float).reshape(-1, self.q_rad.shape[1])
        M = len(q)
        ex = None if exclude is None else np.asarray(exclude, dtype=int)
        if self.method == "idw":
            vt, vr = self._idw(q, ex)
            pv, rv = np.full(M, np.nan), np.full(M, np.nan)
        else:
            if self.gp_t is None or self.gp_r is None:
                raise InputError("a gp residual field needs both groups' hyper-parameters")
            gp_t, gp_r = self.gp_t, self.gp_r
            if M < PARALLEL_MIN:
                (vt, pv), (vr, rv) = self._gp(q, gp_t, 0, ex), self._gp(q, gp_r, 3, ex)
            else:  # the two groups side by side (their products and solves free the GIL)
                with ThreadPoolExecutor(max_workers=1) as pool:
                    tr = pool.submit(self._gp, q, gp_t, 0, ex)
                    vr, rv = self._gp(q, gp_r, 3, ex)
                    vt, pv = tr.result()
        Rr = self.base_R @ se3.exp_so3(vr)
        E = se3.make(Rr, vt)
        if self.trend is not None:
            H = self.trend.basis(q)
            E = from_vec(self.trend.mean(q, H)) @ E
            tv = self.trend.var(q, H)
            pv, rv = pv + tv[:, :3].sum(1), rv + tv[:, 3:].sum(1)
        near = self.nearest(q) if ex is None else self._nearest_excluding(q, ex)
        return FieldPrediction(E, pv, rv, near)

    def _nearest_excluding(self, q: Array, ex: Array) -> Array:
        d, i = self._tree_l1.query(q, k=2, p=1)
        return np.asarray(np.where(i[:, 0] == ex, d[:, 1], d[:, 0]), dtype=float)

    def _knn(self, tree: cKDTree, x: Array, k: int, ex: Array | None) -> tuple[Array, np.ndarray]:
        """k nearest (distances, indices), dropping the excluded pose of each query."""
        k = min(k, len(self.q_rad) - (ex is not None))
        kk = k + (ex is not None)
        d, i = tree.query(x, k=kk)
        d, i = d.reshape(len(x), kk), i.reshape(len(x), kk)
        if ex is None:
            return d, i
        drop = i == ex[:, None]
        drop[~drop.any(axis=1), -1] = True
        keep = ~drop
        return d[keep].reshape(len(x), k), i[keep].reshape(len(x), k)

    def _idw(self, q: Array, ex: Array | None) -> tuple[Array, Array]:
        k = min(self.k, len(self.q_rad) - (ex is not None))
        kk = k + (ex is not None)
        d, i = self._tree_l1.query(q, k=kk, p=1)
        d, i = d.reshape(len(q), kk), i.reshape(len(q), kk)
        if ex is not None:
            drop = i == ex[:, None]
            drop[~drop.any(axis=1), -1] = True
            d, i = d[~drop].reshape(len(q), k), i[~drop].reshape(len(q), k)
        exact = d < 1e-12
        w = np.where(exact.any(axis=1, keepdims=True), exact.astype(float),
                     1.0 / np.maximum(d, 1e-12) ** self.idw_power)
        w /= w.sum(axis=1, keepdims=True)
        vt = np.einsum("mk,mka->ma", w, self.v[i, :3])
        Rm = rotations.karcher_mean(se3.exp_so3(self.v[i, 3:]), w, tol=1e-12, max_iter=5)
        # far from every measured pose the field fades to the identity residual (the global calibration)
        # instead of copying a far pose's: by beta = r^4 / (1 + r^4), r = nearest distance / prior_dist
        r4 = (d[:, 0] / self.prior_dist_rad) ** 4
        beta = r4 / (1.0 + r4)
        vt = vt * (1.0 - beta)[:, None]
        # geodesic from Rm towards the identity (base^T in the base's chart) by beta
        step = se3.rotvec_of(np.swapaxes(Rm, -1, -2) @ self.base_R.T)
        Rm = Rm @ se3.exp_so3(beta[:, None] * step)
        return vt, se3.rotvec_of(Rm)

    def _tree(self, gp: GroupGP) -> cKDTree:
        key = id(gp)
        if key not in self._trees:
            self._trees[key] = cKDTree(self._x_fit / self._ell(gp))
        return self._trees[key]

    def _ell(self, gp: GroupGP) -> Array:
        """Length scales in the kernel's input space (sin and cos of a joint share its scale)."""
        return np.tile(gp.ell_rad, 2) if self.periodic else gp.ell_rad

    def _gp(self, q: Array, gp: GroupGP, col: int, ex: Array | None) -> tuple[Array, Array]:
        """Local GP mean (M, 3) and predictive variance of the 3-vector (M,) from the k nearest poses."""
        ell = self._ell(gp)
        x = embed(q, self.periodic) / ell
        d, i = self._knn(self._tree(gp), x, self.k, ex)
        mu, var = np.empty((len(q), 3)), np.empty(len(q))
        # by blocks of queries: each block's (block, k, k) arrays stay in the cache and are reused, where
        # one (M, k, k) array per step costs its page faults and memory traffic (each query's arithmetic
        # is the same)
        for a in range(0, len(q), GP_BLOCK):  # a few blocks, not poses
            b = slice(a, a + GP_BLOCK)
            mu[b], var[b] = self._gp_block(gp, col, d[b], i[b], ell)
        return mu, 3.0 * var

    def _gp_block(self, gp: GroupGP, col: int, d: Array, i: np.ndarray, ell: Array) -> tuple[Array, Array]:
        """_gp's mean and per-component variance at queries with k nearest distances d, indices i."""
        Xn = self._x_fit[i] / ell  # (M, k, n or 2n)
        Yn = self.v[i, col : col + 3] - gp.mean  # (M, k, 3)
        # |a - b|^2 = |a|^2 + |b|^2 - 2 a.b: one batched matmul instead of an (M, k, k, n) difference array
        nrm = np.einsum("mka,mka->mk", Xn, Xn)
        sq = np.maximum(nrm[:, :, None] + nrm[:, None, :] - 2.0 * Xn @ np.swapaxes(Xn, 1, 2), 0.0)
        K = gp.cov(sq)
        K[:, np.arange(K.shape[1]), np.arange(K.shape[1])] += gp.noise_var
        ks = gp.cov(d**2)  # (M, k)
        sol = np.linalg.solve(K, np.concatenate([Yn, ks[..., None]], axis=-1))
        mu = gp.mean + np.einsum("mk,mka->ma", ks, sol[..., :3])
        var = np.maximum(gp.prior_var - np.einsum("mk,mk->m", ks, sol[..., 3]), 0.0) + gp.noise_var
        return mu, var


def embed(q: Array, periodic: bool) -> Array:
    """The GP's input: the joints, or (sin q, cos q) for the periodic kernel, whose squared distance per
    joint, 4 sin^2(dq/2), is dq^2 near the data and the same for q and q + 2 pi."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([np.sin(q), np.cos(q)], axis=-1) if periodic else q


def kernel(sq: Array, name: str) -> tuple[Array, Array]:
    """Unit-variance correlation at squared scaled distances sq, and -2 d corr / d sq (for gradients)."""
    if name == "rbf":
        c = np.exp(-0.5 * np.minimum(sq, 120.0))
        return c, c
    if name in ("matern32", "matern52"):
        # sqrt(nu') r, one pass fewer than r then a; in place: the GP fit evaluates this on every pair of
        # its poses at every step, where each temporary array costs as much as the arithmetic
        a = np.multiply(sq, 3.0 if name == "matern32" else 5.0, out=np.empty(np.shape(sq)))
        np.sqrt(a, out=a)
        # correlations below e^-60 are kept at that floor: far beyond double precision next to the unit
        # diagonal, and it keeps the products clear of subnormal numbers (each many times slower)
        e = np.minimum(a, 60.0, out=np.empty_like(a))
        np.exp(np.negative(e, out=e), out=e)
        if name == "matern32":  # (1 + a) e, 3 e
            a += 1.0
            a *= e
            e *= 3.0
            return a, e
        b = a + 1.0
        b *= e  # (1 + a) e
        a *= a
        a /= 3.0
        a *= e
        a += b  # (1 + a + a^2 / 3) e
        b *= 5.0 / 3.0
        return a, b
    raise InputError(f"unknown kernel '{name}' (choose from {', '.join(KERNELS)})")


@lru_cache(maxsize=8)
def _pairs(J: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Strictly-lower pairs (i > j) of a J x J matrix, ordered as they lie in column-major (Fortran)
    memory: rows i, columns j, and the flat Fortran offsets j*J + i, so that a scatter into / gather from
    the LAPACK buffer walks memory forwards. Cached: they depend on J only, not on theta."""
    j, i = np.triu_indices(J, 1)
    flat = j * J + i
    for a in (i, j, flat):
        a.flags.writeable = False
    return i, j, flat


@lru_cache(maxsize=8)
def _lower(J: int) -> np.ndarray:
    """The strictly-lower pairs of _pairs(J) as a mask over the Fortran buffer: flat is increasing, so
    buf[mask] walks the same elements in the same order, and a masked scatter / gather is about twice
    as fast as an indexed one."""
    mask = np.zeros(J * J, dtype=bool)
    mask[_pairs(J)[2]] = True
    mask.flags.writeable = False
    return mask


def _tri_inv(L: Array, nb: int = 128) -> Array:
    """Inverse of a lower-triangular L (Fortran order) by 2 x 2 blocks, [[A, 0], [B, D]]^-1 =
    [[A^-1, 0], [-D^-1 B A^-1, D^-1]], down to dtrtri at nb: the off-diagonal work is dtrmm (level-3,
    fast), where OpenBLAS's single-threaded dtrtri at J = 400 takes twice as long."""
    J = len(L)
    if J <= nb:
        return lapack.dtrtri_lower(L)[0]
    h = J // 2
    A, D = _tri_inv(np.asfortranarray(L[:h, :h]), nb), _tri_inv(np.asfortranarray(L[h:, h:]), nb)
    out = np.zeros((J, J), order="F")
    out[:h, :h], out[h:, h:] = A, D
    B = lapack.dtrmm_lower(-1.0, D, np.asfortranarray(L[h:, :h]))
    out[h:, :h] = lapack.dtrmm_lower(1.0, A, B, right=True)
    return out


def _nll(theta: Array, D0: Array, Y: Array, kern: str) -> tuple[float, Array]:
    """Negative log marginal likelihood (and gradient) of a GP over the columns of Y (shared kernel).

    theta = [log ell (n), log s2, log noise2] and, for the two-scale kernel (GroupGP), also [log
    short_var, log short_ratio]. D0 the squared joint differences per joint: either all pairs (J*J, n)
    or, faster, only the strictly-lower pairs (J(J-1)/2, n) in the order of _pairs(J) (fit_gp's form).
    K is symmetric with a unit-correlation diagonal, so the kernel and every tr(W dK) are evaluated on
    the lower pairs only (sum over all = 2 x lower + diagonal); LAPACK/BLAS read and write only the
    lower triangles of Fortran buffers, so nothing is symmetrised."""
    f, g, _ = _lik(theta, D0, Y, kern, False)
    return f, g


def _nll_profiled(z: Array, D0: Array, Y: Array, kern: str) -> tuple[float, Array]:
    """_nll with the signal variance profiled out (exact): z is _nll's theta without log s2, the noise
    and short-scale variances as ratios to s2 (log noise2 / s2, log short_var / s2). Given the rest, the
    nll is least at s2 = y^T K~^-1 y / (m J) (K~ = K / s2, over the m columns' J values), where it is
    _nll's at that s2 (_profiled_theta) and its gradient _nll's without the s2 component (the
    derivative at fixed s2 is the total one there). Without s2, L-BFGS does not crawl along the valley
    where the signal variance trades against the noise and short-scale ones."""
    n = D0.shape[1]
    f, g, _ = _lik(np.insert(z, n, 0.0), D0, Y, kern, True)
    return f, np.delete(g, n)


def _profiled_theta(z: Array, D0: Array, Y: Array, kern: str) -> Array:
    """_nll's theta at the profiled optimum of the signal variance (_nll_profiled's z)."""
    n = D0.shape[1]
    th = np.insert(np.asarray(z, dtype=float), n, 0.0)
    th[n : n + 2 + (len(th) == n + 4)] += _lik(th, D0, Y, kern, True)[2]  # s2, noise and short variance
    return th


def _lik(theta: Array, D0: Array, Y: Array, kern: str, profile: bool) -> tuple[float, Array, float]:
    """_nll's nll and gradient, and log s2 of the profiled form (0 if not): with profile, the variances
    of theta are relative to s2 = y^T K^-1 y / (m J) (theta's log s2 is 0)."""
    n, J, m = D0.shape[1], len(Y), Y.shape[1]
    _, _, flat = _pairs(J)
    if len(D0) == J * J:  # the full form (tests, callers of the old signature): keep the lower pairs
        D0 = D0[flat]
    D0 = np.asfortranarray(D0)  # no copy for fit_gp's form; what dgemv takes without copying
    ell, s2, sn2 = np.exp(theta[:n]), np.exp(theta[n]), np.exp(theta[n + 1])
    two = len(theta) == n + 4
    inv2 = 1.0 / ell**2
    sq = lapack.dgemv(D0, inv2)  # (P,) lower pairs
    C, dC = kernel(sq, kern)
    Kp = s2 * C
    diag = s2 + sn2  # every kernel is 1 at distance 0
    if two:
        ss, rho2 = np.exp(theta[n + 2]), np.exp(2 * theta[n + 3])
        Cs, dCs = kernel(sq / rho2, kern)
        Kp += ss * Cs
        diag += ss
    buf = np.empty(J * J)
    low = _lower(J)
    buf[low] = Kp
    buf[:: J + 1] = diag
    K = buf.reshape(J, J, order="F")  # lower triangle filled; the upper is never read
    L, info = lapack.dpotrf_lower(K)
    if info:
        return 1e25, np.zeros_like(theta), 0.0
    A, _ = lapack.dpotrs_lower(L, Y)  # K^-1 Y
    logdet = np.log(L.diagonal()).sum()
    quad = float(np.sum(Y * A))
    # profiled: K = s2 K~ with K~ the K above; the nll and 0.5 tr(W dK) at s2 are those of K~ with A A^T
    # / s2p in W and log det + J log s2p / 2 (the quadratic term is m J / 2)
    s2p = max(quad / (m * J), 1e-300) if profile else 1.0
    Kinv, _ = lapack.dlauum_lower(_tri_inv(L))  # lower triangle of L^-T L^-1 = K^-1
    W = lapack.dsyrk_lower(-1.0 / s2p, A, float(m), Kinv)  # m K^-1 - A A^T / s2 (lower)
    Wf = W.reshape(-1, order="F")
    Wp, trW = Wf[low], Wf[:: J + 1].sum()
    nll = 0.5 * quad / s2p + m * logdet + 0.5 * m * J * np.log(2 * np.pi * s2p)
    # d nll = 0.5 tr(W dK) = sum_lower W dK + 0.5 sum_diag W dK; dK/dlog ell_d = dK/dsq * (-2 sq_d)
    g = np.empty_like(theta)
    wd = s2 * dC  # Wp (s2 dC + ss / rho^2 dCs), then in place (dC may be C itself: rbf)
    if two:
        wd += (ss / rho2) * dCs
    wd *= Wp
    g[:n] = lapack.dgemv(D0, wd, trans=True) * inv2  # D0 is 0 on the diagonal
    g[n] = s2 * (lapack.ddot(Wp, C) + 0.5 * trW)
    g[n + 1] = 0.5 * sn2 * trW
    if two:
        g[n + 2] = ss * (lapack.ddot(Wp, Cs) + 0.5 * trW)
        g[n + 3] = (ss / rho2) * lapack.ddot(Wp * dCs, sq)  # d(sq/rho^2)/dlog rho = -2 sq/rho^2
    return float(nll), g, float(np.log(s2p))


# fit_gp's variables are _STEP x log-parameters: L-BFGS-B's first step has unit length, and a unit step
# in log space (all length scales / e, the noise ratio x e) can land where every correlation is below the
# kernel's floor: the white-noise model, a plateau of zero gradient that L-BFGS takes for the optimum
_STEP = 10.0


def fit_gp(q: Array, Y: Array, *, kern: str = "matern32", fit_max: int = 400, seed: int = 0,
           periodic: bool = False, ell_max: float = np.inf) -> GroupGP:
    """Hyper-parameters of one 3-output group by maximum marginal likelihood on <= fit_max poses; length
    scales at most ell_max (rad)."""
    q, Y = np.asarray(q, dtype=float), np.asarray(Y, dtype=float)
    rng = np.random.default_rng(seed)
    sub = rng.choice(len(q), size=min(fit_max, len(q)), replace=False)
    mean = Y.mean(axis=0)
    Xs, Ys = q[sub], Y[sub] - mean
    var = float(np.mean(Ys**2)) or 1e-12
    scale = np.sqrt(var)
    Ys = Ys / scale
    n = q.shape[1]
    spread = np.maximum(q.std(axis=0), 1e-3)
    # start: long scales of the joints' spread, a short component a tenth as long; bounds keep the
    # short one shorter (ratio <= 0.5) so the two never swap
    ell_hi = np.minimum(spread * 1e2, ell_max)
    ell_lo = np.minimum(spread * 1e-2, 0.5 * ell_hi)
    # the signal variance profiled out (_nll_profiled): z = [log ell, log noise / s2, log short / s2, log
    # short_ratio]; ratio bounds spanning the old absolute ones (s2 in [1e-4, 1e2], noise in [1e-6, 2],
    # short in [1e-6, 1e2] of the data's variance)
    z0 = np.concatenate([np.log(np.clip(spread, ell_lo, ell_hi)), [np.log(0.05 / 0.6), np.log(0.3 / 0.6),
                                                                    np.log(0.1)]])
    lo = np.concatenate([np.log(ell_lo), [np.log(1e-6), np.log(1e-6), np.log(1e-3)]])
    hi = np.concatenate([np.log(ell_hi), [np.log(2e4), np.log(1e6), np.log(0.5)]])
    i, j, _ = _pairs(len(Xs))
    dq = Xs[i] - Xs[j]
    # lower pairs: theta-free, built once per fit
    D0 = np.asfortranarray(4.0 * np.sin(0.5 * dq) ** 2 if periodic else dq**2)

    def nll(w: Array) -> tuple[float, Array]:
        f, g = _nll_profiled(w / _STEP, D0, Ys, kern)
        return f, g / _STEP

    # maxcor 20 > len(z): L-BFGS keeps the whole curvature history; as many evaluations as the default
    # 10 (1 % more), to equal or lower optima (series B and its hold-outs: 4 of 14 fits lower by 0.7-9 nats)
    bounds = list(zip(lo * _STEP, hi * _STEP, strict=True))
    res = minimize(nll, z0 * _STEP, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": 100, "maxcor": 20})
    th = _profiled_theta(res.x / _STEP, D0, Ys, kern)
    return GroupGP(np.exp(th[:n]), float(np.exp(th[n]) * var), float(np.exp(th[n + 1]) * var), mean, kern,
                   float(np.exp(th[n + 2]) * var), float(np.exp(th[n + 3])))


def fit(
    q_rad: ArrayLike, E: ArrayLike, method: str = "gp", *, k: int = 48, fit_max: int = 400, seed: int = 0,
    kern: str = "matern32", arm: tuple[RobotModel, Array] | None = None, periodic: bool = False,
    prior_dist_rad: float | None = None,
) -> ResidualField:
    """A residual field from measured joints (J, n) and residual transforms E (J, 4, 4); arm = (robot
    model, X_0): the GP's prior mean is the arm trend fitted on the same poses. prior_dist_rad: idw's
    fade distance D if already known (2 region_radius(q), e.g. from region_radii), else computed."""
    if method not in METHODS:
        raise InputError(f"unknown field method '{method}' (choose from {', '.join(METHODS)})")
    q, E = np.asarray(q_rad, dtype=float), np.asarray(E, dtype=float)
    if len(q) < 4:
        raise DataError(f"a residual field needs at least 4 measured poses, got {len(q)}")
    with blas.single_thread():  # the build runs its own threads (see calib.blas)
        return _fit(q, E, method, k, fit_max, seed, kern, arm, periodic, prior_dist_rad)


def _fit(q: Array, E: Array, method: str, k: int, fit_max: int, seed: int, kern: str,
         arm: tuple[RobotModel, Array] | None, periodic: bool, prior_dist_rad: float | None) -> ResidualField:
    trend = None
    if method == "gp" and arm is not None:
        trend = arm_trend.fit(arm[0], q, to_vec(E), arm[1])
        E = _about(trend, q, E, trend.H_fit)
    base, v = _tangent(E)
    gp_t = gp_r = None
    prior = np.inf
    if method == "idw":  # twice the measured region (calib.correctors.Region)
        prior = 2.0 * region_radius(q) if prior_dist_rad is None else prior_dist_rad
    if method == "gp":  # the two groups' fits are independent: one thread each (LAPACK frees the GIL)
        # with a trend, length scales at most ELL_MAX_RAD: what the trend leaves is local, and a longer
        # scale on a joint would let a pose 40 deg away along it count as a neighbour (the field would
        # copy it instead of falling back on the trend, its prior mean)
        one = partial(fit_gp, kern=kern, fit_max=fit_max, periodic=periodic,
                      ell_max=ELL_MAX_RAD if trend is not None else np.inf)
        with ThreadPoolExecutor(max_workers=2) as ex:
            ft, fr = ex.submit(one, q, v[:, :3], seed=seed), ex.submit(one, q, v[:, 3:], seed=seed + 1)
            gp_t, gp_r = ft.result(), fr.result()
    return ResidualField(q, v, base, method, k if method == "gp" else 8, gp_t, gp_r, 2.0, prior, trend,
                         periodic and method == "gp")


def _about(trend: arm_trend.ArmTrend, q: Array, E: Array, H: Array | None = None) -> Array:
    """Residuals E seen from the trend: what the GP interpolates."""
    return se3.inv(from_vec(trend.mean(q, H))) @ E


def _tangent(E: Array) -> tuple[Array, Array]:
    """The residuals' Karcher-mean rotation and their 6-vectors about it."""
    base = rotations.karcher_mean(E[:, :3, :3])
    return base, np.concatenate([E[:, :3, 3], se3.rotvec_of(base.T @ E[:, :3, :3])], axis=1)


def cv_predict(f: ResidualField, E: ArrayLike, idx: ArrayLike, *, folds: int = 5, seed: int = 0
               ) -> FieldPrediction:
    """Cross-validated predictions at f's own poses idx, E (J, 4, 4) the residuals f was fitted on: each
    pose predicted without itself (leave-one-out in the interpolator, hyper-parameters kept) and, with a
    trend, by the trend refitted without the pose's fold (folds of idx), so that the figure judges
    what a new pose would get."""
    idx = np.asarray(idx, dtype=int)
    t = f.trend
    if t is None or t.stats_fit is None or t.H_fit is None or t.w_fit is None:
        return f.predict(f.q_rad[idx], exclude=idx)
    E = np.asarray(E, dtype=float)
    q, H_fit, st_fit, w_fit = f.q_rad, t.H_fit, t.stats_fit, t.w_fit
    part = np.random.default_rng(seed).permutation(len(idx)) % max(1, min(folds, len(idx)))
    f._share_trees(f)  # the search trees built once, before the folds share them
    for gp in (f.gp_t, f.gp_r):
        if gp is not None:
            f._tree(gp)

    def one(sel: np.ndarray) -> FieldPrediction:
        drop = idx[sel]
        st = st_fit - arm_trend.rows_stats(H_fit, drop, to_vec(E[drop]), w_fit)
        tk = arm_trend.solve(st, w_fit, t.model, t.X0, t.harmonics, like=t)
        base, v = _tangent(_about(tk, q, E, H_fit))
        fk = ResidualField(q, v, base, f.method, f.k, f.gp_t, f.gp_r, f.idw_power, f.prior_dist_rad, tk,
                           f.periodic)
        fk._share_trees(f)  # the trees depend on the poses and the length scales only
        return fk.predict(q[drop], exclude=drop)

    return _by_folds(one, [np.flatnonzero(part == k) for k in np.unique(part)], len(idx))


def predict_without(f: ResidualField, E: ArrayLike, keep: list[np.ndarray], idx: ArrayLike,
                    group: ArrayLike) -> FieldPrediction:
    """f's predictions at its poses idx (a far cross-validation), each from f refitted on its group's
    poses keep[group] only: hyper-parameters kept, the trend (if it kept its fit statistics) refitted
    without the other poses (else as fitted), the interpolation over those poses; E (J, 4, 4) the
    residuals f was fitted on. The groups side by side (calib.arm_trend.THREADS threads)."""
    E, idx, group = np.asarray(E, dtype=float), np.asarray(idx, dtype=int), np.asarray(group)
    q, t = f.q_rad, f.trend

    def one(sel: np.ndarray, kp: np.ndarray) -> FieldPrediction:
        Ek = E[kp]
        tk = None
        if t is not None and t.stats_fit is not None and t.H_fit is not None and t.w_fit is not None:
            drop = np.setdiff1d(np.arange(len(q)), kp)
            st = t.stats_fit - arm_trend.rows_stats(t.H_fit, drop, to_vec(E[drop]), t.w_fit)
            tk = arm_trend.solve(st, t.w_fit, t.model, t.X0, t.harmonics, like=t)
            Ek = se3.inv(from_vec(np.asarray(t.H_fit @ tk.beta)[kp])) @ Ek  # no copy of the basis
        elif t is not None:
            tk = t  # no fit statistics: the trend as fitted (it saw the group)
            Ek = se3.inv(from_vec(tk.mean(q[kp]))) @ Ek
        base, v = _tangent(Ek)
        fk = ResidualField(q[kp], v, base, f.method, f.k, f.gp_t, f.gp_r, f.idw_power, f.prior_dist_rad,
                           tk, f.periodic)
        return fk.predict(q[idx[sel]])

    groups = np.unique(group)
    return _by_folds(lambda sel, g: one(sel, keep[int(g)]),
                     [np.flatnonzero(group == g) for g in groups], len(idx), groups)


def _by_folds(one: Callable[..., FieldPrediction], sels: list[np.ndarray], M: int, args: Any = None
              ) -> FieldPrediction:
    """The predictions one(sel[, arg]) of folds sels (indices of M queries) in THREADS threads, the
    largest first (the threads finish together), put together in query order."""
    out = FieldPrediction(np.empty((M, 4, 4)), *np.empty((3, M)))
    order = sorted(range(len(sels)), key=lambda k: -len(sels[k]))
    # a handful of folds, not poses; one BLAS thread in each (calib.blas)
    with blas.single_thread(), ThreadPoolExecutor(max_workers=arm_trend.THREADS) as ex:
        futs = {k: ex.submit(one, sels[k], *(() if args is None else (args[k],))) for k in order}
        preds = [futs[k].result() for k in range(len(sels))]
    for sel, pr in zip(sels, preds, strict=True):
        out.E[sel], out.pos_var_mm2[sel], out.rot_var_rad2[sel], out.nearest_rad[sel] = (
            pr.E, pr.pos_var_mm2, pr.rot_var_rad2, pr.nearest_rad)
    return out


def region_radius(q_rad: ArrayLike, factor: float = 1.5) -> float:
    """The measured region's radius (Eq.-10 distance, rad): factor x the 99th percentile of the distance
    from each measured pose to its (n+1)-th nearest other pose. A query whose nearest measured pose is
    within it lies among the data; n+1 neighbours span the joint space locally, so a target next to its
    fiducials (the paper's pattern: 4 deg apart, 16 deg from the target) is inside, and a pose half-way
    to the next target is not."""
    q = np.ascontiguousarray(q_rad, dtype=float)
    k = min(q.shape[1] + 2, len(q))
    if k < 2:
        return float("inf")
    # the (n+2)-th nearest, self included, of the shared search (knn_l1: the same distances)
    return factor * _p99(knn_l1(q, q.shape[1] + 2 + SPARE)[0][:, k - 1])


SPARE = 8  # neighbours beyond region_radius's n + 2 in its search: region_radii's (16 for 6 joints, the
# dense table's N, whose search it then shares)
_KNN_MAX = 2
_knn_lock = threading.Lock()
_knn: dict[tuple[tuple[int, ...], int, bytes], tuple[Array, np.ndarray]] = {}


def knn_l1(q_rad: ArrayLike, k: int) -> tuple[Array, np.ndarray]:
    """Each pose's k nearest poses (itself among them) by the Eq.-10 distance: (J, k) distances and
    indices (read-only), those of cKDTree(q).query(q, k, p=1). Cached by content (the last two sets of
    poses): a dense build asks it of the same poses for the table's neighbourhoods, the region and the
    cross-validation's folds, from two threads (the second waits for the first's answer)."""
    q = np.ascontiguousarray(q_rad, dtype=float)
    J = len(q)
    k = min(k, J)
    key = (q.shape, k, q.tobytes())
    with _knn_lock:
        hit = _knn.get(key)
        if hit is None:
            d, i = cKDTree(q).query(q, k=k, p=1, workers=-1)
            hit = np.asarray(d, dtype=float).reshape(J, k), np.asarray(i).reshape(J, k)
            for a in hit:
                a.flags.writeable = False
            if len(_knn) >= _KNN_MAX:
                _knn.pop(next(iter(_knn)))
            _knn[key] = hit
        return hit


def _p99(d: Array) -> float:
    return float(np.quantile(d, 0.99)) or float("inf")


def region_radii(q_rad: ArrayLike, keeps: list[np.ndarray], factor: float = 1.5, spare: int = SPARE
                 ) -> list[float]:
    """region_radius(q_rad[keep], factor) for each keep (indices of poses), the same numbers from one
    neighbour search of all poses (a cross-validation's folds: most of the poses each time).

    Each kept pose's neighbours among the kept ones are its neighbours among all poses with the others
    struck out, in the same order and at the same distances: of its n + 2 + spare nearest, the (n+2)-th
    kept one is the kept set's (n+2)-th; a pose with fewer kept among them (next to what a fold leaves
    out) is searched again among the kept poses alone."""
    q = np.ascontiguousarray(q_rad, dtype=float)
    J, n = q.shape
    d, i = knn_l1(q, n + 2 + spare)
    out = []
    for keep in keeps:  # a handful of folds, not poses
        keep = np.asarray(keep, dtype=np.intp)
        k = min(n + 2, len(keep))
        if k < 2:
            out.append(float("inf"))
            continue
        kept = np.zeros(J, dtype=bool)
        kept[keep] = True
        count = np.cumsum(kept[i[keep]], axis=1)  # kept neighbours so far, self included
        found = count[:, -1] >= k
        col = np.argmax(count >= k, axis=1)
        dk = d[keep, col]
        if not found.all():
            lost = keep[~found]
            dl, _ = cKDTree(q[keep]).query(q[lost], k=k, p=1, workers=-1)
            dk[~found] = dl.reshape(len(lost), k)[:, -1]
        out.append(factor * _p99(dk))
    return out


def without_fit_data(f: ResidualField) -> ResidualField:
    """The field without what only its cross-validation needs (the trend's basis at the fitted poses:
    64 MB at 12,000 poses)."""
    if f.trend is None or f.trend.H_fit is None:
        return f
    return dataclasses.replace(f, trend=dataclasses.replace(f.trend, H_fit=None, stats_fit=None, w_fit=None))


def with_data(f: ResidualField, q_rad: ArrayLike, E: ArrayLike) -> ResidualField:
    """The same interpolator, fitted hyper-parameters and trend over other measured poses (e.g. all poses
    of a campaign after fitting on its fiducials): no refit."""
    q, E = np.asarray(q_rad, dtype=float), np.asarray(E, dtype=float)
    if f.trend is not None:
        E = _about(f.trend, q, E)
    base, v = _tangent(E)
    return without_fit_data(ResidualField(q, v, base, f.method, f.k, f.gp_t, f.gp_r, f.idw_power,
                                          f.prior_dist_rad, f.trend, f.periodic))
