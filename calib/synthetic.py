"""Synthetic campaigns with known truth: the paper's experiment (Sect. 4.1) replayed in simulation.

A "true" robot differs from the nominal model by hidden kinematic errors (joint zero offsets, placement
errors) and a configuration-dependent non-kinematic error (gravity-like joint compliance): the one arm
physics of calib.true_arm, which the live simulated cell (drivers.sim.cell) uses too. The tracker
measures three SMRs on a plate; S_j comes from `triplet.register`, R_j from the nominal FK of the joints
the controller reports. Fiducials are generated in joint space around each target (the paper's lesson,
Sect. 6), so every fiducial shares its target's arm configuration.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from calib import se3, triplet
from calib.dataset import NO_TARGET, PoseSet
from calib.kinematics import RobotModel
from calib.plan import fiducial_offsets, joint_plan, sample_targets, unit
from calib.se3 import Array
from calib.true_arm import TrueArm


@dataclass(frozen=True)
class Truth:
    """What the simulation knows and the calibration must not: the real arm and frames."""

    arm: TrueArm  # nominal model + hidden kinematic errors + gravity compliance (calib.true_arm)
    X: Array  # (4, 4) flange -> end-effector
    Y: Array  # (4, 4) sensor -> robot base

    @property
    def robot(self) -> RobotModel:
        """The true kinematics (compliance not included)."""
        return self.arm.model

    def deflection(self, q: ArrayLike) -> Array:
        """Gravity-induced joint deflections (..., n) in radians at commanded joints q."""
        return self.arm.deflection(q)

    def flange(self, q: ArrayLike) -> Array:
        """True flange poses (..., 4, 4) in the robot base for commanded joints q (noise-free)."""
        return self.arm.flange(q)

    def sensor_pose(self, q: ArrayLike) -> Array:
        """True end-effector poses in the sensor frame, S = Y^-1 R_true X."""
        return se3.inv(self.Y) @ self.flange(q) @ self.X


@dataclass(frozen=True)
class Campaign:
    """A simulated measurement campaign: what the engine sees (poses) and the truth behind it."""

    poses: PoseSet
    model: RobotModel  # nominal model the engine uses
    truth: Truth
    plate: triplet.PlateGeometry
    holders_flange_mm: Array  # (3, 3) SMR centres in the flange frame


def default_sensor_frame() -> Array:
    """A tracker 2.5 m in front of the robot, 0.4 m up, its z up and x pointing back at the robot."""
    return se3.make(se3.exp_so3(np.array([0.0, 0.0, np.pi])), np.array([2500.0, 300.0, 400.0]))


def default_holders_mm() -> Array:
    """Three 12.7 mm SMR holders on a plate 40 mm off the flange, 70-90 mm apart (flange frame)."""
    return np.array([[45.0, 0.0, 40.0], [-25.0, 40.0, 40.0], [-20.0, -45.0, 40.0]])


def random_errors(n_joints: int, rng: np.random.Generator, scale: float = 1.0) -> tuple[Array, Array]:
    """Joint zero offsets (n,) ~0.02-0.2 deg and placement errors (n+1, 6) ~0.1-0.5 mm / 0.01-0.05 deg."""
    sign = rng.choice([-1.0, 1.0], size=n_joints)
    offsets = np.radians(sign * rng.uniform(0.02, 0.2, n_joints)) * scale
    t = rng.uniform(0.1, 0.5, (n_joints + 1, 1)) * unit(rng.normal(size=(n_joints + 1, 3)))
    r = np.radians(rng.uniform(0.01, 0.05, (n_joints + 1, 1))) * unit(rng.normal(size=(n_joints + 1, 3)))
    return offsets, np.concatenate([t, r], axis=1) * scale


def make_truth(
    model: RobotModel,
    rng: np.random.Generator,
    *,
    errors: bool = True,
    error_scale: float = 1.0,
    compliance_rad_per_nm: float = 5e-6,
    link_mass_kg: ArrayLike | None = None,
    Y: ArrayLike | None = None,
    holders_flange_mm: ArrayLike | None = None,
) -> tuple[Truth, triplet.PlateGeometry, Array]:
    """The hidden truth of a cell; X is derived from the plate geometry's end-effector frame."""
    n = model.n_joints
    offsets, placement = random_errors(n, rng, error_scale)
    if not errors:
        offsets, placement, compliance_rad_per_nm = np.zeros(n), np.zeros((n + 1, 6)), 0.0
    masses = np.full(n, 4.0) if link_mass_kg is None else np.asarray(link_mass_kg, dtype=float)
    arm = TrueArm.of(model, offsets, placement, masses, compliance_rad_per_nm)
    holders = default_holders_mm() if holders_flange_mm is None else np.asarray(holders_flange_mm, float)
    plate = triplet.PlateGeometry.from_nominal(holders)
    # the end-effector frame is whatever register() reports for the noise-free points at the flange
    X, _ = triplet.register(plate, holders)
    truth = Truth(arm=arm, X=X, Y=default_sensor_frame() if Y is None else np.asarray(Y, dtype=float))
    return truth, plate, holders


def measure(
    truth: Truth,
    plate: triplet.PlateGeometry,
    holders_flange_mm: Array,
    q: Array,
    rng: np.random.Generator,
    *,
    noise_mm: float = 0.025,
    repeatability_rad: float = 0.0,
) -> tuple[Array, Array]:
    """Tracker measurement at commanded joints q: SMR centres (J, 3, 3) and S (J, 4, 4) from register()."""
    q_actual = q + rng.normal(0.0, repeatability_rad, q.shape) if repeatability_rad else q
    T = se3.inv(truth.Y) @ truth.flange(q_actual)
    P = se3.apply(T[:, None], holders_flange_mm[None])
    if noise_mm:
        P = P + rng.normal(0.0, noise_mm, P.shape)
    S, _ = triplet.register(plate, P)
    return P, S


def make_campaign(
    model: RobotModel,
    n_targets: int = 50,
    n_fiducials: int = 16,
    *,
    deltas_deg: Sequence[float] | None = None,
    fixed_joints: Sequence[int] | None = None,
    seed: int = 0,
    errors: bool = True,
    error_scale: float = 1.0,
    compliance_rad_per_nm: float = 5e-6,
    noise_mm: float = 0.025,
    repeatability_rad: float = 2e-6,
    Y: ArrayLike | None = None,
    holders_flange_mm: ArrayLike | None = None,
) -> Campaign:
    """The paper's campaign: K targets, each followed by its F fiducials (target 0..K-1, fiducial 0..F).

    fixed_joints defaults to joint 3 for a 7-dof arm (the paper's KUKA LWR), none otherwise.
    errors=False, noise_mm=0 and repeatability_rad=0 give exact data (the truth is then recoverable).
    """
    rng = np.random.default_rng(seed)
    n = model.n_joints
    fixed = ((2,) if n == 7 else ()) if fixed_joints is None else tuple(fixed_joints)
    truth, plate, holders = make_truth(
        model, rng, errors=errors, error_scale=error_scale, compliance_rad_per_nm=compliance_rad_per_nm,
        Y=Y, holders_flange_mm=holders_flange_mm,
    )
    offs = fiducial_offsets(n, n_fiducials, deltas_deg, fixed)
    margin = float(np.abs(offs).max()) + np.radians(1.0)
    qk = sample_targets(model, truth.Y[:3, 3], holders, n_targets, rng, margin_rad=margin, fixed_joints=fixed)
    q, target, fiducial = joint_plan(qk, offs)
    P, S = measure(truth, plate, holders, q, rng, noise_mm=noise_mm,
                   repeatability_rad=repeatability_rad if errors else 0.0)
    poses = PoseSet(q, S, target, fiducial, P, source=f"synthetic:{model.name}:seed={seed}",
                    meta={"noise_mm": noise_mm, "errors": errors})
    return Campaign(poses, model, truth, plate, holders)


def make_dense(
    model: RobotModel,
    n_poses: int,
    *,
    seed: int = 0,
    errors: bool = True,
    error_scale: float = 1.0,
    compliance_rad_per_nm: float = 5e-6,
    noise_mm: float = 0.025,
    repeatability_rad: float = 2e-6,
    fixed_joints: Sequence[int] | None = None,
    Y: ArrayLike | None = None,
    holders_flange_mm: ArrayLike | None = None,
) -> Campaign:
    """A dense set of random tracker-visible poses without targets (for holdout evaluation)."""
    rng = np.random.default_rng(seed)
    n = model.n_joints
    fixed = ((2,) if n == 7 else ()) if fixed_joints is None else tuple(fixed_joints)
    truth, plate, holders = make_truth(
        model, rng, errors=errors, error_scale=error_scale, compliance_rad_per_nm=compliance_rad_per_nm,
        Y=Y, holders_flange_mm=holders_flange_mm,
    )
    q = sample_targets(model, truth.Y[:3, 3], holders, n_poses, rng, fixed_joints=fixed)
    P, S = measure(truth, plate, holders, q, rng, noise_mm=noise_mm,
                   repeatability_rad=repeatability_rad if errors else 0.0)
    none = np.full(n_poses, NO_TARGET)
    poses = PoseSet(q, S, none, np.zeros(n_poses, dtype=int), P,
                    source=f"synthetic-dense:{model.name}:seed={seed}", meta={"noise_mm": noise_mm})
    return Campaign(poses, model, truth, plate, holders)


def probe_joints(q_targets: ArrayLike, seed: int = 0, spread_deg: float = 1.0) -> tuple[Array, Array]:
    """Joints (K, n) to judge a correction at, from the target joints: inside the target domains (each
    target moved by up to spread_deg per joint) and half-way to the nearest other target (Eq.-10
    distance), where a nearest-local table has no entry."""
    qt = np.asarray(q_targets, dtype=float)
    rng = np.random.default_rng(seed)
    inside = qt + rng.uniform(-1, 1, qt.shape) * np.radians(spread_deg)
    d = np.abs(qt[:, None] - qt[None]).sum(-1) + np.diag(np.full(len(qt), np.inf))
    return inside, 0.5 * (qt + qt[np.argmin(d, axis=1)])

