"""End-effector poses from three SMR centres, and the rigid-body checks of the paper's Sect. 4.2.

The paper measures three 12.7 mm SMRs in holders glued to a plate on the last link and derives the
6-DOF pose S_j of the plate from each triplet. Its quality checks (Figs. 6-7): the three inter-SMR
distances over all poses (mean, std, std/mean), and the angles psi_j of Eq. 8, Delta C_j = C_j C_avg^-1,
where C_j is the orientation of each triplet registered onto the first one and C_avg their Moakher mean.

Point registration is the least-squares rigid fit without scale (Kabsch 1976 / Umeyama 1991), batched
through numpy's stacked SVD. The plate frame: origin at the SMR centroid, x from SMR 1 toward SMR 2,
z along (P2-P1) x (P3-P1), y = z x x. A declared tool point moves the origin of S to that point.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from calib import se3
from calib.errors import DataError, InputError
from calib.fileio import POSITION_LIMIT_MM
from calib.rotations import karcher_mean, psi_angles
from calib.se3 import Array

PAIRS = ((0, 1), (0, 2), (1, 2))
PAIR_NAMES = ("1-2", "1-3", "2-3")
PSI_OUTLIER_DEG = 0.015  # the paper's caution level for psi (Sect. 5)
MIN_SIDE_MM = 1.0  # two SMR centres closer than this are one SMR read twice (the balls are 6-38 mm)
MIN_HEIGHT_RATIO = 0.01  # a triangle flatter than 1 % of its longest side gives no usable orientation


def _points(P: ArrayLike, name: str = "SMR points") -> Array:
    P = np.asarray(P, dtype=float)
    if P.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must be (..., 3, 3) (rows SMR 1..3, columns x, y, z mm), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise InputError(f"{name} contain non-finite values")
    if np.any(np.abs(P) > POSITION_LIMIT_MM):
        raise InputError(f"{name} contain values beyond ±{POSITION_LIMIT_MM:g} mm "
                         f"(max |x| {np.abs(P).max():.6g})")
    return P


def degenerate_triplets(P: ArrayLike) -> se3.Mask:
    """Mask (J,) of triplets (J, 3, 3) that define no plate frame: two centres (nearly) coincide, or the
    three are (nearly) collinear; scale-aware, so it means the same at any distance from the tracker.
    triplet_problem(P[j]) says why."""
    side, height = _shape(_points(P))
    return se3.bools((side.min(axis=-1) < MIN_SIDE_MM) | (height < MIN_HEIGHT_RATIO * side.max(axis=-1)))


def triplet_problem(p: ArrayLike) -> str:
    """Why one triplet (3, 3) is degenerate ('' if it is not)."""
    side, height = _shape(_points(p)[None])
    sides, h, longest = side[0], float(height[0]), float(side[0].max())
    k = int(np.argmin(sides))
    if sides[k] < MIN_SIDE_MM:
        return f"SMRs {PAIR_NAMES[k]} are {sides[k]:.3g} mm apart (the same centre twice?)"
    if h < MIN_HEIGHT_RATIO * longest:
        return (f"the three centres are (nearly) collinear (height {h:.3g} mm over a "
                f"{longest:.4g} mm side)")
    return ""


def _shape(P: Array) -> tuple[Array, Array]:
    """Side lengths (J, 3) in PAIRS order and the height (J,) over the longest side."""
    side = np.stack([np.linalg.norm(P[..., b, :] - P[..., a, :], axis=-1) for a, b in PAIRS], axis=-1)
    area2 = np.linalg.norm(np.cross(P[..., 1, :] - P[..., 0, :], P[..., 2, :] - P[..., 0, :]), axis=-1)
    return side, area2 / np.maximum(side.max(axis=-1), 1e-300)


def plate_frame(P: ArrayLike) -> Array:
    """Plate frames (..., 4, 4) of SMR triplets (..., 3, 3) (see module docstring)."""
    P = _points(P)
    e1 = P[..., 1, :] - P[..., 0, :]
    z = np.cross(e1, P[..., 2, :] - P[..., 0, :])
    n1 = np.linalg.norm(e1, axis=-1)
    nz = np.linalg.norm(z, axis=-1)
    if np.any(nz <= 1e-9 * np.maximum(n1, 1.0) ** 2):
        bad = np.flatnonzero((nz <= 1e-9 * np.maximum(n1, 1.0) ** 2).ravel())[0]
        raise DataError(f"SMR triplet {bad} is degenerate: the three centres are (nearly) collinear")
    x = e1 / n1[..., None]
    z = z / nz[..., None]
    y = np.cross(z, x)
    return se3.make(np.stack([x, y, z], axis=-1), P.mean(axis=-2))


def kabsch(A: ArrayLike, B: ArrayLike) -> tuple[Array, Array]:
    """Rigid transforms T (..., 4, 4) minimising sum_i |T a_i - b_i|^2 for point sets (..., N, 3).

    Returns T and the rms residual (...,) in the units of the points.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    T = _kabsch(A, B)
    res = se3.apply(T[..., None, :, :], A) - B
    return T, np.sqrt(np.mean(np.sum(res**2, axis=-1), axis=-1))


def _kabsch(A: Array, B: Array) -> Array:
    """The transforms of kabsch without the residual (callers that only need the fit)."""
    ca, cb = A.mean(axis=-2), B.mean(axis=-2)
    H = np.swapaxes(A - ca[..., None, :], -1, -2) @ (B - cb[..., None, :])  # (..., 3, 3)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.ones(H.shape[:-1])
    D[..., -1] = np.where(d == 0, 1.0, d)
    Rm = np.swapaxes(Vt, -1, -2) @ (D[..., :, None] * np.swapaxes(U, -1, -2))
    return se3.make(Rm, cb - np.einsum("...ij,...j->...i", Rm, ca))


@dataclass
class PlateGeometry:
    """SMR holder centres (rows 1..3) in the end-effector frame, mm, and the declared tool point."""

    points_mm: Array
    tool_mm: Array = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.points_mm = _points(self.points_mm, "plate points")
        tool = np.asarray(self.tool_mm, dtype=float)
        if tool.shape != (3,) or not np.all(np.isfinite(tool)) or np.any(np.abs(tool) > POSITION_LIMIT_MM):
            raise InputError(f"tool_mm must be three finite numbers within ±{POSITION_LIMIT_MM:g} mm, "
                             f"got {self.tool_mm!r}")
        self.tool_mm = tool

    @classmethod
    def from_nominal(cls, holders_mm: ArrayLike, tool_mm: ArrayLike | None = None) -> PlateGeometry:
        """Geometry from holder centres given in any plate frame (e.g. a drawing); tool_mm in the EE frame."""
        H = _points(holders_mm, "holder centres")
        F = plate_frame(H)
        return cls(se3.apply(se3.inv(F), H), np.zeros(3) if tool_mm is None else se3.floats(tool_mm))

    @classmethod
    def from_measurements(
        cls, P: ArrayLike, tool_mm: ArrayLike | None = None, tol_mm: float = 1e-12, max_iter: int = 20
    ) -> PlateGeometry:
        """Mean measured shape of triplets (J, 3, 3) by generalised Procrustes analysis."""
        P = _points(P)
        if P.ndim != 3 or len(P) < 1:
            raise ValueError(f"SMR triplets must be (J, 3, 3) with J >= 1, got {P.shape}")
        ref = se3.apply(se3.inv(plate_frame(P[0])), P[0])
        for _ in range(max_iter):
            T, _ = kabsch(P, ref)  # each triplet onto the current mean shape
            mean = se3.apply(T[:, None], P).mean(axis=0)
            new = se3.apply(se3.inv(plate_frame(mean)), mean)
            done = np.max(np.abs(new - ref)) < tol_mm
            ref = new
            if done:
                break
        return cls(ref, np.zeros(3) if tool_mm is None else se3.floats(tool_mm))

    def to_dict(self) -> dict[str, Any]:
        """JSON form (mm, unit-suffixed keys) for the calibration table."""
        return {"points_mm": [_xyz(p) for p in self.points_mm], "tool_mm": _xyz(self.tool_mm)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PlateGeometry:
        """Inverse of to_dict; a bad or missing field is a one-line ValueError naming it."""
        try:
            pts = [[float(p[k]) for k in ("x_mm", "y_mm", "z_mm")] for p in d["points_mm"]]
            tool = [float(d.get("tool_mm", {}).get(k, 0.0)) for k in ("x_mm", "y_mm", "z_mm")]
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"plate geometry: bad or missing field {exc}") from exc
        if len(pts) != 3:
            raise InputError(f"plate geometry: points_mm needs 3 SMR holders, got {len(pts)}")
        return cls(np.array(pts), np.array(tool))


def _xyz(p: Array) -> dict[str, float]:
    return {"x_mm": float(p[0]), "y_mm": float(p[1]), "z_mm": float(p[2])}


def register(geometry: PlateGeometry, P: ArrayLike, tool: bool = True) -> tuple[Array, Array]:
    """EE poses S (J, 4, 4) in the sensor frame from measured triplets P (J, 3, 3), and rms fit (J,) mm."""
    P = _points(P)
    S, rms = kabsch(geometry.points_mm, P)
    if tool and np.any(geometry.tool_mm != 0):
        S = S @ se3.make(np.eye(3), geometry.tool_mm)
    return S, rms


@dataclass
class RigidBody:
    """How well the triplets keep one rigid shape (paper Figs. 6-7). Pairs in PAIR_NAMES order."""

    distances_mm: Array  # (J, 3)
    mean_mm: Array  # (3,)
    std_mm: Array  # (3,)
    ratio: Array  # (3,) std / mean
    psi_rad: Array  # (J,)
    psi_median_rad: float
    outliers: np.ndarray  # indices with psi above the threshold


def rigid_body(P: ArrayLike, psi_threshold_deg: float = PSI_OUTLIER_DEG) -> RigidBody:
    """Rigid-body diagnostics of triplets (J, 3, 3): distances and the Eq. 8 angles psi_j."""
    P = _points(P)
    if P.ndim != 3 or len(P) < 2:
        raise ValueError(f"rigid-body check needs SMR triplets (J, 3, 3) with J >= 2, got {P.shape}")
    d = np.stack([np.linalg.norm(P[:, a] - P[:, b], axis=-1) for a, b in PAIRS], axis=-1)
    mean = d.mean(axis=0)
    std = d.std(axis=0, ddof=1)
    T = _kabsch(P, P[0])  # every triplet into the frame of the first one
    C = plate_frame(se3.apply(T[:, None], P))[:, :3, :3]
    psi = psi_angles(C, karcher_mean(C))
    return RigidBody(
        distances_mm=d,
        mean_mm=mean,
        std_mm=std,
        ratio=std / mean,
        psi_rad=psi,
        psi_median_rad=float(np.median(psi)),
        outliers=np.flatnonzero(psi > np.deg2rad(psi_threshold_deg)),
    )
