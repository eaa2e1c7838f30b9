"""The paper's simulation (Sect. 4.3): every IK solution of a pose, perturbed joints, and the local
calibrations of a target whose fiducials sit in its own arm configuration or in another one.

All IK solutions: damped Gauss-Newton (RobotModel.ik) from many seeds at once (a grid of the
configuration-defining sign patterns plus random seeds), converged solutions inside the joint limits,
wrapped to (-pi, pi] and deduplicated. A joint held fixed (the LWR's theta_3 = 0) is removed from the
chain first (`fix_joints`), so the 7-joint arm has, like a six-joint one, up to eight solutions.

The measurement (the paper's surrogate): the robot believes R = FK(theta_p) with theta_p = o + theta,
the sensor sees S = Y^-1 F_true(theta) X, F_true the nominal chain (plus gravity compliance if given).
Radians and mm.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from calib import handeye, metrics, se3
from calib.errors import InputError
from calib.kinematics import RobotModel
from calib.se3 import Array
from calib.true_arm import TrueArm

# The paper's o (Sect. 5), degrees, for the 7-joint LWR; joint 3 is held at 0.
PAPER_OFFSET_DEG = (0.02, -0.016, 0.0, 0.015, 0.012, -0.17, 0.018)


def paper_offset_rad(n_joints: int) -> Array:
    """The paper's o for a 7-joint arm; for a 6-joint arm the same values without the held joint 3."""
    o = np.radians(PAPER_OFFSET_DEG)
    if n_joints == 7:
        return o
    if n_joints == 6:
        return np.delete(o, 2)
    raise InputError(f"the paper's offset is defined for 6 or 7 joints, not {n_joints}: give one per joint")


def fix_joints(model: RobotModel, fixed: tuple[int, ...]) -> RobotModel:
    """The chain with the given joints held at 0: their (identity) rotations folded into the placements."""
    if not fixed:
        return model
    keep = [i for i in range(model.n_joints) if i not in fixed]
    P = list(model.placements)
    for i in sorted(fixed, reverse=True):  # M_i Rot(0) M_{i+1} = M_i M_{i+1}
        P[i] = P[i] @ P[i + 1]
        del P[i + 1]
    return replace(model, name=f"{model.name}[fixed {','.join(str(i + 1) for i in fixed)}]",
                   joint_names=tuple(model.joint_names[i] for i in keep), placements=np.array(P),
                   axes=model.axes[keep], lower_rad=model.lower_rad[keep], upper_rad=model.upper_rad[keep],
                   velocity_rad_s=model.velocity_rad_s[keep])


def expand(q_reduced: ArrayLike, fixed: tuple[int, ...], n_joints: int) -> Array:
    """Reduced joints (..., n - len(fixed)) → full joints (..., n) with the fixed ones at 0."""
    q_reduced = np.asarray(q_reduced, dtype=float)
    out = np.zeros(q_reduced.shape[:-1] + (n_joints,))
    out[..., [i for i in range(n_joints) if i not in fixed]] = q_reduced
    return out


def wrap(q: ArrayLike) -> Array:
    """Angles wrapped to (-pi, pi]."""
    return -((-np.asarray(q, dtype=float) + np.pi) % (2 * np.pi) - np.pi)


def _seeds(model: RobotModel, n_random: int, rng: np.random.Generator) -> Array:
    """Seeds: every sign pattern of ±pi/2 on the joints (2^n, the branches of shoulder, elbow and wrist),
    plus random joints inside the limits (within ±pi)."""
    n = model.n_joints
    grid = (np.indices((2,) * n).reshape(n, -1).T * 2.0 - 1.0) * (np.pi / 2)
    lo, hi = np.maximum(model.lower_rad, -np.pi), np.minimum(model.upper_rad, np.pi)
    return np.concatenate([grid, rng.uniform(lo, hi, (n_random, n))])


@dataclass(frozen=True)
class Solutions:
    """All IK solutions of K poses: q (K, M, n) padded with NaN, count (K,)."""

    q: Array
    count: np.ndarray


def all_ik(model: RobotModel, T: ArrayLike, *, n_random: int = 64, seed: int = 0, tol_rad: float = 1e-4,
           max_iter: int = 100) -> Solutions:
    """Every distinct IK solution of each pose T (K, 4, 4) inside the joint limits, batched over poses and
    seeds; solutions are wrapped to (-pi, pi] (q and q + 2 pi are one arm configuration)."""
    T = np.asarray(T, dtype=float).reshape(-1, 4, 4)
    seeds = _seeds(model, n_random, np.random.default_rng(seed))
    K, M = len(T), len(seeds)
    TT = np.broadcast_to(T[:, None], (K, M, 4, 4))
    q0 = _approach(model, TT, np.broadcast_to(seeds, (K, M, model.n_joints)).copy(), max_iter)
    q, ok = model.ik(TT, q0, tol_mm=1e-6, tol_rad=1e-9, max_iter=20)
    q = wrap(q)
    ok &= model.within_limits(q)
    # distinct: a solution is kept unless an earlier converged one lies within tol (vectorized over K)
    d = np.abs(wrap(q[:, :, None] - q[:, None])).max(-1)  # (K, M, M)
    earlier = np.tril(np.ones((M, M), dtype=bool), -1)
    dup = ((d < tol_rad) & earlier & ok[:, None, :]).any(-1)
    keep = ok & ~dup
    count = keep.sum(1)
    out = np.full((K, max(int(count.max()), 1), model.n_joints), np.nan)
    rows, cols = np.nonzero(keep)
    rank = np.cumsum(keep, axis=1)[rows, cols] - 1
    out[rows, rank] = q[rows, cols]
    return Solutions(out, count)


def _approach(model: RobotModel, T: Array, q: Array, iters: int, max_step_rad: float = 0.3,
              rad_weight_mm: float = 1000.0, damping: float = 1e-2) -> Array:
    """Levenberg-Marquardt steps clamped to max_step_rad from far seeds (plain Gauss-Newton overshoots
    there); RobotModel.ik then polishes. Batched over all poses and seeds."""
    w = np.array([1.0, 1.0, 1.0, rad_weight_mm, rad_weight_mm, rad_weight_mm])
    lam = damping * rad_weight_mm**2 * np.eye(model.n_joints)
    for _ in range(iters):
        F, J = model.jacobian(q)
        M = T[..., :3, :3] @ np.swapaxes(F[..., :3, :3], -1, -2)
        e = np.concatenate([T[..., :3, 3] - F[..., :3, 3], se3.rotvec_of(M)], axis=-1) * w
        Jw = J * w[:, None]
        JT = np.swapaxes(Jw, -1, -2)
        dq = np.linalg.solve(JT @ Jw + lam, JT @ e[..., None])[..., 0]
        norm = np.abs(dq).max(-1, keepdims=True)
        q = q + dq * np.minimum(1.0, max_step_rad / np.maximum(norm, 1e-300))
    return q


def nearest(sol: Solutions, q_ref: ArrayLike, *, other: bool = False, same_tol_rad: float = np.radians(30.0)
            ) -> tuple[Array, se3.Mask]:
    """Per pose, the solution nearest q_ref (K, n) by the Eq.-10 distance, or with other=True the nearest
    one in another arm configuration (farther than same_tol_rad in some joint). Returns (K, n) joints
    and a mask of poses that have such a solution (where not, q_ref's nearest is returned)."""
    q_ref = np.asarray(q_ref, dtype=float)
    diff = np.abs(wrap(sol.q - q_ref[:, None]))
    dist = np.where(np.isnan(diff).any(-1), np.inf, np.nan_to_num(diff, nan=np.inf).sum(-1))
    if other:
        dist_other = np.where(np.nan_to_num(diff, nan=0.0).max(-1) > same_tol_rad, dist, np.inf)
        has = se3.bools(np.isfinite(dist_other).any(1))
        dist = np.where(has[:, None], dist_other, dist)
    else:
        has = se3.bools(np.isfinite(dist).any(1))
    i = np.argmin(dist, axis=1)
    q = sol.q[np.arange(len(i)), i]
    near_ref = q_ref + wrap(q - q_ref)  # the same angles, unwrapped next to q_ref where the limits allow
    sol_model_ok = se3.bools(np.isfinite(near_ref).all(-1))
    return se3.floats(np.where(sol_model_ok[:, None], near_ref, q)), has


def measure(model: RobotModel, q: ArrayLike, o: ArrayLike, X: ArrayLike, Y: ArrayLike,
            arm: TrueArm | None = None) -> tuple[Array, Array]:
    """The paper's surrogate data at joints theta (..., n): R = FK(o + theta) (the robot's belief) and
    S = Y^-1 F_true(theta) X, F_true the nominal FK or `arm` (e.g. with gravity compliance)."""
    q = np.asarray(q, dtype=float)
    F = model.fk(q) if arm is None else arm.flange(q)
    return model.fk(q + np.asarray(o, dtype=float)), se3.inv(np.asarray(Y)) @ F @ np.asarray(X)


@dataclass(frozen=True)
class ScenarioResult:
    """Local calibrations of K targets from their fiducials (one scenario): eta, p, delta theta."""

    eta_rad: Array  # (K,)
    p_mm: Array
    delta_theta_rad: Array
    degenerate: np.ndarray


def local_errors(model: RobotModel, q_target: ArrayLike, q_fid: ArrayLike, o: ArrayLike, X: ArrayLike,
                 Y: ArrayLike, arm: TrueArm | None = None) -> ScenarioResult:
    """Each target's (X_k, Y_k) from its fiducials (K, F, n) and the errors at the target (K, n), Eq. 4."""
    q_target, q_fid = np.asarray(q_target, dtype=float), np.asarray(q_fid, dtype=float)
    R_f, S_f = measure(model, q_fid, o, X, Y, arm)
    R_t, S_t = measure(model, q_target, o, X, Y, arm)
    he = handeye.shah(R_f, S_f, on_degenerate="flag")
    eta, p = metrics.target_errors(R_t, S_t, he.X, he.Y)
    dth = metrics.delta_theta(q_target, q_fid)
    return ScenarioResult(eta, p, dth, np.asarray(he.degenerate, dtype=bool))
