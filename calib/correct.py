"""The modified cycle of the paper's Fig. 1: a commanded world/sensor pose becomes a robot pose through
the local calibration closest to it, T_R = Y_k T_S X_k^-1, and optionally joints by IK.

Entry choice:
- "cartesian": the entry whose target position (sensor frame) is nearest, optionally adding
  orient_weight_mm_per_rad times the orientation difference; its domain is the ball of its fiducials
  (domain.radius_mm).
- "joint": IK with the global calibration (seeded at the Cartesian-nearest entry's joints) gives q, then
  the entry nearest by the Eq.-10 joint distance sum |dq| among those whose joint domain (widened by
  domain_margin_deg) contains q. The paper's lesson: similar joints, similar errors.
A pose outside every entry's domain uses the global calibration (entry -1, in_domain False); so does a
pose whose stage-1 IK failed ("joint"): unconverged joints cannot place it in any joint domain.
Degenerate entries (quality flag "degenerate") are never chosen.

IK (ik=True) is seeded at the chosen entry's target joints ("cartesian"; the nearest entry's for a
global fallback) or at the global-calibration joints of stage 1 ("joint": seeded at an entry's target
joints and lying inside the chosen entry's joint domain; where stage 1 failed, at that entry's target
joints), so the solution stays in the arm configuration the entry was measured in. Per-table
constants (stacked Y_k, X_k^-1, centred target positions) are built once per table object.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, TypedDict, Unpack

import numpy as np
from numpy.typing import ArrayLike

from calib import correctors, se3
from calib.correctors import registry
from calib.errors import InputError
from calib.kinematics import RobotModel
from calib.se3 import Array
from calib.table import CalibrationTable

Choice = Literal["joint", "cartesian"]


@dataclass
class Correction:
    """Corrected robot-frame flange poses; entry -1 means the global calibration was used.

    q_rad is NaN and ik_ok False where IK was not asked for (ik=False). Where IK was asked for but did
    not converge within joint limits, ik_ok is False and q_rad holds the last iterate (for diagnosis
    only: never command it)."""

    T_R: Array  # (..., 4, 4)
    q_rad: Array  # (..., n)
    entry: np.ndarray  # (...,) index into the table's entries, -1 = global
    in_domain: np.ndarray  # (...,) in an entry's domain (nearest-local), in the measured region (others)
    ik_ok: np.ndarray  # (...,) bool
    warnings: list[str] = field(default_factory=list)
    corrector: str = registry.DEFAULT
    # predicted errors and 95 % bounds (None for a table without a corrector block, NaN where a pose has
    # no joints) and the fallback to the global one
    p_pred_mm: Array | None = None
    eta_pred_rad: Array | None = None
    bound95_p_mm: Array | None = None
    fallback: np.ndarray | None = None
    bound95_eta_rad: Array | None = None


@dataclass(frozen=True)
class _Prepared:
    """Per-table constants of the correction, built once per table object."""

    p_c: Array  # (K, 3) target positions, centred on their mean (keeps the distance expansion exact)
    centre: Array  # (3,)
    p2: Array  # (K,) squared norms of p_c
    R_t: Array  # (K, 3, 3)
    Y: Array  # (K+1, 4, 4); the last row is the global Y_0
    X_inv: Array  # (K+1, 4, 4); the last row is X_0^-1
    q_c: Array  # (K, n)
    lo: Array
    hi: Array
    r2: Array  # (K,) squared domain radii; -1 for unusable entries
    usable: np.ndarray
    unusable_inf: Array  # (K,) 0 for usable entries, inf for the others: argmin(cost + it) skips them
    nan_q: Array  # (n,) NaN joints of a pose without IK (copied, never handed out)


def _prepare(table: CalibrationTable) -> _Prepared:
    cached = table.__dict__.get("_correct_prepared")
    if isinstance(cached, _Prepared):
        return cached
    p = table.S_target[:, :3, 3]
    centre = p.mean(axis=0) if len(p) else np.zeros(3)
    p_c = p - centre
    usable = table.usable
    prep = _Prepared(
        p_c=p_c, centre=centre, p2=np.einsum("ki,ki->k", p_c, p_c), R_t=table.S_target[:, :3, :3],
        Y=np.concatenate([table.Y, table.Y0[None]]), X_inv=np.concatenate([table.X_inv, table.X0_inv[None]]),
        q_c=table.q_centre_rad, lo=table.domain_lo_rad, hi=table.domain_hi_rad,
        r2=np.where(usable, table.radius_mm**2, -1.0), usable=usable,
        unusable_inf=np.where(usable, 0.0, np.inf), nan_q=np.full(table.q_centre_rad.shape[1], np.nan),
    )
    table.__dict__["_correct_prepared"] = prep
    return prep


def _trace_products(R: Array, R_t: Array) -> Array:
    """tr(R_k^T R_m) for every pair (M, K): one matrix product of the flattened rotations (einsum's
    generic loop took ~0.06 s of a 200-pose correction against a 1,000-entry table)."""
    return np.asarray(R.reshape(len(R), 9) @ R_t.reshape(len(R_t), 9).T)


def _cartesian_cost(prep: _Prepared, T: Array, orient_weight_mm_per_rad: float) -> tuple[Array, Array]:
    """Squared distances (M, K) of the poses to every target, and the cost used for the choice."""
    p = T[:, :3, 3] - prep.centre
    d2 = np.maximum(np.einsum("mi,mi->m", p, p)[:, None] - 2.0 * (p @ prep.p_c.T) + prep.p2, 0.0)
    if not orient_weight_mm_per_rad:
        return d2, d2
    # angle between orientations from tr(R_k^T R) = sum of elementwise products
    c = (_trace_products(T[:, :3, :3], prep.R_t) - 1.0) / 2.0
    ang = np.arccos(np.clip(c, -1.0, 1.0))
    return d2, (np.sqrt(d2) + orient_weight_mm_per_rad * ang) ** 2


def _pick(cost: Array, inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best entry among those whose domain holds the pose; K (= global) where none does."""
    K = cost.shape[1]
    masked = np.where(inside, cost, np.inf)
    k = np.argmin(masked, axis=1) if K else np.zeros(len(cost), dtype=int)
    found = inside.any(axis=1) if K else np.zeros(len(cost), dtype=bool)
    return np.asarray(np.where(found, k, K)), np.asarray(found)


def _joint_domain(prep: _Prepared, q: Array, margin_rad: float) -> tuple[Array, np.ndarray]:
    """Eq.-10 distances (M, K) of joints q to every entry centre, and whether q lies in each domain."""
    M, K = len(q), len(prep.q_c)
    if M * K * q.shape[1] < 1_000_000:  # small batches: one (M, K, n) pass
        qm = q[:, None, :]
        dist = np.abs(qm - prep.q_c).sum(axis=-1)
        inside = ((qm >= prep.lo - margin_rad) & (qm <= prep.hi + margin_rad)).all(axis=-1) & prep.usable
        return np.asarray(dist, dtype=float), np.asarray(inside)
    dist = np.zeros((M, K))
    inside = np.broadcast_to(prep.usable, (M, K)).copy()
    for j in range(q.shape[1]):  # loop over joints keeps the temporaries at (M, K)
        qj = q[:, j : j + 1]
        dist += np.abs(qj - prep.q_c[:, j])
        inside &= (qj >= prep.lo[:, j] - margin_rad) & (qj <= prep.hi[:, j] + margin_rad)
    return dist, inside


# Stage 1 only decides which joint domain (widened by domain_margin_deg) holds the pose: 0.01 mm and
# 1e-5 rad put q within ~1e-5 rad, far inside any margin, and spare the Gauss-Newton step a tighter
# tolerance would cost; the final IK (ik_tol_mm, ik_tol_rad) starts from there.
class _IKOptions(TypedDict, total=False):
    tol_mm: float
    tol_rad: float
    max_iter: int


_STAGE1_IK: _IKOptions = {"tol_mm": 1e-2, "tol_rad": 1e-5, "max_iter": 20}


def _ik(model: RobotModel, T: Array, seed: Array, **kw: Unpack[_IKOptions]) -> tuple[Array, np.ndarray]:
    """Batched IK; a single pose goes through the model's unbatched fast path."""
    if len(T) == 1:
        q, ok = model.ik(T[0], seed[0], **kw)
        return q[None], np.asarray(ok).reshape(1)
    q, ok = model.ik(T, seed, **kw)
    return q, np.asarray(ok)


# The stage-1 seed: the usable entry nearest in position AND orientation (a wrist turned over is another
# configuration 100s of mm "away"), 1 deg weighing as 5 mm; where joints are known (q_seed), those.
SEED_ORIENT_MM_PER_RAD = 5.0 * 180.0 / math.pi
PATH_STEPS = 8
_FAR_RAD = math.pi / 2


def _seed_entry(prep: _Prepared, T: Array) -> np.ndarray | None:
    """Index (M,) of the usable entry nearest each pose by position + SEED_ORIENT_MM_PER_RAD x angle."""
    if not prep.usable.any():
        return None
    d2, _ = _cartesian_cost(prep, T, 0.0)
    c = (_trace_products(T[:, :3, :3], prep.R_t) - 1.0) / 2.0
    cost = np.sqrt(d2) + SEED_ORIENT_MM_PER_RAD * np.arccos(np.clip(c, -1.0, 1.0))
    return np.asarray(np.argmin(cost + prep.unusable_inf, axis=1))


def _stage1(model: RobotModel, prep: _Prepared, T_R0: Array, T: Array, q_seed: Array | None
            ) -> tuple[Array, np.ndarray, Array]:
    """Joints of the global solution T_R0 (M, 4, 4): seeded at q_seed or at the seed entry's joints;
    where Gauss-Newton fails or turns a joint by more than 90 degrees, walked along a path from the seed
    (kinematics.ik path_steps), so the answer stays in the seed's arm configuration. (q0, ok0, seed)."""
    M, n = len(T), model.n_joints
    if q_seed is not None:
        seed = np.array(np.broadcast_to(q_seed, (M, n)), dtype=float)
    else:
        k0 = _seed_entry(prep, T)
        seed = prep.q_c[k0] if k0 is not None else np.zeros((M, n))
    q0, ok0 = _ik(model, T_R0, seed, **_STAGE1_IK)
    redo = ~ok0 | (np.abs(q0 - seed).max(axis=1) > _FAR_RAD)
    if redo.any():
        qp, okp = model.ik(T_R0[redo], seed[redo], path_steps=PATH_STEPS, **_STAGE1_IK)
        q0[redo], ok0[redo] = qp, okp
    return q0, ok0, seed


def correct(
    table: CalibrationTable,
    T_S: ArrayLike,
    model: RobotModel,
    choice: Choice = "joint",
    ik: bool = True,
    *,
    orient_weight_mm_per_rad: float = 0.0,
    domain_margin_deg: float = 1.0,
    ik_tol_mm: float = 1e-6,
    ik_tol_rad: float = 1e-9,
    corrector: str | None = None,
    q_seed: ArrayLike | None = None,
) -> Correction:
    """Robot-frame flange poses (and joints) for commanded end-effector poses T_S (..., 4, 4) in the
    sensor/world frame. See the module docstring for how the entry is chosen.

    corrector: None = the table's default (nearest-local for a table without a corrector block);
    "auto" = the table's cross-validated choice. q_seed (..., n) or (n,): joints known for the poses
    (e.g. the robot's current or planned ones): they seed the IK and so choose the arm configuration."""
    if choice not in ("joint", "cartesian"):
        raise InputError(f"unknown entry choice '{choice}' (choose 'joint' or 'cartesian')")
    table.check_model(model)
    T_S = np.asarray(T_S, dtype=float)
    if T_S.shape[-2:] != (4, 4):
        raise InputError(f"commanded poses must be (..., 4, 4) transforms, got shape {T_S.shape}")
    _check_rigid(T_S)
    name = table.default_corrector if corrector is None else corrector
    state = correctors.state_of(table, model)
    registry.check_name(name)
    if state is None and (name == registry.AUTO or not registry.get(name).uses_entries):
        raise InputError(f"corrector '{name}' needs a table built with it (localcal build --corrector "
                         f"{name}); this table holds {registry.DEFAULT} calibrations only")
    if name == registry.AUTO:
        assert state is not None
        name = state.auto
    seed_q = None if q_seed is None else _seed_array(q_seed, T_S.shape[:-2], model.n_joints)
    if not registry.get(name).uses_entries:
        assert state is not None
        return _correct_state(table, state, name, T_S, model, ik, seed_q, ik_tol_mm, ik_tol_rad)
    out = _correct_local(table, T_S, model, choice, ik, orient_weight_mm_per_rad, domain_margin_deg,
                         ik_tol_mm, ik_tol_rad, seed_q)
    if state is not None:
        _local_predictions(out, table, state, model)
    return out


def _seed_array(q_seed: ArrayLike, lead: tuple[int, ...], n: int) -> Array:
    q = np.asarray(q_seed, dtype=float)
    try:
        q = np.broadcast_to(q, lead + (n,)).reshape(-1, n)
    except ValueError:
        raise InputError(f"q_seed must be ({n},) or one row per pose, got shape {q.shape}") from None
    if not np.isfinite(q).all():
        raise InputError("q_seed contains non-finite joints")
    return q


def _local_predictions(c: Correction, table: CalibrationTable, state: correctors.Fitted,
                       model: RobotModel) -> None:
    """Predicted errors of a nearest-local correction: its entry's disagreement with the GP field at the
    joints plus the field's variance (calib.correctors.local_vs_field) when the table holds the field, else
    the CV error model at the Eq.-10 distance of the joints to the entry's centre; a fallback is
    predicted as the global calibration."""
    q = np.asarray(c.q_rad, dtype=float).reshape(-1, table.n_joints)
    entry = np.asarray(c.entry).reshape(-1)
    fb = entry < 0
    k = np.maximum(entry, 0)
    qn = np.nan_to_num(q)
    near = state.region.nearest(qn)
    em_l, em_g = state.error_models[registry.DEFAULT], state.error_models[registry.GLOBAL]
    if em_l.from_field and state.field_gp is not None:
        pl, el = correctors.local_vs_field(model.fk(qn), table.X[k], table.Y[k], state.X0, state.Y0,
                                           state.field_gp.predict(qn))
    else:
        pl, el = em_l.predict(np.abs(qn - table.q_centre_rad[k]).sum(-1))
    pg, eg, bg, beg = em_g.output(*em_g.predict(near), near)
    pl, el, bl, bel = em_l.output(pl, el, near)
    lead = np.shape(c.entry)
    c.p_pred_mm = np.where(fb, pg, pl).reshape(lead)
    c.eta_pred_rad = np.where(fb, eg, el).reshape(lead)
    c.bound95_p_mm = np.where(fb, bg, bl).reshape(lead)
    c.bound95_eta_rad = np.where(fb, beg, bel).reshape(lead)
    c.fallback = fb.reshape(lead)
    if np.isnan(q).any():  # no joints (ik=False or failed): no distance, no prediction
        bad = np.isnan(q).any(axis=1).reshape(lead)
        for a in (c.p_pred_mm, c.eta_pred_rad, c.bound95_p_mm, c.bound95_eta_rad):
            a[bad] = np.nan


FIELD_ITERATIONS = 3


def _correct_state(table: CalibrationTable, state: correctors.Fitted, name: str, T_S: Array,
                   model: RobotModel, ik: bool, q_seed: Array | None, tol_mm: float, tol_rad: float
                   ) -> Correction:
    """global / field / field-idw: joints by IK of the global solution, then (fields) the fixed point
    q -> X(q) = X_0 E(q) -> T_R = Y_0 T_S X(q)^-1 -> IK seeded at q, FIELD_ITERATIONS times, batched."""
    lead = T_S.shape[:-2]
    T = T_S.reshape(-1, 4, 4)
    M, n = len(T), model.n_joints
    prep = _prepare(table)
    K = len(prep.q_c)
    warnings: list[str] = []
    T_R = prep.Y[K] @ T @ prep.X_inv[K]
    q, ok, _ = _stage1(model, prep, T_R, T, q_seed)
    if not ok.all():
        warnings.append(f"{int((~ok).sum())} of {M} poses: IK with the global calibration failed in the "
                        "seed's arm configuration; global calibration used, no joints")
    varies = registry.get(name).varies
    fb = np.asarray(~ok if varies else np.zeros(M, dtype=bool))
    glob = state.error_models[registry.GLOBAL]
    near = state.region.nearest(q)
    p_pred, eta_pred, bound, bound_eta = glob.output(*glob.predict(near), near)
    if varies and ok.any():
        idx = np.flatnonzero(ok)
        qi = q[idx]
        for _ in range(FIELD_ITERATIONS):
            at = state.correction(name, qi, model)
            T_R[idx] = at.Y @ T[idx] @ se3.inv(at.X)
            qi, oki = _ik(model, T_R[idx], qi, tol_mm=tol_mm, tol_rad=tol_rad)
        q[idx], ok[idx] = qi, oki
        p_pred[idx], eta_pred[idx], bound[idx], bound_eta[idx] = at.out
        fb[idx] |= at.fallback
    near = state.region.nearest(q)
    inside = state.region.inside(near)
    if ik:
        if not varies:
            q, ok = _ik(model, T_R, q, tol_mm=tol_mm, tol_rad=tol_rad)
        if not ok.all():
            warnings.append(f"{int((~ok).sum())} of {M} poses: IK did not converge within joint limits in "
                            "the seed's arm configuration")
    else:
        q = np.full((M, n), np.nan)
        ok_ik = np.zeros(M, dtype=bool)
    if (~inside).any():
        warnings.append(f"{int((~inside).sum())} of {M} poses outside the measured region: predicted errors "
                        "are extrapolated")
    ik_ok = ok if ik else ok_ik
    return Correction(
        T_R=T_R.reshape(lead + (4, 4)), q_rad=q.reshape(lead + (n,)), entry=np.full(lead, -1),
        in_domain=inside.reshape(lead), ik_ok=ik_ok.reshape(lead), warnings=warnings, corrector=name,
        p_pred_mm=p_pred.reshape(lead), eta_pred_rad=eta_pred.reshape(lead),
        bound95_p_mm=bound.reshape(lead), fallback=fb.reshape(lead), bound95_eta_rad=bound_eta.reshape(lead),
    )


def _correct_local(
    table: CalibrationTable, T_S: Array, model: RobotModel, choice: str, ik: bool,
    orient_weight_mm_per_rad: float, domain_margin_deg: float, ik_tol_mm: float, ik_tol_rad: float,
    q_seed: Array | None,
) -> Correction:
    """The paper's method (see the module docstring)."""
    if T_S.ndim == 2 and not orient_weight_mm_per_rad and q_seed is None:
        if choice == "cartesian" and not ik:
            return _cartesian_one(_prepare(table), T_S)
        if choice == "joint":
            margin = np.radians(domain_margin_deg)
            return _joint_one(_prepare(table), T_S, model, ik, margin, ik_tol_mm, ik_tol_rad)
    lead = T_S.shape[:-2]
    T = T_S.reshape(-1, 4, 4)
    M, n = len(T), model.n_joints
    prep = _prepare(table)
    K = len(prep.q_c)
    warnings: list[str] = []
    d2, cost = _cartesian_cost(prep, T, orient_weight_mm_per_rad)
    seed_k: np.ndarray | None = None
    if choice == "cartesian":
        k, found = _pick(cost, d2 <= prep.r2)
        seed_k = k
    else:
        # stage 1: joints of the global solution, seeded at q_seed or the nearest usable entry's joints
        q0, ok0, seed = _stage1(model, prep, prep.Y[K] @ T @ prep.X_inv[K], T, q_seed)
        dist, inside = _joint_domain(prep, q0, np.radians(domain_margin_deg))
        # unconverged joints say nothing about the joint domain: such poses fall back to the global one
        k, found = _pick(dist, inside & ok0[:, None])
        if not ok0.all():
            warnings.append(f"{int((~ok0).sum())} of {M} poses: IK with the global calibration failed;"
                            " no joint-space entry chosen, global calibration used")
    T_R = prep.Y[k] @ T @ prep.X_inv[k]
    if ik:
        if choice == "joint":
            # q0 lies in the chosen entry's joint domain, i.e. in its arm configuration, and is closer to
            # the answer than the entry's target joints; unconverged q0 is no seed: use stage 1's own
            seed = np.where(ok0[:, None], q0, seed)
        elif q_seed is not None:
            seed = q_seed
        else:
            k_near = np.argmin(np.where(prep.usable, cost, np.inf), axis=1) if prep.usable.any() else None
            assert seed_k is not None  # the cartesian choice
            seed = prep.q_c[np.where(seed_k < K, seed_k, k_near)] if k_near is not None else np.zeros((M, n))
        q, ik_ok = _ik(model, T_R, seed, tol_mm=ik_tol_mm, tol_rad=ik_tol_rad)
        if not ik_ok.all():
            warnings.append(f"{int((~ik_ok).sum())} of {M} poses: IK did not converge within joint limits")
        if choice == "cartesian" and K:
            kk = np.minimum(k, K - 1)
            out = found & np.any((q < prep.lo[kk] - np.radians(domain_margin_deg))
                                 | (q > prep.hi[kk] + np.radians(domain_margin_deg)), axis=1)
            if out.any():
                warnings.append(f"{int(out.sum())} of {M} poses: joints outside their entry's joint domain")
    else:
        q, ik_ok = np.full((M, n), np.nan), np.zeros(M, dtype=bool)
    if not found.all():
        warnings.append(
            f"{int((~found).sum())} of {M} poses outside every entry's domain: global calibration used"
        )
    entry = np.where(found, k, -1)
    return Correction(
        T_R=T_R.reshape(lead + (4, 4)), q_rad=q.reshape(lead + (n,)), entry=entry.reshape(lead),
        in_domain=found.reshape(lead), ik_ok=ik_ok.reshape(lead), warnings=warnings,
    )


_RIGID_TOL = 1e-5  # |R R^T - I| above this is no rotation (6-decimal rounding stays ~3e-6 below)


def _check_rigid(T: Array) -> None:
    """Reject non-finite or non-rigid commanded poses: they would map to a meaningless robot pose."""
    if T.ndim == 2:  # one pose: plain Python, a few microseconds (the runtime hot path)
        a0, a1, a2, _, b0, b1, b2, _, c0, c1, c2, _, *last = v = T.ravel().tolist()
        # a sum of finite numbers is finite (NaN and inf propagate)
        if math.isfinite(sum(v)) and last == [0.0, 0.0, 0.0, 1.0]:
            err = max(abs(a0 * a0 + a1 * a1 + a2 * a2 - 1.0), abs(b0 * b0 + b1 * b1 + b2 * b2 - 1.0),
                      abs(c0 * c0 + c1 * c1 + c2 * c2 - 1.0), abs(a0 * b0 + a1 * b1 + a2 * b2),
                      abs(a0 * c0 + a1 * c1 + a2 * c2), abs(b0 * c0 + b1 * c1 + b2 * c2))
            if err <= _RIGID_TOL:
                return
        _check_rigid(T[None])  # the batched check names what is wrong
        return
    flat = T.reshape(-1, 16)
    finite = np.isfinite(flat).all(axis=1)
    if not finite.all():
        raise InputError(f"commanded pose {int(np.argmin(finite))} contains non-finite values")
    R = T.reshape(-1, 4, 4)[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(1, 2))
    bad = (err > _RIGID_TOL) | np.any(flat[:, 12:] != [0.0, 0.0, 0.0, 1.0], axis=1)
    if bad.any():
        b = int(np.argmax(bad))
        raise InputError(f"commanded pose {b} is not a rigid transform (|R R^T - I| = {err[b]:.1e},"
                         " last row must be 0 0 0 1)")


def _cartesian_one(prep: _Prepared, T: Array) -> Correction:
    """The runtime hot path, one pose, Cartesian choice, no IK: a dozen numpy calls, Python scalars."""
    x = T[:3, 3] - prep.centre
    d2 = prep.p2 - 2.0 * prep.p_c.dot(x) + x.dot(x)  # the batched path's expansion: the same entry
    masked = np.where(d2 <= prep.r2, d2, np.inf)
    k = int(masked.argmin()) if len(masked) else 0
    found = bool(len(masked)) and masked[k] < np.inf
    if not found:
        k = len(prep.q_c)
    T_R = prep.Y[k].dot(T).dot(prep.X_inv[k])
    warnings = [] if found else ["1 of 1 poses outside every entry's domain: global calibration used"]
    return Correction(T_R, prep.nan_q.copy(), np.array(k if found else -1), np.array(found), np.array(False),
                      warnings)


def _joint_one(prep: _Prepared, T: Array, model: RobotModel, ik: bool, margin_rad: float, tol_mm: float,
               tol_rad: float) -> Correction:
    """correct(choice="joint") of one pose without orientation weight: the batched steps on 1-D arrays
    with Python scalars (the runtime hot path; the batched path gives the same result)."""
    K = len(prep.q_c)
    k0 = _seed_entry(prep, T[None])
    seed = prep.q_c[int(k0[0])] if k0 is not None else np.zeros(model.n_joints)
    T_R0 = prep.Y[K].dot(T).dot(prep.X_inv[K])
    q0, ok0 = model.ik(T_R0, seed, **_STAGE1_IK)
    if not ok0 or np.abs(q0 - seed).max() > _FAR_RAD:
        q0, ok0 = model.ik(T_R0, seed, path_steps=PATH_STEPS, **_STAGE1_IK)
    # unconverged joints say nothing about the joint domain: such a pose falls back to the global one
    inside = ((q0 >= prep.lo - margin_rad) & (q0 <= prep.hi + margin_rad)).all(axis=1)
    inside &= prep.usable & bool(ok0)
    masked = np.where(inside, np.abs(q0 - prep.q_c).sum(axis=1), np.inf)
    k = int(masked.argmin()) if K else 0
    found = bool(K) and masked[k] < np.inf
    if not found:
        k = K
    warnings = []
    if not ok0:
        warnings.append("1 of 1 poses: IK with the global calibration failed;"
                        " no joint-space entry chosen, global calibration used")
    T_R = prep.Y[k].dot(T).dot(prep.X_inv[k])
    if ik:
        q, ik_ok = model.ik(T_R, q0 if ok0 else seed, tol_mm=tol_mm, tol_rad=tol_rad)
        if not ik_ok:
            warnings.append("1 of 1 poses: IK did not converge within joint limits")
    else:
        q, ik_ok = prep.nan_q.copy(), np.array(False)
    if not found:
        warnings.append("1 of 1 poses outside every entry's domain: global calibration used")
    return Correction(T_R, q, np.array(k if found else -1), np.array(found), np.asarray(ik_ok, dtype=bool),
                      warnings)
