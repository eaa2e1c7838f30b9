"""Global and local hand-eye calibrations (Sect. 4.2 of the paper) and the calibration table they make.

Global: one (X_0, Y_0) from every fiducial. Local: one (X_k, Y_k) per target from its own fiducials,
all targets solved in ONE batched Shah call (groups padded to equal size with zero weights). Dense
data without targets: each centre's N nearest poses by the Eq.-10 joint distance (sum |dq|).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from calib import handeye, metrics, rotations, se3
from calib.dataset import NO_TARGET, PoseSet, group_members
from calib.errors import DataError, InputError
from calib.field import knn_l1
from calib.kinematics import RobotModel
from calib.se3 import Array
from calib.table import CalibrationTable, end_effector_info, provenance_info, robot_info
from calib.triplet import PlateGeometry

Solver = Literal["shah", "shah+refine"]
SOLVERS = ("shah", "shah+refine")


def _check_solver(solver: str) -> None:
    if solver not in SOLVERS:
        raise InputError(f"unknown solver '{solver}' (choose from {', '.join(SOLVERS)})")


def global_calibration(
    R: ArrayLike,
    S: ArrayLike,
    fiducial_mask: ArrayLike | None = None,
    solver: Solver = "shah",
    *,
    smr_mm: ArrayLike | None = None,
    plate: PlateGeometry | None = None,
    loss: str = "linear",
    f_scale: float = 1.0,
) -> handeye.HandEye:
    """(X_0, Y_0) from the poses selected by fiducial_mask (all poses if None); raises if degenerate."""
    _check_solver(solver)
    R, S = np.asarray(R, dtype=float), np.asarray(S, dtype=float)
    m = np.ones(len(R), dtype=bool) if fiducial_mask is None else np.asarray(fiducial_mask, dtype=bool)
    if m.sum() < 3:
        raise DataError(f"a global calibration needs at least 3 poses, got {int(m.sum())}")
    he = handeye.shah(R[m], S[m], on_degenerate="raise")
    if solver == "shah+refine":
        smr = None if smr_mm is None or plate is None else np.asarray(smr_mm)[m]
        he = handeye.refine(R[m], S[m], he.X, he.Y, smr_mm=smr, plate=None if smr is None else plate,
                            loss=loss, f_scale=f_scale)
    return he


@dataclass
class LocalCalibrations:
    """K local calibrations: for target k, the poses members[k][weights[k] > 0] and the result he[k]."""

    target_ids: np.ndarray  # (K,)
    target_index: np.ndarray  # (K,) index of the target pose (fiducial 0) in the pose set, -1 if absent
    members: np.ndarray  # (K, F) pose indices, padded
    weights: Array  # (K, F) 1 for members, 0 for padding
    he: handeye.HandEye  # batched over K


def local_calibrations(
    R: ArrayLike,
    S: ArrayLike,
    poses: PoseSet,
    solver: Solver = "shah",
    *,
    min_poses: int = 3,
    loss: str = "linear",
    f_scale: float = 1.0,
    plate: PlateGeometry | None = None,
) -> LocalCalibrations:
    """(X_k, Y_k) for every target from its own fiducials (fiducial > 0); degenerate groups are flagged."""
    _check_solver(solver)
    R, S = np.asarray(R, dtype=float), np.asarray(S, dtype=float)
    ids, tgt, members, weights = group_members(poses)
    if np.any(weights.sum(axis=1) < min_poses):
        bad = ids[weights.sum(axis=1) < min_poses]
        raise DataError(f"targets {bad.tolist()} have fewer than {min_poses} fiducials")
    he = handeye.shah(R[members], S[members], weights=weights, on_degenerate="flag")
    if solver == "shah+refine":
        he = _refine_groups(R, S, poses, members, weights, he, loss, f_scale, plate)
    return LocalCalibrations(ids, tgt, members, weights, he)


def _refine_groups(R: Array, S: Array, poses: PoseSet | None, members: NDArray[np.intp], weights: Array,
                   he: handeye.HandEye, loss: str, f_scale: float,
                   plate: PlateGeometry | None) -> handeye.HandEye:
    """Per-group nonlinear refinement (a loop over K groups, each a small least-squares problem)."""
    X, Y = he.X.copy(), he.Y.copy()
    rot, pos = np.array(he.rot_rms_rad, dtype=float), np.array(he.pos_rms_mm, dtype=float)
    for k in range(len(members)):
        if he.degenerate[k]:
            continue  # keep the flagged linear solution; refining an unobservable problem means nothing
        m = members[k][weights[k] > 0]
        smr = None if poses is None or poses.smr_mm is None or plate is None else poses.smr_mm[m]
        r = handeye.refine(R[m], S[m], X[k], Y[k], smr_mm=smr, plate=None if smr is None else plate,
                           loss=loss, f_scale=f_scale)
        X[k], Y[k], rot[k], pos[k] = r.X, r.Y, r.rot_rms_rad, r.pos_rms_mm
    return handeye.HandEye(X, Y, rot, pos, he.n_poses, he.degenerate, he.reasons, "shah+refine",
                           he.directions)


def neighbours(
    q: ArrayLike,
    query: ArrayLike,
    N: int = 16,
    exclude_self: bool = True,
) -> NDArray[np.intp]:
    """(M, N) indices into q of the N nearest poses by the Eq.-10 distance sum_n |dq_n|, nearest first.

    query is either integer indices into q (M,) or joint vectors (M, n); exclude_self drops the query pose
    itself (only meaningful for indices). A k-d tree in the L1 metric gives the exact answer without an
    (M, J) distance matrix, so 10,000 x 10,000 stays in milliseconds and in bounded memory.
    """
    q = np.asarray(q, dtype=float)
    query = np.asarray(query)
    by_index = np.issubdtype(query.dtype, np.integer)
    qq = q[query] if by_index else np.asarray(query, dtype=float).reshape(-1, q.shape[1])
    drop = exclude_self and by_index
    k = N + int(drop)
    if k > len(q):
        raise DataError(f"asked for {N} neighbours among {len(q) - int(drop)} poses")
    if by_index and not drop and np.array_equal(query.reshape(-1), np.arange(len(q))):
        found = knn_l1(q, k)[1]  # every pose's: the search the region and the field's folds share
    else:
        _, found = cKDTree(q).query(qq, k=k, p=1, workers=-1)  # the same answer, on every core
    idx = np.asarray(found, dtype=np.intp).reshape(len(qq), k)
    if not drop:
        return idx
    is_self = idx == query.reshape(-1)[:, None]
    # rows where ties pushed self out of the list lose their farthest neighbour instead
    is_self[~is_self.any(axis=1), -1] = True
    keep = ~is_self
    keep[keep.sum(axis=1) > N, -1] = False  # duplicate self hits (identical joints) keep N entries
    return np.asarray(idx[keep], dtype=np.intp).reshape(len(qq), N)


def dense_local(
    R: ArrayLike,
    S: ArrayLike,
    q: ArrayLike,
    centres: ArrayLike,
    N: int = 16,
    *,
    exclude_self: bool = False,
    candidates: ArrayLike | None = None,
    solver: Solver = "shah",
) -> tuple[handeye.HandEye, np.ndarray]:
    """Local calibrations of each centre (indices or joint vectors) from its N nearest poses.

    candidates (indices) restricts the poses that may serve as neighbours (holdout: the non-test poses).
    solver "shah+refine" refines every observable group (a loop of small least-squares problems).
    Returns the batched HandEye (degenerate groups flagged) and the (M, N) neighbour indices.
    """
    _check_solver(solver)
    R, S, q = np.asarray(R, dtype=float), np.asarray(S, dtype=float), np.asarray(q, dtype=float)
    pool = np.arange(len(q)) if candidates is None else np.asarray(candidates, dtype=int)
    centres = np.asarray(centres)
    qc = q[centres] if np.issubdtype(centres.dtype, np.integer) else centres
    if candidates is None and np.issubdtype(centres.dtype, np.integer):
        # by index: every pose's search is knn_l1's, shared with the region of a dense build (the same answer)
        idx = neighbours(q, centres, N, exclude_self=exclude_self)
    else:
        idx = pool[neighbours(q[pool], qc, N, exclude_self=False)]
    he = handeye.shah_groups(R, S, idx, on_degenerate="flag")
    if solver == "shah+refine":
        he = _refine_groups(R, S, None, idx, np.ones(idx.shape), he, "linear", 1.0, None)
    return he, idx


@dataclass
class CampaignSolution:
    """One solve of a target campaign, shared by its table and its comparison (no calibration solved twice).

    fiducials masks the poses of the global calibration; q_R, q_S are the quaternions (J, 4) of every
    flange and sensor pose, the inputs of every beta of Eq. 5; sigma_rad is sigma_k of Fig. 13."""

    poses: PoseSet
    R: Array  # (J, 4, 4) flange poses by FK
    fiducials: np.ndarray
    g: handeye.HandEye
    local: LocalCalibrations
    q_R: Array
    q_S: Array
    sigma_rad: Array  # (K,)
    solver_opts: dict[str, Any]  # the table's "solver" block (name, loss, neighbours, ...)


def solve_campaign(
    poses: PoseSet,
    model: RobotModel,
    plate: PlateGeometry | None = None,
    *,
    solver: Solver = "shah",
    loss: str = "linear",
    f_scale: float = 1.0,
) -> CampaignSolution:
    """The global calibration (all fiducials) and one local calibration per target, solved once."""
    R = model.fk(poses.q_rad)
    fid = (poses.fiducial > 0) & (poses.target != NO_TARGET)
    smr = poses.smr_mm if solver == "shah+refine" and plate is not None else None
    g = global_calibration(R, poses.S, fid, solver, smr_mm=smr, plate=plate, loss=loss, f_scale=f_scale)
    loc = local_calibrations(R, poses.S, poses, solver, loss=loss, f_scale=f_scale, plate=plate)
    q_R, q_S = rotations.quaternions(R), rotations.quaternions(poses.S)
    sigma = metrics.group_sigma(q_R, q_S, loc.target_index, loc.members, loc.weights)
    opts = {"name": solver, "loss": loss, "f_scale_mm": f_scale}  # robust-loss scale, residual units (mm)
    return CampaignSolution(poses, R, fid, g, loc, q_R, q_S, sigma, opts)


def table_of(
    sol: CampaignSolution,
    model: RobotModel,
    plate: PlateGeometry | None = None,
    *,
    provenance: dict[str, Any] | str | None = None,
    sigma_threshold_deg: float = 0.04,
    end_effector: str = "",
) -> CalibrationTable:
    """The calibration table of a solved campaign (see build_table)."""
    loc = sol.local
    opts = {**sol.solver_opts, "sigma_threshold_deg": sigma_threshold_deg}
    return _assemble(sol.poses, model, plate, sol.g, loc.target_ids, loc.target_index, loc.members,
                     loc.weights, loc.he, sol.sigma_rad, opts, provenance, sigma_threshold_deg, end_effector)


def build_table(
    poses: PoseSet,
    model: RobotModel,
    plate: PlateGeometry | None = None,
    *,
    solver: Solver = "shah",
    loss: str = "linear",
    f_scale: float = 1.0,
    provenance: dict[str, Any] | str | None = None,
    sigma_threshold_deg: float = 0.04,
    end_effector: str = "",
) -> CalibrationTable:
    """The calibration table of a target campaign: global calibration plus one entry per target.

    Entry k: centre = the target's joints and measured pose, (X_k, Y_k) from its own fiducials, domain =
    per-joint min/max of its fiducials including fiducial 0 (the target), sigma_k of Fig. 13; flags
    "degenerate" (never used by the correction), "no_target_pose", "sigma_above_<t>_deg"."""
    sol = solve_campaign(poses, model, plate, solver=solver, loss=loss, f_scale=f_scale)
    return table_of(sol, model, plate, provenance=provenance, sigma_threshold_deg=sigma_threshold_deg,
                    end_effector=end_effector)


def check_dense_solver(solver: str) -> None:
    """A dense table's local calibrations are batched Shah solves: any other solver is refused."""
    if solver != "shah":
        raise InputError(f"dense tables support solver 'shah' only, got '{solver}'")


def build_dense_table(
    poses: PoseSet,
    model: RobotModel,
    plate: PlateGeometry | None = None,
    *,
    N: int = 16,
    centres: ArrayLike | None = None,
    solver: Solver = "shah",
    provenance: dict[str, Any] | str | None = None,
    sigma_threshold_deg: float = 0.04,
    end_effector: str = "",
) -> CalibrationTable:
    """A table from dense data (no targets): one entry per centre pose (all poses by default) from its N
    nearest poses by the Eq.-10 joint distance (the centre included); entry ids are pose indices."""
    check_dense_solver(solver)
    R = model.fk(poses.q_rad)
    return dense_table_of(poses, model, R, global_calibration(R, poses.S), plate, N=N, centres=centres,
                          solver=solver, provenance=provenance, sigma_threshold_deg=sigma_threshold_deg,
                          end_effector=end_effector)


def dense_table_of(
    poses: PoseSet,
    model: RobotModel,
    R: Array,
    g: handeye.HandEye,
    plate: PlateGeometry | None = None,
    *,
    N: int = 16,
    centres: ArrayLike | None = None,
    solver: Solver = "shah",
    provenance: dict[str, Any] | str | None = None,
    sigma_threshold_deg: float = 0.04,
    end_effector: str = "",
) -> CalibrationTable:
    """build_dense_table's table from the flange poses R (model.fk of the joints) and the global
    calibration g already solved (a build fitting the correctors' state meanwhile: calib.correctors)."""
    c = np.arange(len(poses)) if centres is None else np.asarray(centres, dtype=int)
    he, nb = dense_local(R, poses.S, poses.q_rad, c, N)
    w = np.ones(nb.shape)
    sigma = metrics.group_sigma(rotations.quaternions(R), rotations.quaternions(poses.S), c, nb, w)
    opts = {"name": solver, "neighbours": N, "sigma_threshold_deg": sigma_threshold_deg}
    return _assemble(poses, model, plate, g, c, c, nb, w, he, sigma, opts, provenance, sigma_threshold_deg,
                     end_effector)


# A local calibration corrects errors of tenths of a mm and hundredths of a degree: X or Y turned by
# degrees from the global one, or fit residuals an order of magnitude above the campaign's, is no local
# correction but a bad group (a wrong pose, a swapped SMR): never used. Translations are looser: along a
# weakly observed axis (16 neighbours turning little) X and Y shift together by tens of mm and still
# predict well near the centre (series B: kappa <= 0.8 deg, shifts <= 47 mm among observable fits).
DEVIATION_MAX_DEG = 5.0
DEVIATION_MAX_MM = 100.0
OUTLIER_FACTOR = 10.0


def implausible_entries(g: handeye.HandEye, he: handeye.HandEye) -> tuple[np.ndarray, np.ndarray]:
    """(deviates_from_global, residual_outlier) masks of local solutions he (K) against the global g:
    kappa_X or kappa_Y (Eq. 9) above DEVIATION_MAX_DEG or Δx, Δy (Eq. 10) above DEVIATION_MAX_MM; rms
    residuals above OUTLIER_FACTOR times the median entry's (floors 0.01 mm, 1e-5 rad)."""
    ok = ~np.asarray(he.degenerate, dtype=bool)
    d = metrics.deviations(he.X, he.Y, g.X, g.Y)
    dev = ((np.maximum(d["kappa_X_rad"], d["kappa_Y_rad"]) > np.radians(DEVIATION_MAX_DEG))
           | (np.maximum(d["dx_mm"], d["dy_mm"]) > DEVIATION_MAX_MM)) & ok
    pos, rot = np.asarray(he.pos_rms_mm, dtype=float), np.asarray(he.rot_rms_rad, dtype=float)
    if not ok.any():
        return dev, np.zeros_like(ok)
    ref_p = max(float(np.median(pos[ok])), 0.01)  # floors: exact (noise-free) data has rms ~0
    ref_r = max(float(np.median(rot[ok])), 1e-5)
    out = ((pos > OUTLIER_FACTOR * ref_p) | (rot > OUTLIER_FACTOR * ref_r)) & ok
    return dev, out


def _assemble(poses: PoseSet, model: RobotModel, plate: PlateGeometry | None, g: handeye.HandEye,
              ids: NDArray[np.int64], centre_index: NDArray[np.intp], members: NDArray[np.intp],
              weights: Array, he: handeye.HandEye, sigma: Array, solver_opts: dict[str, Any],
              provenance: dict[str, Any] | str | None, sigma_threshold_deg: float,
              end_effector: str) -> CalibrationTable:
    """Table entries from groups: centre pose (or -1), member poses (K, F) with weights, their solution
    and sigma_k (metrics.group_sigma)."""
    K = len(ids)
    has_t = centre_index >= 0
    ti = np.where(has_t, centre_index, members[:, 0])
    qm = poses.q_rad[members]  # (K, F, n)
    w = weights > 0
    everyone = bool(w.all())  # dense groups: no padding to mask out
    q_centre = poses.q_rad[ti]
    if not has_t.all():
        mean = (qm * w[..., None]).sum(1) / w.sum(1)[:, None]
        q_centre = np.where(has_t[:, None], q_centre, mean)
    S_t = poses.S[ti]
    if not has_t.all():  # a target without its own measurement: its sensor pose by the local calibration
        m = ~has_t
        S_t[m] = se3.inv(he.Y[m]) @ model.fk(q_centre[m]) @ he.X[m]
    lo = np.minimum((qm if everyone else np.where(w[..., None], qm, np.inf)).min(1), q_centre)
    hi = np.maximum((qm if everyone else np.where(w[..., None], qm, -np.inf)).max(1), q_centre)
    # the members' positions only, as components (3, K, F); |.| summed in numpy's norm's order
    t_m = np.ascontiguousarray(poses.S[:, :3, 3].T)[:, members] - S_t[:, :3, 3].T[:, :, None]
    d = np.sqrt((t_m[0] * t_m[0] + t_m[1] * t_m[1]) + t_m[2] * t_m[2])
    radius = (d if everyone else np.where(w, d, 0.0)).max(1)
    dev, outlier = implausible_entries(g, he)
    flags = _flag_lists(K, [
        ("degenerate", np.asarray(he.degenerate, dtype=bool)),
        ("no_target_pose", ~has_t),
        (f"sigma_above_{sigma_threshold_deg:g}_deg", sigma > np.radians(sigma_threshold_deg)),
        ("deviates_from_global", dev),
        ("residual_outlier", outlier),
    ])
    deg3 = np.asarray(he.degenerate, dtype=bool)[:, None, None]
    return CalibrationTable(
        robot=robot_info(model),
        plate=None if plate is None else plate.to_dict(),
        end_effector=end_effector_info(plate, end_effector),
        solver=solver_opts,
        provenance=provenance_info(provenance or poses.source),
        X0=g.X, Y0=g.Y,
        global_quality={"rot_rms_deg": float(np.degrees(g.rot_rms_rad)), "pos_rms_mm": float(g.pos_rms_mm),
                        "n_poses": int(g.n_poses), "flags": []},
        target_id=np.asarray(ids, dtype=int),
        q_centre_rad=q_centre,
        S_target=S_t,
        # a degenerate entry stores the global calibration it falls back to: its own solve is unobservable
        # (translations of kilometres along the lost axis are common) and never used
        X=np.where(deg3, g.X, he.X), Y=np.where(deg3, g.Y, he.Y),
        domain_lo_rad=lo, domain_hi_rad=hi,
        radius_mm=radius,
        sigma_rad=sigma,
        rot_rms_rad=np.asarray(he.rot_rms_rad, dtype=float),
        pos_rms_mm=np.asarray(he.pos_rms_mm, dtype=float),
        n_poses=np.asarray(he.n_poses, dtype=int),
        flags=flags,
    )


def _flag_lists(K: int, tags: list[tuple[str, np.ndarray]]) -> list[list[str]]:
    """Each entry's flags, in the order of tags (name, (K,) mask): one list per entry built from the few
    distinct combinations, not appended flag by flag."""
    code = np.zeros(K, dtype=np.int64)
    for i, (_, m) in enumerate(tags):
        code |= np.asarray(m, dtype=np.int64) << i
    names = {int(c): [t for i, (t, _) in enumerate(tags) if c >> i & 1] for c in np.unique(code)}
    return [list(names[c]) for c in code.tolist()]
