"""What a laser tracker can see of the SMRs on a plate, and where the arm's links are: pure, batched geometry.

The links are capsules around the segments from each joint origin to the next (a radius in mm); the
beam of each SMR runs from the SMR to the tracker. A beam state is the code the simulated cell
(drivers.sim.cell) reports: 0 ok, 1 the SMR faces away (its aperture axis more than the acceptance half
angle off the line to the tracker) or a link capsule crosses the beam, 2 out of range (checked first).
The first `los_clearance_mm` of the beam, next to the plate, is not checked: the plate and the wrist
are there by construction. Distances between segments are exact (closest points of two segments), so
a beam grazing a capsule is blocked when it comes closer than the radius anywhere, not only at samples.

Everything works on (..., ) batches of poses: callers pass joint origins from any arm model (the
nominal one for planning, the true one in the simulator), so the same semantics serve both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import se3
from calib.errors import InputError
from calib.kinematics import RobotModel
from calib.se3 import Array

SMR_DIAMETER_MM = 12.7  # a 0.5" SMR


@dataclass(frozen=True)
class TrackerView:
    """The tracker's position in the robot base and its acceptance limits (mm, degrees as named)."""

    tracker_mm: Array  # (3,) tracker origin in the robot base frame
    acceptance_half_angle_deg: float = 30.0
    min_range_mm: float = 500.0
    max_range_mm: float = 20000.0
    link_radius_mm: float = 60.0
    los_clearance_mm: float = 150.0

    def __post_init__(self) -> None:
        t = np.asarray(self.tracker_mm, dtype=float).reshape(3)
        object.__setattr__(self, "tracker_mm", t)
        if not np.all(np.isfinite(t)):
            raise InputError("tracker position must be three finite numbers (mm)")
        if not 0 < self.acceptance_half_angle_deg <= 90:
            raise InputError(
                f"acceptance half angle must be in (0, 90] deg, got {self.acceptance_half_angle_deg}")
        if not 0 <= self.min_range_mm < self.max_range_mm:
            raise InputError(f"need 0 <= min range < max range, got {self.min_range_mm}, {self.max_range_mm}")
        if self.link_radius_mm < 0 or self.los_clearance_mm < 0:
            raise InputError("link radius and line-of-sight clearance must be >= 0")


@dataclass(frozen=True)
class BeamReport:
    """Per SMR (..., H): incidence angle, range, whether a link blocks the beam; `code` combines them."""

    incidence_deg: Array  # angle between the SMR aperture axis and the line to the tracker
    range_mm: Array
    blocked: se3.Mask
    faces: se3.Mask  # incidence within the acceptance half angle
    in_range: se3.Mask

    @property
    def code(self) -> NDArray[np.int64]:
        """0 ok, 1 faces away or blocked, 2 out of range (the simulated cell's beam states)."""
        return np.where(~self.in_range, 2, np.where(self.faces & ~self.blocked, 0, 1))


def segment_distance(p1: ArrayLike, q1: ArrayLike, p2: ArrayLike, q2: ArrayLike) -> Array:
    """Smallest distance between segments p1-q1 and p2-q2 (..., 3), broadcast; degenerate segments ok.

    Closest points of two segments (Ericson, Real-Time Collision Detection, 5.1.9), branch-free."""
    p1, q1, p2, q2 = (np.asarray(x, dtype=float) for x in (p1, q1, p2, q2))
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    eps = 1e-12
    a_ok, e_ok = a > eps, e > eps
    a_s, e_s = np.where(a_ok, a, 1.0), np.where(e_ok, e, 1.0)
    denom = a * e - b * b
    parallel = denom <= eps * np.maximum(a * e, eps)
    s = np.where(parallel, 0.0, np.clip((b * f - c * e) / np.where(parallel, 1.0, denom), 0.0, 1.0))
    t = (b * s + f) / e_s
    # t outside [0, 1]: clamp it and recompute s for the clamped t
    s = np.where(t < 0.0, np.clip(-c / a_s, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a_s, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    # degenerate segments: a point against a segment (or a point)
    s = np.where(a_ok, s, 0.0)
    t = np.where(a_ok, t, np.clip(f / e_s, 0.0, 1.0))
    s = np.where(e_ok, s, np.where(a_ok, np.clip(-c / a_s, 0.0, 1.0), 0.0))
    t = np.where(e_ok, t, 0.0)
    gap = (p1 + s[..., None] * d1) - (p2 + t[..., None] * d2)
    return se3.floats(np.linalg.norm(gap, axis=-1))


def link_segments(joint_origins_mm: ArrayLike) -> tuple[Array, Array]:
    """Capsule axes (..., n-1, 3) start and end: each joint origin to the next one."""
    o = np.asarray(joint_origins_mm, dtype=float)
    return o[..., :-1, :], o[..., 1:, :]


def beam_report(
    view: TrackerView, smr_mm: ArrayLike, facing: ArrayLike, joint_origins_mm: ArrayLike
) -> BeamReport:
    """The tracker's view of SMRs at smr_mm (..., H, 3) (robot base) whose aperture axes are facing
    (..., 3) or (..., H, 3) (unit), with the links' capsules around joint_origins_mm (..., n, 3)."""
    smr = np.asarray(smr_mm, dtype=float)
    face = np.asarray(facing, dtype=float)
    if face.ndim == smr.ndim - 1:
        face = face[..., None, :]
    beam = view.tracker_mm - smr
    rng_mm = np.linalg.norm(beam, axis=-1)
    u = beam / np.maximum(rng_mm, 1e-9)[..., None]
    cos = np.clip(np.einsum("...i,...i->...", u, face / np.linalg.norm(face, axis=-1, keepdims=True)), -1, 1)
    faces = cos >= np.cos(np.radians(view.acceptance_half_angle_deg))
    in_range = (rng_mm >= view.min_range_mm) & (rng_mm <= view.max_range_mm)
    if view.link_radius_mm > 0:
        start = smr + u * np.minimum(view.los_clearance_mm, rng_mm)[..., None]
        a, b = link_segments(joint_origins_mm)  # (..., L, 3)
        end = np.broadcast_to(view.tracker_mm, smr.shape)
        d = segment_distance(start[..., :, None, :], end[..., :, None, :],
                             a[..., None, :, :], b[..., None, :, :])  # (..., H, L)
        blocked = se3.bools((d < view.link_radius_mm).any(axis=-1))
    else:
        blocked = np.zeros(rng_mm.shape, dtype=bool)
    return BeamReport(np.degrees(np.arccos(cos)), rng_mm, blocked, se3.bools(faces), se3.bools(in_range))


def plate_beams(
    view: TrackerView, model: RobotModel, q_rad: ArrayLike, holders_flange_mm: ArrayLike,
    facing_flange: ArrayLike = (0.0, 0.0, 1.0),
) -> BeamReport:
    """beam_report for a plate on the flange of `model` at joints q (..., n): holders (H, 3) and the SMR
    aperture axis (3,) in the flange frame (flange z by default)."""
    frames, T = model.joint_frames(q_rad)
    smr = se3.apply(T[..., None, :, :], np.asarray(holders_flange_mm, dtype=float))
    facing = np.einsum("...ij,j->...i", T[..., :3, :3], np.asarray(facing_flange, dtype=float))
    return beam_report(view, smr, facing, frames[..., :3, 3])
