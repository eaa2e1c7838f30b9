"""The residual field's trend: the part of the residuals that a linear model of the arm's errors explains.

What the global calibration misses is mostly the arm itself: placement (link length / twist / offset)
errors, joints that bend under gravity, and joint-angle errors that repeat with the joint's turn
(encoder eccentricity, gear run-out). To first order each of them adds a twist to the residual
E(q) = (R(q) X_0)^-1 Y_0 S, linear in the unknown parameters with a known joint-dependent column:

- a right twist xi of placement k (M_k -> M_k exp(xi)), k = 0..n: Ad((R X_0)^-1 C_k) xi, C_k the frame
  of placement k (C_0 = M_0 covers the sensor-to-base error, C_n = R covers the flange-to-plate one);
- a deflection of joint i proportional to the gravity torque of a unit mass at link l >= i, for
  gravity along each base axis (the torque is linear in the gravity vector, so any mounting is in the
  span; what the masses, compliances and the mounting are is left to the fit):
  tau_ild(q) Ad((R X_0)^-1 F_i) (0, a_i), d = z, x, y;
- joint-angle errors of joint i, sin(m q_i) and cos(m q_i) times the same joint column, m = 1..harmonics
  (periodic in the joint, additive over joints: encoder eccentricity at m = 1, a gear's transmission
  error at many cycles per turn; up to 32, which series B's UR10 needs).

The parameters are fitted by ridge regression on whitened residual components (translation mm and
rotation rad divided by their rms). The ridge, how many harmonics (HARMONIC_STEPS, one order for every
joint) and whether gravity along base x and y (a wall or tilted mount) the data support are chosen by a
cross-validation that leaves whole groups of poses out (`groups`): clusters of the poses in joint space,
so that the chosen model is the one that predicts away from the poses it was fitted on. A campaign
target's fiducials are one tight cluster and stay in one group (a few targets cannot pin 32 cycles per
turn: the CV then picks a low order); spread data is cut into BLOCKS spatial blocks by k-means on the
periodic embedding (sin q, cos q) (series B's UR10 then gets its high orders). Leaving a group out
subtracts its normal matrix (Stats), no refit. The coefficient covariance gives a predictive variance.
This is a model of what the field should look like, not a kinematic re-calibration: the robot's own
model is untouched, and the Gaussian process of calib.field interpolates whatever this trend leaves (the
trend is its prior mean: universal kriging).
"""

from __future__ import annotations

import os
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dormqr as _dormqr

from calib import blas, lapack, se3
from calib.kinematics import RobotModel
from calib.se3 import Array

# The largest number of harmonics per joint: a gear's transmission error repeats many times per turn of
# its joint, and on dense data high orders pay (series B's UR10: CV error 0.27 mm with 4 harmonics,
# 0.084 mm with 32). The group cross-validation picks the order among HARMONIC_STEPS up to it; sparse
# campaigns get low ones (with 32 on the simulated cell's 8 targets the ISO test lands at 0.37 mm, with
# 4 at 0.028 mm).
HARMONICS = 32
HARMONIC_STEPS = (0, 2, 4, 8, 12, 16, 24, 32)
BLOCKS = 8  # spatial blocks of the group cross-validation on spread data
# poses within LINK_RAD (chord of the periodic embedding) are linked; a linked cluster no wider than
# TIGHT_RAD (a target and its fiducials, a pose and its repeats) is never split between groups
LINK_RAD, TIGHT_RAD = np.radians(10.0), np.radians(20.0)
LINK_NEIGHBOURS = 8
SELECT_MAX = 3000  # poses the model is chosen on (the choice needs no more; the fit uses all)
MIN_GROUPS = 3  # fewer groups than this: the ridge and the model are chosen by GCV
LAMBDAS_REL = np.logspace(-12, 0, 49)  # ridge grid, relative to the largest eigenvalue of the normal matrix
DF_MAX_FRACTION = 0.5
# threads of the cross-validation's folds and spectra, group statistics and basis: the cores this
# process may use (2 on a 2-core machine), BLAS on one thread meanwhile (calib.blas)
_CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
THREADS = max(1, min(8, _CORES))
# gravity directions of the torque columns, in the robot base: z first (upright or ceiling mount alone)
GRAVITY_AXES = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def n_params(n_joints: int, harmonics: int = HARMONICS) -> int:
    """Columns of the basis: 6 per placement, one per (joint, link at or after it, gravity axis), 2 per
    harmonic and joint."""
    n = n_joints
    return 6 * (n + 1) + len(GRAVITY_AXES) * n * (n + 1) // 2 + 2 * harmonics * n


def _adjoint_apply(G: Array, xi: Array) -> Array:
    """Ad(G) xi for G (..., 4, 4) and twists xi (..., 6) = (v, w): (R v + p x R w, R w)."""
    Rw = np.einsum("...ij,...j->...i", G[..., :3, :3], xi[..., 3:])
    Rv = np.einsum("...ij,...j->...i", G[..., :3, :3], xi[..., :3])
    return np.concatenate([Rv + np.cross(G[..., :3, 3], Rw), Rw], axis=-1)


def basis(model: RobotModel, q: Array, X0: Array, harmonics: int = HARMONICS, out: Array | None = None
          ) -> Array:
    """The trend's columns at joints q (J, n): (J, 6, P), residual components (mm, rad) per unit parameter.

    Written block by block into one array (views; out, if given), since at 12,000 poses the basis is
    60 MB (280 MB with 32 harmonics)."""
    q = np.asarray(q, dtype=float).reshape(-1, model.n_joints)
    J, n = q.shape
    H = np.empty((J, 6, n_params(n, harmonics))) if out is None else out
    F, T = model.joint_frames(q)  # (J, n, 4, 4), (J, 4, 4)
    TXinv = se3.inv(T @ np.asarray(X0, dtype=float))[:, None]  # (J, 1, 4, 4)
    # placements: Ad((R X_0)^-1 C_k), C_k = F_k Rot(a_k, q_k)^-1 the frame before joint k turns, C_n = R
    unturn = se3.from_rotvec(-model.axes * q[..., None])  # (J, n, 4, 4)
    G = TXinv @ np.concatenate([F @ unturn, T[:, None]], axis=1)  # (J, n+1, 4, 4)
    Rg = np.moveaxis(G[..., :3, :3], 1, 2)  # (J, 3, n+1, 3): [res, placement, par]
    pR = np.moveaxis(se3.skew(G[..., :3, 3]) @ G[..., :3, :3], 1, 2)
    place = H[:, :, : 6 * (n + 1)].reshape(J, 6, n + 1, 6)  # a view
    place[:, :3, :, :3], place[:, :3, :, 3:] = Rg, pR
    place[:, 3:, :, :3], place[:, 3:, :, 3:] = 0.0, Rg
    # joint columns Ad((R X_0)^-1 F_i) (0, a_i): the residual per radian of joint i
    xi = np.zeros((J, n, 6))
    xi[..., 3:] = model.axes
    jcol = np.swapaxes(_adjoint_apply(TXinv @ F, xi), 1, 2)  # (J, 6, n)
    # gravity torque about joint i of a unit mass at link l (the joint origins after i, then the flange),
    # gravity along each base axis d
    a_base = np.einsum("jnab,nb->jna", F[..., :3, :3], model.axes)  # joint axes in the base
    p = F[..., :3, 3] / 1000.0
    c = np.concatenate([p[:, 1:], T[:, None, :3, 3] / 1000.0], axis=1)  # (J, n, 3) mass positions, m
    i, link = np.triu_indices(n)  # (i, l), l >= i, in row order
    lever = c[:, link] - p[:, i]  # (J, pairs, 3)
    # a_i . (lever x g) = g . (a_i x lever): one cross product per (i, l), then one per gravity axis
    ax = a_base[:, i]
    cr = np.stack([ax[..., 1] * lever[..., 2] - ax[..., 2] * lever[..., 1],
                   ax[..., 2] * lever[..., 0] - ax[..., 0] * lever[..., 2],
                   ax[..., 0] * lever[..., 1] - ax[..., 1] * lever[..., 0]], axis=1)  # (J, 3, pairs)
    tau = np.einsum("dk,jkp->jdp", GRAVITY_AXES, cr)  # (J, d, pairs)
    g0, ng = 6 * (n + 1), len(i)
    grav = H[:, :, g0 : g0 + len(GRAVITY_AXES) * ng].reshape(J, 6, len(GRAVITY_AXES), ng)  # a view
    np.multiply(jcol[:, :, None, i], tau[:, None], out=grav)
    # joint-angle harmonics: sin(m q_i), cos(m q_i) times joint i's column, per joint (m, sin/cos)
    # sin(m q) + i cos(m q) = i conj(e^{i q})^m: powers by a running product (32 sin/cos of every joint
    # would cost more than the rest of the basis), read as (sin, cos) pairs
    z = np.broadcast_to(np.exp(-1j * q)[:, :, None], (J, n, harmonics))
    sc = (1j * np.cumprod(z, axis=-1)).view(float).reshape(J, n, 2 * harmonics)
    h0 = g0 + len(GRAVITY_AXES) * ng
    # into the view: a (J, 6, n, 2 harmonics) temporary would cost ten times the product
    np.multiply(jcol[..., None], sc[:, None], out=H[:, :, h0:].reshape(J, 6, n, 2 * harmonics))
    return H


def _basis_threads(model: RobotModel, q: Array, X0: Array, harmonics: int) -> Array:
    """basis(model, q, X0, harmonics) by THREADS chunks of poses in parallel (numpy's array operations
    free the GIL; each pose's columns are the same as in one piece)."""
    J, n = len(q), model.n_joints
    H = np.empty((J, 6, n_params(n, harmonics)))
    cut = np.linspace(0, J, THREADS + 1).astype(int)
    with ThreadPoolExecutor(max_workers=THREADS) as ex:  # a few chunks, not poses
        list(ex.map(lambda a, b: basis(model, q[a:b], X0, harmonics, out=H[a:b]), cut[:-1], cut[1:]))
    return H


@dataclass
class Stats:
    """Sufficient statistics of the whitened least squares: additive over poses (folds subtract)."""

    G: Array  # (P, P) A^T A
    r: Array  # (P,) A^T b
    bb: float
    n_obs: int

    def __sub__(self, o: Stats) -> Stats:
        return Stats(self.G - o.G, self.r - o.r, self.bb - o.bb, self.n_obs - o.n_obs)

    def __add__(self, o: Stats) -> Stats:
        return Stats(self.G + o.G, self.r + o.r, self.bb + o.bb, self.n_obs + o.n_obs)

    def take(self, cols: NDArray[np.intp]) -> Stats:
        """The statistics of the columns cols only."""
        return Stats(self.G[np.ix_(cols, cols)], self.r[cols], self.bb, self.n_obs)


def weights(v: Array) -> Array:
    """Whitening weights (6,): 1 / rms of the translation and of the rotation components."""
    v = np.asarray(v, dtype=float)
    wt = 1.0 / max(float(np.sqrt(np.mean(v[:, :3] ** 2))), 1e-12)
    wr = 1.0 / max(float(np.sqrt(np.mean(v[:, 3:] ** 2))), 1e-15)
    return np.array([wt] * 3 + [wr] * 3)


def stats(H: Array, v: Array, w: Array) -> Stats:
    """A = W H, b = W v over poses (J, 6, P) / (J, 6)."""
    return _whitened(H * w[None, :, None], v, w)


def rows_stats(H: Array, rows: NDArray[np.intp], v: Array, w: Array) -> Stats:
    """stats(H[rows], v, w), the same numbers, whitening the one copy of the rows in place (a fold of
    a cross-validation: its statistics are subtracted from the fit's)."""
    A = H[rows]
    A *= w[None, :, None]
    return _whitened(A, v, w)


def _whitened(A: Array, v: Array, w: Array) -> Stats:
    """The statistics of the whitened basis A = W H and the residuals v (whitened here)."""
    b = np.asarray(v, dtype=float) * w
    A2 = A.reshape(-1, A.shape[-1])
    return Stats(A2.T @ A2, A2.T @ b.ravel(), float(b.ravel() @ b.ravel()), b.size)


def group_stats(H: Array, v: Array, w: Array, groups: NDArray[np.intp]) -> list[Stats]:
    """Stats of each group (labels 0..G-1): their sum is the whole fit's, at the cost of one (each group's
    whitened basis is one copy of its rows, never the whole fit's); the groups in THREADS threads (the
    products free the GIL)."""
    v = np.asarray(v, dtype=float)

    def one(g: int) -> Stats:
        rows = np.flatnonzero(groups == g)
        return rows_stats(H, rows, v[rows], w)

    with ThreadPoolExecutor(max_workers=THREADS) as ex:  # a handful of groups, not poses
        return list(ex.map(one, range(int(groups.max()) + 1)))


def _basis_group_stats(model: RobotModel, q: Array, v: Array, X0: Array, harmonics: int, w: Array,
                       groups: NDArray[np.intp]) -> list[Stats]:
    """group_stats(basis(model, q, X0, harmonics), v, w, groups), the same numbers (a pose's columns do
    not depend on the poses beside it), with each group's basis made and whitened in place: no basis of
    every pose, no copy of its rows. The groups in THREADS threads, the largest first."""
    v = np.asarray(v, dtype=float)

    def one(g: int) -> Stats:
        rows = np.flatnonzero(groups == g)
        A = basis(model, q[rows], X0, harmonics)
        A *= w[None, :, None]
        return _whitened(A, v[rows], w)

    n_groups = int(groups.max()) + 1
    order = np.argsort(-np.bincount(groups, minlength=n_groups), kind="stable")
    with ThreadPoolExecutor(max_workers=THREADS) as ex:  # a handful of groups, not poses
        futs = {int(g): ex.submit(one, int(g)) for g in order}
        return [futs[g].result() for g in range(n_groups)]


def _kmeans(x: Array, k: int, seed: int, iters: int = 12) -> NDArray[np.intp]:
    """Labels (J,) of k-means on the rows of x: k-means++ seeding, a few Lloyd steps (vectorized over
    poses; loops over the k centres and the steps only)."""
    rng = np.random.default_rng(seed)
    c = [x[rng.integers(len(x))]]
    d2 = np.sum((x - c[0]) ** 2, axis=1)
    for _ in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else None
        c.append(x[rng.choice(len(x), p=p)])
        d2 = np.minimum(d2, np.sum((x - c[-1]) ** 2, axis=1))
    C = np.array(c)
    lab = np.zeros(len(x), dtype=np.intp)
    for _ in range(iters):
        lab = np.argmin(np.sum(x * x, 1)[:, None] - 2.0 * x @ C.T + np.sum(C * C, 1), axis=1)
        cnt = np.bincount(lab, minlength=k)
        s = np.zeros_like(C)
        np.add.at(s, lab, x)
        C = np.where(cnt[:, None] > 0, s / np.maximum(cnt, 1)[:, None], C)
    return lab


def groups_of(q: Array, k: int = BLOCKS, seed: int = 0) -> NDArray[np.intp]:
    """Cross-validation groups (J,), labels 0..G-1: k-means blocks of the periodic embedding (sin q,
    cos q) (its chord per joint is 2 sin(dq/2): q and q + 2 pi one state), with every tight cluster (a
    target and its fiducials, a pose and its repeats: linked within LINK_RAD, no wider than TIGHT_RAD)
    kept whole in the block most of it fell in."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    q = np.asarray(q, dtype=float)
    J = len(q)
    x = np.concatenate([np.sin(q), np.cos(q)], axis=1)
    k = min(k, J)
    if k < 2:
        return np.zeros(J, dtype=np.intp)
    lab = _kmeans(x, k, seed)
    # links to the nearest few within LINK_RAD (bounded work on dense data; a target's fiducials chain)
    kn = min(LINK_NEIGHBOURS + 1, J)
    d, nb = cKDTree(x).query(x, k=kn, distance_upper_bound=2.0 * np.sin(LINK_RAD / 2))
    d, nb = d.reshape(J, kn), nb.reshape(J, kn)
    ok = np.isfinite(d)
    rows = np.broadcast_to(np.arange(J)[:, None], nb.shape)
    adj = coo_matrix((np.ones(int(ok.sum())), (rows[ok], nb[ok])), shape=(J, J))
    nc, comp = connected_components(adj, directed=False)
    cnt = np.bincount(comp, minlength=nc)
    cent = np.zeros((nc, x.shape[1]))
    np.add.at(cent, comp, x)
    cent /= cnt[:, None]
    width = np.zeros(nc)
    np.maximum.at(width, comp, np.linalg.norm(x - cent[comp], axis=1))
    votes = np.zeros((nc, k))
    np.add.at(votes, (comp, lab), 1.0)
    tight = width[comp] <= 2.0 * np.sin(TIGHT_RAD / 2)
    lab = np.where(tight, np.argmax(votes, axis=1)[comp], lab)
    return np.unique(lab, return_inverse=True)[1].astype(np.intp)


@dataclass
class ArmTrend:
    """Fitted coefficients (P,) in residual units and their covariance; bound to its model and X_0."""

    beta: Array
    cov: Array
    harmonics: int  # of the basis
    lambda_rel: float
    model: RobotModel
    X0: Array
    harmonics_used: int = HARMONICS  # chosen by the cross-validation; the other harmonics' coefficients are 0
    gravity_axes_used: int = len(GRAVITY_AXES)  # 1: z only, 3: x and y too (chosen by the cross-validation)
    selection: str = "gcv"  # how the model was chosen: "group-cv" (n_groups groups), "gcv" or "fixed"
    n_groups: int = 0
    # the fit's basis, statistics and weights, kept in memory only: cross-validation folds subtract theirs
    H_fit: Array | None = field(default=None, repr=False)
    stats_fit: Stats | None = field(default=None, repr=False)
    w_fit: Array | None = field(default=None, repr=False)

    def basis(self, q: Array) -> Array:
        return basis(self.model, q, self.X0, self.harmonics)

    def mean(self, q: Array, H: Array | None = None) -> Array:
        """Trend residual vectors (M, 6) at joints q (H: their basis, if already computed)."""
        return np.asarray((self.basis(q) if H is None else H) @ self.beta)

    def var(self, q: Array, H: Array | None = None) -> Array:
        """Predictive variance (M, 6) of the trend's components (its coefficients' uncertainty)."""
        H = self.basis(q) if H is None else H
        return np.asarray(np.einsum("mcp,mcp->mc", H @ self.cov, H))

    def params(self) -> dict[str, Any]:
        return {"harmonics": self.harmonics, "harmonics_used": self.harmonics_used,
                "gravity_axes_used": self.gravity_axes_used, "n_params": len(self.beta),
                "lambda_rel": self.lambda_rel, "selection": self.selection, "n_groups": self.n_groups}


def _columns(n: int, harmonics: int, used: int, axes: int) -> NDArray[np.intp]:
    """Indices of the basis columns of a model with `used` <= harmonics harmonics and the gravity
    columns of the first `axes` gravity axes."""
    place, ng = 6 * (n + 1), n * (n + 1) // 2
    h0 = place + len(GRAVITY_AXES) * ng
    per = np.arange(2 * used)
    return np.concatenate([np.arange(place + axes * ng),
                           (h0 + 2 * harmonics * np.arange(n)[:, None] + per).ravel()]).astype(np.intp)


@dataclass
class _Eig:
    """The column-normalised normal matrix of one model's columns in its eigenbasis."""

    c: Array  # (P,) column norms
    ev: Array  # (P,) eigenvalues
    V: Array  # (P, P) eigenvectors
    g: Array  # (P,) V^T (r / c)

    @classmethod
    def of(cls, G: Array, r: Array, c: Array) -> _Eig:
        ev, V = np.linalg.eigh(G / np.outer(c, c))
        return cls(c, np.maximum(ev, 0.0), V, V.T @ (r / c))

    def betas(self, lam: Array) -> Array:
        """Ridge coefficients (L, P) at each ridge lam (L,)."""
        return np.asarray(((self.g / (self.ev[None, :] + lam[:, None])) @ self.V.T) / self.c)


def _block(G: Array, cols: NDArray[np.intp]) -> Array:
    """G's rows and columns cols (distinct, sorted): G itself (no copy; read only) if that is all of them."""
    return G if len(cols) == len(G) else G[np.ix_(cols, cols)]


def _norms(G: Array) -> Array:
    c = np.sqrt(np.maximum(np.diag(G), 0.0))
    c[c == 0] = 1.0
    return c


def _gcv_scores(s: Stats, e: _Eig, lam: Array) -> tuple[Array, Array, Array]:
    """GCV score, residual sum of squares and degrees of freedom at each ridge (L,)."""
    d = e.ev[None, :] + lam[:, None]  # (L, P)
    rss = s.bb - np.sum(e.g**2 * (2.0 / d - e.ev / d**2), axis=1)
    df = np.sum(e.ev / d, axis=1)
    gcv = s.n_obs * np.maximum(rss, 0.0) / np.maximum(s.n_obs - df, 1.0) ** 2
    return gcv, rss, df


def _ridges(ev: Array, lam_rel: Array) -> Array:
    """The ridge grid of a model: lam_rel relative to the largest eigenvalue ev[-1] of its normal matrix."""
    return np.asarray(lam_rel * max(float(ev[-1]), 1e-300))


def _spectrum(G: Array, c: Array) -> Array:
    """The eigenvalues (ascending, clamped to 0) of the column-normalised G, as in _Eig.of: without the
    eigenvectors, less than half the work (LAPACK dsterf on the tridiagonal form)."""
    return np.asarray(np.maximum(np.linalg.eigvalsh(G / np.outer(c, c)), 0.0))


@dataclass
class _Tridiagonal:
    """A symmetric matrix G = Q T Q^T by one Householder tridiagonalisation (LAPACK dsytrd, about a
    third of an eigendecomposition's work: no eigenvectors): ridge solutions at many ridges for one
    tridiagonal solve each and one back-transform of them all."""

    refl: Array  # (P-1, P-1) the reflectors of Q = H_1 ... H_{P-1} (below the diagonal)
    tau: Array  # (P-1,)
    d: Array  # (P,) T's diagonal
    e: Array  # (P-1,) T's subdiagonal

    @classmethod
    def of(cls, G: Array) -> _Tridiagonal | None:
        """G (P, P) symmetric, P >= 2, overwritten; None if LAPACK fails."""
        a, d, e, tau, info = lapack.dsytrd_lower(G.T)  # G.T: Fortran order, no copy
        # (LAPACK dormtr for the lower triangle is dormqr on the trailing rows: Q's first row and
        # column are e_1)
        return None if info != 0 else cls(a[1:, :-1], tau, d, e)

    def betas(self, g: Array, lam: Array) -> Array | None:
        """(G + lam_k)^-1 g (L, P) at every ridge lam (L,); None where some T + lam_k is not numerically
        positive definite (its Cholesky fails): the caller falls back on the eigendecomposition, which
        clamps negative eigenvalues to 0."""
        lw = max(1, 64 * len(lam))
        z = np.array(g, dtype=float)[:, None]
        z[1:] = _dormqr("L", "T", self.refl, self.tau, z[1:], lw)[0]
        # every ridge's T + lam_k in one block-diagonal tridiagonal system (the blocks uncoupled by zero
        # subdiagonal entries: each block's LDL^T and solution are those of its own, one call for all)
        P, L = len(g), len(lam)
        e = np.zeros((L, P))
        e[:, :-1] = self.e
        y, info = lapack.dptsv((self.d[None, :] + lam[:, None]).ravel(), e.ravel()[:-1], np.tile(z[:, 0], L))
        if info != 0:
            return None
        Y = np.asfortranarray(y.reshape(L, P).T)
        Y[1:] = _dormqr("L", "N", self.refl, self.tau, Y[1:], lw)[0]
        return np.asarray(Y.T)


def _fold_sse(s: Stats, f: Stats, cols: NDArray[np.intp], Gm: Array, c: Array, cc: Array,
              whole: Future[Array], lam_rel: Array) -> Array:
    """The whitened squared error (L,) at each ridge of the left-out group f, predicted by the trend
    fitted on the others (the whole fit's statistics minus the group's: a downdate, no refit; Gm the
    whole fit's normal matrix of the model's columns cols, c their norms, cc = c c^T). One
    tridiagonalisation serves every ridge (whole: the whole fit's eigenvalues, which set the ridges);
    where it cannot (a ridge too small for the matrix's rounding), one eigendecomposition."""
    Gf, rf = _block(f.G, cols), f.r[cols]
    r = s.r[cols] - rf
    Gn = Gm - Gf
    Gn /= cc
    tri = _Tridiagonal.of(Gn) if len(cols) > 1 else None
    lam = _ridges(whole.result(), lam_rel)  # after the tridiagonalisation: the whole fit is done by then
    Bn = None if tri is None else tri.betas(r / c, lam)
    B = _Eig.of(Gm - Gf, r, c).betas(lam) if Bn is None else Bn / c
    return np.asarray(f.bb - 2.0 * B @ rf + np.einsum("lp,lp->l", B @ Gf, B))


def _solution(s: Stats, e: _Eig, lam: float) -> tuple[Array, Array]:
    """Coefficients and their posterior covariance at ridge lam, Cov(beta_n) = sigma^2 (G + lam)^-1 (the
    ridge is a Gaussian prior of variance sigma^2 / lam), the column normalisation undone. Not the
    sampling covariance sigma^2 (G + lam)^-1 G (G + lam)^-1, which vanishes where the data excite no
    column: it called the trend certain in a joint range never measured (series B's far split: wrist
    angles 3-10 deg beyond every training one, the bound held for 48 % of them; with the prior 100 %)."""
    _, rss, df = _gcv_scores(s, e, np.array([lam]))
    sigma2 = max(float(rss[0]), 0.0) / max(s.n_obs - float(df[0]), 1.0)
    di = e.ev + lam
    cov = ((e.V * (sigma2 / di)) @ e.V.T) / np.outer(e.c, e.c)
    return (e.V @ (e.g / di)) / e.c, cov


def _choose(s: Stats, models: list[NDArray[np.intp]], folds: list[Stats] | None, lam_rel: Array
            ) -> list[tuple[float, _Eig | None, float, float]]:
    """Best ridge of the grid lam_rel for each model (its columns), by the group cross-validation's error
    (folds) or else GCV: (score, eigendecomposition, ridge, lambda_rel) per model (see _solution). With
    folds the models' eigenvalues are enough (the ridge grid, the degrees of freedom): no
    eigendecomposition (None; _Chosen.solution makes the chosen model's).

    Every model's spectrum (or eigendecomposition) and every fold's scores is one task of THREADS threads
    (calib.blas keeps BLAS to one thread meanwhile), the largest first so that the threads finish
    together; each fold's waits for its model's whole fit (its ridge grid) only after its own
    tridiagonalisation, and the whole fits are queued first, so none waits for a task not started.
    numpy's eigvalsh / eigh, LAPACK dormqr and calib.lapack's dsytrd and dptsv free the GIL."""
    Gs = [_block(s.G, cols) for cols in models]
    cs = [_norms(G) for G in Gs]
    ccs = [np.outer(c, c) for c in cs] if folds else []
    order = sorted(range(len(models)), key=lambda m: -len(models[m]))
    with ThreadPoolExecutor(max_workers=THREADS) as ex:
        if folds:
            spec = {m: ex.submit(_spectrum, Gs[m], cs[m]) for m in order}
            sse = {(m, k): ex.submit(_fold_sse, s, f, models[m], Gs[m], cs[m], ccs[m], spec[m], lam_rel)
                   for m in order for k, f in enumerate(folds)}
        else:
            eig = {m: ex.submit(_Eig.of, Gs[m], s.r[models[m]], cs[m]) for m in order}
        out: list[tuple[float, _Eig | None, float, float]] = []
        for m in range(len(models)):  # a handful of models, not poses
            e = None
            if folds:
                ev = spec[m].result()
                lm = _ridges(ev, lam_rel)
                df = np.sum(ev / (ev[None, :] + lm[:, None]), axis=1)
                score = np.sum([sse[m, k].result() for k in range(len(folds))], axis=0)
            else:
                e = eig[m].result()
                lm = _ridges(e.ev, lam_rel)
                score, _, df = _gcv_scores(s, e, lm)
            # GCV is 0/0 where the trend interpolates the data (more columns than observations): a trend
            # may spend at most half the observations' degrees of freedom, else the strongest ridge
            score = np.where(df <= DF_MAX_FRACTION * s.n_obs, score, np.inf)
            i = int(np.argmin(score)) if np.isfinite(score).any() else len(lm) - 1
            out.append((float(score[i]), e, float(lm[i]), float(lam_rel[i])))
    return out


@dataclass
class _Chosen:
    """A model chosen by the cross-validation: its columns, harmonics, gravity axes and ridge."""

    cols: NDArray[np.intp]
    used: int
    axes: int
    lam_rel: float
    selection: str
    n_groups: int
    e: _Eig | None  # its eigendecomposition, if _choose made it
    lam: float  # the absolute ridge (of e's grid, if e)

    def solution(self, s: Stats) -> tuple[_Eig, float]:
        """The eigendecomposition and absolute ridge of the chosen model on s (its statistics)."""
        if self.e is not None:
            return self.e, self.lam
        G = _block(s.G, self.cols)
        e = _Eig.of(G, s.r[self.cols], _norms(G))  # as _choose's GCV makes it, bit for bit, and its ridge
        return e, float(_ridges(e.ev, np.array([self.lam_rel]))[0])


def _select(s: Stats, n: int, harmonics: int, like: ArmTrend | None, folds: list[Stats] | None,
            fixed: bool) -> _Chosen:
    """The model and ridge of solve (see there), without the solution."""
    best: tuple[float, NDArray[np.intp], _Eig | None, float, float, int, int] | None = None

    def consider(cands: list[tuple[int, int]], lam_rel: Array = LAMBDAS_REL) -> None:
        nonlocal best
        models = [_columns(n, harmonics, used, axes) for used, axes in cands]
        for (score, e, lam, lr), cols, (used, axes) in zip(_choose(s, models, folds, lam_rel), models, cands,
                                                           strict=True):
            if best is None or score < best[0]:  # ties: the first (the smaller model)
                best = (score, cols, e, lam, lr, used, axes)

    if like is not None:
        consider([(like.harmonics_used, like.gravity_axes_used)], np.array([like.lambda_rel]))
    else:  # a handful of nested models, not a loop over poses: harmonics with every gravity axis, then
        # gravity along z only at the chosen harmonics
        steps = [harmonics] if fixed else sorted({h for h in HARMONIC_STEPS if h <= harmonics} | {harmonics})
        # every step: a gear's error lives at its own order, not below it
        consider([(used, len(GRAVITY_AXES)) for used in steps])
        assert best is not None
        consider([(best[5], 1)])
    assert best is not None
    _, cols, e, lam_abs, lam, used, axes = best
    how = like.selection if like is not None else "fixed" if fixed else "group-cv" if folds else "gcv"
    n_groups = len(folds or ()) if like is None else like.n_groups
    return _Chosen(cols, used, axes, lam, how, n_groups, e, lam_abs)


def solve(s: Stats, w: Array, model: RobotModel, X0: Array, harmonics: int = HARMONICS,
          like: ArmTrend | None = None, folds: list[Stats] | None = None, fixed: bool = False) -> ArmTrend:
    """Ridge solution on column-normalised normal equations: the number of harmonics (HARMONIC_STEPS up
    to harmonics; all of them if fixed), gravity along z only or along every base axis, and the ridge
    chosen by the group cross-validation (folds: the left-out groups' statistics, see group_stats) or,
    without folds, by generalized cross-validation. Coefficients of the columns a smaller model leaves
    out are zero, so every trend uses the same basis. like: keep that trend's harmonics, gravity axes,
    ridge and selection (cross-validation folds refit the coefficients only)."""
    n = model.n_joints
    ch = _select(s, n, harmonics, like, folds, fixed)
    b, cv = _solution(s, *ch.solution(s))
    P = n_params(n, harmonics)
    beta, cov = np.zeros(P), np.zeros((P, P))
    beta[ch.cols], cov[np.ix_(ch.cols, ch.cols)] = b, cv
    cov = 0.5 * (cov + cov.T)
    return ArmTrend(beta, cov, harmonics, ch.lam_rel, model, np.asarray(X0, dtype=float), ch.used, ch.axes,
                    ch.selection, ch.n_groups)


def fit(model: RobotModel, q: Array, v: Array, X0: Array, harmonics: int | None = None,
        groups: ArrayLike | None = None, seed: int = 0) -> ArmTrend:
    """The trend of residual vectors v (J, 6: mm, rad) measured at joints q (J, n), keeping its basis,
    statistics and weights (of the chosen order) for cross-validation folds (calib.field.cv_predict).

    harmonics None: the order (up to HARMONICS), the gravity axes and the ridge are chosen by the group
    cross-validation, groups (J,) the poses' group labels (e.g. campaign targets), by default
    groups_of(q); an int fixes the order (the gravity axes and ridge are still chosen). Beyond
    SELECT_MAX poses the choice is made on a random SELECT_MAX of them (their groups), then the chosen
    model is fitted on all."""
    with blas.single_thread():  # the cross-validation runs its own threads (see calib.blas)
        return _fit(model, q, v, X0, harmonics, groups, seed)


def _fit(model: RobotModel, q: Array, v: Array, X0: Array, harmonics: int | None, groups: ArrayLike | None,
         seed: int) -> ArmTrend:
    q, v = np.asarray(q, dtype=float).reshape(-1, model.n_joints), np.asarray(v, dtype=float)
    J, n = q.shape
    top = HARMONICS if harmonics is None else int(harmonics)
    w = weights(v)
    lab = None if groups is None else np.unique(np.asarray(groups).ravel(), return_inverse=True)[1]
    sub = np.arange(J) if J <= SELECT_MAX else np.sort(
        np.random.default_rng(seed).choice(J, SELECT_MAX, replace=False))
    lab_s = groups_of(q[sub]) if lab is None else np.unique(lab[sub], return_inverse=True)[1]
    lab_s = lab_s.astype(np.intp)
    grouped = bool(lab_s.max() + 1 >= MIN_GROUPS)
    if len(sub) < J and grouped:  # the subset's basis is not kept: the groups' statistics only
        H = np.empty((0, 6, 0))  # (not needed)
        folds: list[Stats] | None = _basis_group_stats(model, q[sub], v[sub], X0, top, w, lab_s)
    else:
        H = _basis_threads(model, q[sub], X0, top)
        folds = group_stats(H, v[sub], w, lab_s) if grouped else None
    st = stats(H, v[sub], w) if folds is None else sum(folds[1:], folds[0])
    if len(sub) == J:
        t = solve(st, w, model, X0, top, folds=folds, fixed=harmonics is not None)
        used, axes, lam_rel = t.harmonics_used, t.gravity_axes_used, t.lambda_rel
        how, n_groups = t.selection, t.n_groups
        # keep the basis of the chosen order only: smaller tables, faster queries, the same predictions
        keep = _columns(n, top, used, len(GRAVITY_AXES))
        H, st = H[..., keep], st.take(keep)
        beta, cov = t.beta[keep], t.cov[np.ix_(keep, keep)]
    else:  # the chosen model and ridge on every pose (the choice's own solution is not needed)
        ch = _select(st, n, top, None, folds, harmonics is not None)
        used, axes, lam_rel, how, n_groups = ch.used, ch.axes, ch.lam_rel, ch.selection, ch.n_groups
        keep = _columns(n, top, used, len(GRAVITY_AXES))
        del H, folds
        H = _basis_threads(model, q, X0, used)
        st = stats(H, v, w)  # in one piece: a sum in another order changes the last bits of an
        # ill-conditioned fit's covariance
        cols = _columns(n, used, used, axes)
        _, e, lam_abs, _ = _choose(st, [cols], None, np.array([lam_rel]))[0]
        assert e is not None
        b, cv = _solution(st, e, lam_abs)
        beta, cov = np.zeros(len(keep)), np.zeros((len(keep), len(keep)))
        beta[cols], cov[np.ix_(cols, cols)] = b, 0.5 * (cv + cv.T)
    out = ArmTrend(beta, cov, used, lam_rel, model, np.asarray(X0, dtype=float), used, axes, how, n_groups)
    out.H_fit, out.stats_fit, out.w_fit = H, st, w
    return out
