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
rotation rad divided by their rms); the ridge, how many harmonics (HARMONIC_STEPS) and whether gravity
along base x and y (a wall or tilted mount) the data support are chosen by generalized cross-validation
on the fitted poses; the coefficient covariance gives a predictive variance. This is a model of what
the field should look like, not a kinematic re-calibration: the robot's own model is untouched, and
the Gaussian process of calib.field interpolates whatever this trend leaves (the trend is its prior
mean: universal kriging).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calib import se3
from calib.kinematics import RobotModel
from calib.se3 import Array

# Harmonics per joint, by default. A gear's transmission error repeats many times per turn of its joint,
# and on dense data higher orders pay (series B's UR10: CV error 0.27 mm with 4 harmonics, 0.084 mm with
# 32; fit(..., harmonics=32) gives them), but GCV picks them on sparse campaigns too, where the fiducials
# of a few targets cannot pin 32 cycles per turn and the trend then extrapolates badly between targets
# (the simulated cell's ISO test: 0.37 mm corrected with 32, 0.028 mm with 4). Until the order is chosen
# by a cross-validation that leaves whole targets out, the default stays 4.
HARMONICS = 4
# the nested numbers of harmonics GCV chooses among (those up to the fit's `harmonics`)
HARMONIC_STEPS = (0, 2, 4, 8, 12, 16, 24, 32)
LAMBDAS_REL = np.logspace(-12, 0, 49)  # ridge grid, relative to the largest eigenvalue of the normal matrix
DF_MAX_FRACTION = 0.5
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


def basis(model: RobotModel, q: Array, X0: Array, harmonics: int = HARMONICS) -> Array:
    """The trend's columns at joints q (J, n): (J, 6, P), residual components (mm, rad) per unit parameter.

    Written block by block into one array (views), since at 12,000 poses the basis is 64 MB."""
    q = np.asarray(q, dtype=float).reshape(-1, model.n_joints)
    J, n = q.shape
    H = np.empty((J, 6, n_params(n, harmonics)))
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
    lever = c[:, None, :, :] - p[:, :, None, :]  # (J, i, l, 3)
    tau = np.einsum("jia,jilda->jdil", a_base, np.cross(lever[:, :, :, None, :], GRAVITY_AXES))
    i, link = np.triu_indices(n)  # (i, l), l >= i, in row order
    g0, ng = 6 * (n + 1), len(i)
    grav = H[:, :, g0 : g0 + len(GRAVITY_AXES) * ng].reshape(J, 6, len(GRAVITY_AXES), ng)  # a view
    grav[:] = jcol[:, :, None, i] * tau[:, None, :, i, link]
    # joint-angle harmonics: sin(m q_i), cos(m q_i) times joint i's column, per joint (m, sin/cos)
    ang = q[:, :, None] * np.arange(1, harmonics + 1)  # (J, n, M)
    sc = np.stack([np.sin(ang), np.cos(ang)], axis=-1).reshape(J, n, 2 * harmonics)
    h0 = g0 + len(GRAVITY_AXES) * ng
    H[:, :, h0:].reshape(J, 6, n, 2 * harmonics)[:] = jcol[..., None] * sc[:, None]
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


def weights(v: Array) -> Array:
    """Whitening weights (6,): 1 / rms of the translation and of the rotation components."""
    v = np.asarray(v, dtype=float)
    wt = 1.0 / max(float(np.sqrt(np.mean(v[:, :3] ** 2))), 1e-12)
    wr = 1.0 / max(float(np.sqrt(np.mean(v[:, 3:] ** 2))), 1e-15)
    return np.array([wt] * 3 + [wr] * 3)


def stats(H: Array, v: Array, w: Array) -> Stats:
    """A = W H, b = W v over poses (J, 6, P) / (J, 6)."""
    A = H * w[None, :, None]
    b = np.asarray(v, dtype=float) * w
    A2 = A.reshape(-1, A.shape[-1])
    return Stats(A2.T @ A2, A2.T @ b.ravel(), float(b.ravel() @ b.ravel()), b.size)


@dataclass
class ArmTrend:
    """Fitted coefficients (P,) in residual units and their covariance; bound to its model and X_0."""

    beta: Array
    cov: Array
    harmonics: int  # of the basis
    lambda_rel: float
    model: RobotModel
    X0: Array
    harmonics_used: int = HARMONICS  # chosen by GCV; the other harmonics' coefficients are zero
    gravity_axes_used: int = len(GRAVITY_AXES)  # 1: z only, 3: x and y too (chosen by GCV)
    # the fit's basis, statistics and weights, kept in memory only: cross-validation folds subtract theirs
    H_fit: Array | None = field(default=None, repr=False)
    stats_fit: Stats | None = field(default=None, repr=False)
    w_fit: Array | None = field(default=None, repr=False)

    def basis(self, q: Array) -> Array:
        return basis(self.model, q, self.X0, self.harmonics)

    def mean(self, q: Array, H: Array | None = None) -> Array:
        """Trend residual vectors (M, 6) at joints q (H: their basis, if already computed)."""
        return (self.basis(q) if H is None else H) @ self.beta

    def var(self, q: Array, H: Array | None = None) -> Array:
        """Predictive variance (M, 6) of the trend's components (its coefficients' uncertainty)."""
        H = self.basis(q) if H is None else H
        return np.einsum("mcp,mcp->mc", H @ self.cov, H)

    def params(self) -> dict:
        return {"harmonics": self.harmonics, "harmonics_used": self.harmonics_used,
                "gravity_axes_used": self.gravity_axes_used, "n_params": len(self.beta),
                "lambda_rel": self.lambda_rel}


def _columns(n: int, harmonics: int, used: int, axes: int) -> np.ndarray:
    """Indices of the basis columns of a model with `used` <= harmonics harmonics and the gravity
    columns of the first `axes` gravity axes."""
    place, ng = 6 * (n + 1), n * (n + 1) // 2
    h0 = place + len(GRAVITY_AXES) * ng
    per = np.arange(2 * used)
    return np.concatenate([np.arange(place + axes * ng),
                           (h0 + 2 * harmonics * np.arange(n)[:, None] + per).ravel()])


def _ridge(s: Stats, cols: np.ndarray) -> tuple[float, Array, Array, float]:
    """GCV-best ridge on the columns cols: (GCV score, coefficients, covariance, lambda_rel)."""
    G, r = s.G[np.ix_(cols, cols)], s.r[cols]
    c = np.sqrt(np.maximum(np.diag(G), 0.0))
    c[c == 0] = 1.0
    ev, V = np.linalg.eigh(G / np.outer(c, c))
    ev = np.maximum(ev, 0.0)
    g = V.T @ (r / c)  # = S U^T b in SVD terms
    lam = LAMBDAS_REL * max(float(ev[-1]), 1e-300)
    d = ev[None, :] + lam[:, None]  # (L, P)
    rss = s.bb - np.sum(g**2 * (2.0 / d - ev / d**2), axis=1)
    df = np.sum(ev / d, axis=1)
    gcv = s.n_obs * np.maximum(rss, 0.0) / np.maximum(s.n_obs - df, 1.0) ** 2
    # GCV is 0/0 where the trend interpolates the data (more columns than observations): a trend may
    # spend at most half the observations' degrees of freedom, else the strongest ridge of the grid
    gcv = np.where(df <= DF_MAX_FRACTION * s.n_obs, gcv, np.inf)
    i = int(np.argmin(gcv)) if np.isfinite(gcv).any() else len(lam) - 1
    di = d[i]
    sigma2 = max(float(rss[i]), 0.0) / max(s.n_obs - float(df[i]), 1.0)
    # Cov(beta_n) = sigma^2 (G + lam)^-1 G (G + lam)^-1, then the column normalisation undone
    cov = ((V * (sigma2 * ev / di**2)) @ V.T) / np.outer(c, c)
    return float(gcv[i]), (V @ (g / di)) / c, cov, float(LAMBDAS_REL[i])


def solve(s: Stats, w: Array, model: RobotModel, X0: Array, harmonics: int = HARMONICS,
          like: ArmTrend | None = None) -> ArmTrend:
    """Ridge solution: the number of harmonics (HARMONIC_STEPS up to harmonics), gravity along z only or
    along every base axis, and the ridge chosen by generalized cross-validation, on column-normalised
    normal equations. Coefficients of the columns a smaller model leaves out are zero, so every trend
    uses the same basis. like: keep that trend's harmonics and gravity axes (cross-validation folds
    refit the ridge only)."""
    n = model.n_joints
    best = None

    def consider(used: int, axes: int) -> None:
        nonlocal best
        cols = _columns(n, harmonics, used, axes)
        score, b, cv, lam = _ridge(s, cols)
        if best is None or score < best[0]:
            best = (score, cols, b, cv, lam, used, axes)

    if like is not None:
        consider(like.harmonics_used, like.gravity_axes_used)
    else:  # a handful of nested models, not a loop over poses: harmonics with every gravity axis, then
        # gravity along z only at the chosen harmonics
        for used in sorted({h for h in HARMONIC_STEPS if h <= harmonics} | {harmonics}):
            consider(used, len(GRAVITY_AXES))
        consider(best[5], 1)
    _, cols, b, cv, lam, used, axes = best
    P = n_params(n, harmonics)
    beta, cov = np.zeros(P), np.zeros((P, P))
    beta[cols], cov[np.ix_(cols, cols)] = b, cv
    cov = 0.5 * (cov + cov.T)
    return ArmTrend(beta, cov, harmonics, lam, model, np.asarray(X0, dtype=float), used, axes)


def fit(model: RobotModel, q: Array, v: Array, X0: Array, harmonics: int = HARMONICS) -> ArmTrend:
    """The trend of residual vectors v (J, 6: mm, rad) measured at joints q (J, n), keeping its basis,
    statistics and weights for cross-validation folds (calib.field.cv_predict)."""
    H = basis(model, q, X0, harmonics)
    w = weights(v)
    st = stats(H, v, w)
    t = solve(st, w, model, X0, harmonics)
    t.H_fit, t.stats_fit, t.w_fit = H, st, w
    return t
