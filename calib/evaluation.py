"""The paper's evaluation (Sect. 5): global vs local calibrations at the targets of a campaign, the
hold-out on dense data, and a stored table on measured data. Built on calib.calibrate (solving) and
calib.metrics (the measures); nothing here solves twice what a table already holds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib import calibrate, correctors, metrics
from calib.dataset import PoseSet
from calib.errors import DataError, InputError
from calib.kinematics import RobotModel
from calib.se3 import Array
from calib.summaries import ComparisonSummary, HoldoutSummary, RigidBodySummary, TableOnData
from calib.table import CalibrationTable
from calib.triplet import PlateGeometry


@dataclass
class Comparison:
    """Global vs local at each target (radians/mm); to_dict() is the report-ready summary."""

    target_ids: np.ndarray
    eta_global_rad: Array
    p_global_mm: Array
    eta_local_rad: Array
    p_local_mm: Array
    kappa_X_rad: Array
    kappa_Y_rad: Array
    dx_mm: Array
    dy_mm: Array
    delta_theta_rad: Array
    sigma_rad: Array
    sigma_threshold_rad: float
    beta_all_std_rad: float
    beta_target_std_rad: float
    n_pairs_all: int
    degenerate: np.ndarray
    rigid: RigidBodySummary | None = None

    @property
    def flagged(self) -> np.ndarray:
        return np.asarray((self.sigma_rad > self.sigma_threshold_rad) | self.degenerate)

    @property
    def local_worse(self) -> np.ndarray:
        """Targets whose (observable) local calibration does worse than the global one in eta or p."""
        worse = (self.eta_local_rad > self.eta_global_rad) | (self.p_local_mm > self.p_global_mm)
        return np.asarray(worse & ~self.degenerate)

    def to_dict(self) -> ComparisonSummary:
        """Summary in degrees and mm. The local figures are over ALL targets, a degenerate (unobservable)
        local solve counted with the global calibration it falls back to (n_fallback, as the correction
        does); the figures over the observable targets only are labelled '_observable' (and the global
        one on the same targets '_same'). Per-target rows keep the degenerate solve's own errors."""
        deg = np.degrees
        ok = ~self.degenerate

        def med(a: Array) -> float | None:
            return float(np.nanmedian(a)) if np.size(a) else None
        eta_fb = np.where(ok, self.eta_local_rad, self.eta_global_rad)
        p_fb = np.where(ok, self.p_local_mm, self.p_global_mm)
        return {
            "n_targets": len(self.target_ids),
            "eta_global_median_deg": med(deg(self.eta_global_rad)),
            "p_global_median_mm": med(self.p_global_mm),
            "eta_local_median_deg": med(deg(eta_fb)),
            "p_local_median_mm": med(p_fb),
            "n_fallback": int(self.degenerate.sum()),
            "eta_local_median_observable_deg": med(deg(self.eta_local_rad[ok])),
            "p_local_median_observable_mm": med(self.p_local_mm[ok]),
            # the global calibration on the same (observable) targets as the '_observable' medians
            "eta_global_median_same_deg": med(deg(self.eta_global_rad[ok])),
            "p_global_median_same_mm": med(self.p_global_mm[ok]),
            "n_local_worse": int(self.local_worse.sum()),
            "local_worse_targets": self.target_ids[self.local_worse].tolist(),
            "n_degenerate": int(self.degenerate.sum()),
            "degenerate_targets": self.target_ids[self.degenerate].tolist(),
            "flagged_targets": self.target_ids[self.flagged].tolist(),
            "sigma_threshold_deg": float(deg(self.sigma_threshold_rad)),
            "beta_all_pairs_std_deg": float(deg(self.beta_all_std_rad)),
            "beta_target_pairs_std_deg": float(deg(self.beta_target_std_rad)),
            "n_pairs_all": self.n_pairs_all,
            "kappa_X_median_deg": med(deg(self.kappa_X_rad[ok])),
            "kappa_Y_median_deg": med(deg(self.kappa_Y_rad[ok])),
            "dx_median_mm": med(self.dx_mm[ok]),
            "dy_median_mm": med(self.dy_mm[ok]),
            "delta_theta_median_deg": med(deg(self.delta_theta_rad)),
            "rigid_body": self.rigid,
            "targets": [
                {"target": int(t), "eta_global_deg": float(deg(eg)), "p_global_mm": float(pg),
                 "eta_local_deg": float(deg(el)), "p_local_mm": float(pl),
                 "sigma_deg": None if np.isnan(s) else float(deg(s)),
                 "delta_theta_deg": float(deg(dt)), "flagged": bool(f), "degenerate": bool(dg)}
                for t, eg, pg, el, pl, s, dt, f, dg in zip(
                    self.target_ids, self.eta_global_rad, self.p_global_mm, self.eta_local_rad,
                    self.p_local_mm, self.sigma_rad, self.delta_theta_rad, self.flagged, self.degenerate,
                    strict=True)
            ],
        }


def compare(
    poses: PoseSet,
    model: RobotModel,
    solver: calibrate.Solver = "shah",
    *,
    sigma_threshold_deg: float = metrics.SIGMA_THRESHOLD_DEG,
    plate: PlateGeometry | None = None,
) -> Comparison:
    """The paper's experiment on a target campaign: global from all fiducials vs each target's local."""
    sol = calibrate.solve_campaign(poses, model, plate, solver=solver)
    return comparison_of(sol, sigma_threshold_deg=sigma_threshold_deg)


def build_and_compare(
    poses: PoseSet,
    model: RobotModel,
    plate: PlateGeometry | None = None,
    *,
    solver: calibrate.Solver = "shah",
    loss: str = "linear",
    f_scale: float = 1.0,
    provenance: dict[str, object] | str | None = None,
    sigma_threshold_deg: float = metrics.SIGMA_THRESHOLD_DEG,
    end_effector: str = "",
) -> tuple[CalibrationTable, Comparison]:
    """calibrate.build_table and compare from one solve: (CalibrationTable, Comparison)."""
    sol = calibrate.solve_campaign(poses, model, plate, solver=solver, loss=loss, f_scale=f_scale)
    tab = calibrate.table_of(sol, model, plate, provenance=provenance,
                             sigma_threshold_deg=sigma_threshold_deg, end_effector=end_effector)
    return tab, comparison_of(sol, sigma_threshold_deg=sigma_threshold_deg)


def comparison_of(sol: calibrate.CampaignSolution, *, sigma_threshold_deg: float = metrics.SIGMA_THRESHOLD_DEG
                  ) -> Comparison:
    """The comparison of Sect. 5 from an already solved campaign."""
    poses, R, g, loc = sol.poses, sol.R, sol.g, sol.local
    if np.any(loc.target_index < 0):
        raise DataError(f"targets {loc.target_ids[loc.target_index < 0].tolist()} have no target pose")
    ti = loc.target_index
    eg, pg = metrics.target_errors(R[ti], poses.S[ti], g.X, g.Y)
    el, pl = metrics.target_errors(R[ti], poses.S[ti], loc.he.X, loc.he.Y)
    dev = metrics.deviations(loc.he.X, loc.he.Y, g.X, g.Y)
    b2 = metrics.beta_groups(sol.q_R, sol.q_S, ti, loc.members, loc.weights)
    b1 = metrics.beta_all_pairs_q(sol.q_R[sol.fiducials], sol.q_S[sol.fiducials])
    dth = metrics.delta_theta(poses.q_rad[ti], poses.q_rad[loc.members], loc.weights)
    return Comparison(
        target_ids=loc.target_ids.copy(), eta_global_rad=eg, p_global_mm=pg, eta_local_rad=el, p_local_mm=pl,
        kappa_X_rad=dev["kappa_X_rad"], kappa_Y_rad=dev["kappa_Y_rad"],
        dx_mm=dev["dx_mm"], dy_mm=dev["dy_mm"],
        delta_theta_rad=dth, sigma_rad=sol.sigma_rad.copy(),  # the table holds the same sigma
        sigma_threshold_rad=float(np.radians(sigma_threshold_deg)),
        beta_all_std_rad=float(np.std(b1, ddof=1)) if len(b1) > 1 else float("nan"),
        beta_target_std_rad=float(np.nanstd(b2[loc.weights > 0], ddof=1)),
        n_pairs_all=len(b1),
        degenerate=np.asarray(loc.he.degenerate, dtype=bool),
        rigid=None if poses.smr_mm is None else metrics.rigid_summary(poses.smr_mm),
    )


# ---- holdout on dense data --------------------------------------------------------------------
@dataclass
class Holdout:
    """Errors at H held-out poses: global (from all other poses) vs local (N nearest other poses)."""

    test_index: np.ndarray
    eta_global_rad: Array
    p_global_mm: Array
    eta_local_rad: Array
    p_local_mm: Array
    delta_theta_rad: Array
    degenerate: np.ndarray

    def to_dict(self) -> HoldoutSummary:
        """Figures over ALL test poses: a degenerate local fit counts with the global calibration it falls
        back to (n_fallback); '_observable' figures are over the other poses only, '_same' the global on
        those."""
        ok = ~self.degenerate
        eta_fb = np.where(ok, self.eta_local_rad, self.eta_global_rad)
        p_fb = np.where(ok, self.p_local_mm, self.p_global_mm)
        worse = (eta_fb > self.eta_global_rad) | (p_fb > self.p_global_mm)
        return {
            "n_test": len(self.test_index),
            "eta_global_median_deg": float(np.degrees(np.median(self.eta_global_rad))),
            "p_global_median_mm": float(np.median(self.p_global_mm)),
            "eta_local_median_deg": float(np.degrees(np.median(eta_fb))),
            "p_local_median_mm": float(np.median(p_fb)),
            "n_fallback": int(self.degenerate.sum()),
            "eta_local_median_observable_deg": _median_or_none(np.degrees(self.eta_local_rad[ok])),
            "p_local_median_observable_mm": _median_or_none(self.p_local_mm[ok]),
            # the global calibration on the same (observable) poses as the '_observable' medians
            "eta_global_median_same_deg": _median_or_none(np.degrees(self.eta_global_rad[ok])),
            "p_global_median_same_mm": _median_or_none(self.p_global_mm[ok]),
            "n_local_worse": int(worse.sum()),
            "n_degenerate": int(self.degenerate.sum()),
            "delta_theta_median_deg": float(np.degrees(np.median(self.delta_theta_rad))),
        }


def _median_or_none(a: Array) -> float | None:
    return float(np.median(a)) if np.size(a) else None


def holdout_split(n_poses: int, H: int, seed: int, N: int) -> np.ndarray:
    """The sorted test indices of a hold-out (the one split every hold-out figure uses).

    At most n_poses - N - 1 test poses: each test pose's local fit takes its N nearest training poses,
    and the correctors' cross-validation leaves one training pose out, so it needs N others."""
    most = n_poses - max(N, 3) - 1
    if not 0 < H <= most:
        raise InputError(f"holdout of {H} poses: give 1 to {most} ({n_poses} poses, {max(N, 3)} neighbours "
                         "per local fit, one more left out by the cross-validation)")
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_poses, size=H, replace=False))


def holdout_evaluation(poses: PoseSet, model: RobotModel, H: int, seed: int = 0, N: int = 16,
                       solver: calibrate.Solver = "shah") -> Holdout:
    """H random test poses; global from all others; each test pose's local from its N nearest others
    (solver "shah+refine" refines the global and every local solve)."""
    test = holdout_split(len(poses), H, seed, N)
    train = np.setdiff1d(np.arange(len(poses)), test)
    R = model.fk(poses.q_rad)
    g = calibrate.global_calibration(R, poses.S, np.isin(np.arange(len(poses)), train), solver)
    he, nb = calibrate.dense_local(R, poses.S, poses.q_rad, test, N, candidates=train, solver=solver)
    eg, pg = metrics.target_errors(R[test], poses.S[test], g.X, g.Y)
    el, pl = metrics.target_errors(R[test], poses.S[test], he.X, he.Y)
    dth = metrics.delta_theta(poses.q_rad[test], poses.q_rad[nb])
    return Holdout(test, eg, pg, el, pl, dth, np.asarray(he.degenerate, dtype=bool))


def table_on_data(table: CalibrationTable, poses: PoseSet, model: RobotModel) -> TableOnData:
    """A stored table's errors on measured data: each pose through the global (X0, Y0) and through the
    usable (not degenerate) entry nearest in joint space (the runtime's 'joint' choice, with the measured
    joints): eta and p of Eq. 4. Raises ValueError when no entry is usable."""
    table.check_model(model)
    R = model.fk(poses.q_rad)
    usable = np.flatnonzero(table.usable)  # degenerate entries are never used, as in the correction
    if usable.size == 0:
        raise DataError("every entry of the table is degenerate: only its global calibration is usable")
    near = calibrate.neighbours(np.asarray(table.q_centre_rad)[usable], poses.q_rad, 1, exclude_self=False)
    k = usable[near[:, 0]]
    eg, pg = metrics.target_errors(R, poses.S, table.X0, table.Y0)
    el, pl = metrics.target_errors(R, poses.S, np.asarray(table.X)[k], np.asarray(table.Y)[k])
    return {
        "source": poses.source, "n_poses": len(poses),
        "eta_global_median_deg": float(np.degrees(np.median(eg))), "p_global_median_mm": float(np.median(pg)),
        "eta_local_median_deg": float(np.degrees(np.median(el))), "p_local_median_mm": float(np.median(pl)),
        "n_local_worse": int(((el > eg) | (pl > pg)).sum()),
    }


# ---- every corrector ------------------------------------------------------------------------------
def holdout_correctors(poses: PoseSet, model: RobotModel, H: int, seed: int = 0, N: int = 16,
                       solver: calibrate.Solver = "shah", names: tuple[str, ...] | None = None
                       ) -> correctors.CorrectorHoldout:
    """Every corrector on the hold-out split of holdout_evaluation, over all H test poses (names: those
    reported, None: every registered one and auto)."""
    test = holdout_split(len(poses), H, seed, N)
    return correctors.holdout(poses.q_rad, model.fk(poses.q_rad), poses.S, test, N=N, solver=solver,
                              names=names, seed=seed, model=model)


def campaign_correctors(poses: PoseSet, model: RobotModel, solver: calibrate.Solver = "shah", *,
                        plate: PlateGeometry | None = None, names: tuple[str, ...] | None = None,
                        sol: calibrate.CampaignSolution | None = None) -> correctors.CorrectorHoldout:
    """Every corrector at the targets of a campaign, fitted on the fiducials (calib.correctors.campaign)."""
    sol = sol or calibrate.solve_campaign(poses, model, plate, solver=solver)
    return correctors.campaign(sol, names=names, model=model)
