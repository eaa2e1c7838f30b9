"""The physics of a simulated arm, one model for synthetic campaigns (calib.synthetic) and the live
simulated cell (drivers.sim.cell): what the real robot does that its nominal model does not.

A commanded (encoder) joint vector q becomes a true flange pose through
  1. hidden kinematic errors: joint zero offsets and placement (link length, twist) errors, folded
     into a plain RobotModel (`RobotModel.perturbed`);
  2. gravity compliance, a non-kinematic error that varies with the configuration: each joint deflects
     by compliance x the gravity torque of lumped link masses (the mass of link i at the next joint's
     origin, the last one, payload included, at the flange).
mm, radians, kg and rad/(N m) inside; the cell's TOML file converts at its edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from calib.errors import InputError
from calib.kinematics import RobotModel
from calib.se3 import Array

GRAVITY_M_S2 = np.array([0.0, 0.0, -9.81])  # in the robot base frame (base mounted upright)


def gravity_torque_nm(model: RobotModel, q: ArrayLike, masses_kg: ArrayLike) -> Array:
    """Gravity torque (..., n) in N m about each joint axis of `model` at joints q (batched)."""
    frames, flange = model.joint_frames(q)
    p = frames[..., :3, 3] / 1000.0  # (..., n, 3) joint origins, m
    z = np.einsum("...nij,nj->...ni", frames[..., :3, :3], model.axes)
    c = np.concatenate([p[..., 1:, :], flange[..., None, :3, 3] / 1000.0], axis=-2)  # mass positions
    f = np.asarray(masses_kg, dtype=float)[:, None] * GRAVITY_M_S2  # (n, 3) N
    tau = np.empty(p.shape[:-1])
    for i in range(model.n_joints):  # a loop over joints, never over poses
        lever = c[..., i:, :] - p[..., i : i + 1, :]
        tau[..., i] = np.einsum("...j,...j->...", z[..., i, :], np.cross(lever, f[i:]).sum(axis=-2))
    return tau


@dataclass(frozen=True)
class TrueArm:
    """The real arm behind a nominal model: kinematic errors and gravity compliance."""

    nominal: RobotModel
    model: RobotModel  # the true kinematics (nominal + hidden errors), fk takes encoder joints
    joint_offsets_rad: Array  # (n,) hidden zero offsets (already inside `model`)
    placement_errors: Array  # (n+1, 6) hidden placement errors [mm, rotvec rad] (already inside `model`)
    masses_kg: Array  # (n,) lumped link masses, the last one with the payload
    compliance_rad_per_nm: Array  # (n,)

    @classmethod
    def of(cls, nominal: RobotModel, joint_offsets_rad: ArrayLike, placement_errors: ArrayLike,
           masses_kg: ArrayLike, compliance_rad_per_nm: ArrayLike) -> TrueArm:
        """The true arm for given hidden errors (compliance a scalar or one value per joint)."""
        n = nominal.n_joints
        off = np.asarray(joint_offsets_rad, dtype=float).reshape(n)
        perr = np.asarray(placement_errors, dtype=float).reshape(n + 1, 6)
        masses = np.asarray(masses_kg, dtype=float)
        if masses.shape != (n,):
            raise InputError(f"masses_kg has {masses.size} values, the {nominal.name} has {n} links")
        return cls(nominal, nominal.perturbed(off, perr), off, perr, masses,
                   np.broadcast_to(np.asarray(compliance_rad_per_nm, dtype=float), (n,)).copy())

    @classmethod
    def draw(cls, nominal: RobotModel, rng: np.random.Generator, *, joint_offset_std_rad: float,
             link_length_std_mm: float, twist_std_rad: float, masses_kg: ArrayLike,
             compliance_rad_per_nm: ArrayLike) -> TrueArm:
        """Hidden errors drawn as zero-mean normals of the given standard deviations."""
        n = nominal.n_joints
        off = rng.normal(0.0, joint_offset_std_rad, n)
        perr = np.zeros((n + 1, 6))
        perr[:, :3] = rng.normal(0.0, link_length_std_mm, (n + 1, 3))
        perr[:, 3:] = rng.normal(0.0, twist_std_rad, (n + 1, 3))
        return cls.of(nominal, off, perr, masses_kg, compliance_rad_per_nm)

    @property
    def n_joints(self) -> int:
        return self.nominal.n_joints

    def deflection(self, q: ArrayLike) -> Array:
        """Gravity deflection (..., n) in radians of each joint at encoder joints q."""
        return self.compliance_rad_per_nm * gravity_torque_nm(self.model, q, self.masses_kg)

    def joints(self, q: ArrayLike) -> Array:
        """The joints the true kinematics turn through at encoder joints q (deflection added)."""
        q = np.asarray(q, dtype=float)
        return q + self.deflection(q)

    def flange(self, q: ArrayLike) -> Array:
        """True flange poses (..., 4, 4) in the robot base at encoder joints q."""
        return self.model.fk(self.joints(q))

    def joint_frames(self, q: ArrayLike) -> tuple[Array, Array]:
        """True joint frames (..., n, 4, 4) and flange (..., 4, 4) at encoder joints q (line of sight)."""
        return self.model.joint_frames(self.joints(q))
