"""ISO 9283 (1998) pose accuracy and pose repeatability, and the standard's cube test poses; vectorized.

Frame: every pose given here is in one frame, the robot's base coordinate system for ISO 9283 (the
caller registers the measurements into it and says how). Positions in mm, angles in radians.

For each pose i (P poses) commanded as C_i = (R_ci, c_i) and attained n times as A_ij = (R_ij, a_ij),
j = 1..n (ISO 9283 Sects. 7.2.1 and 7.2.2):

- position accuracy   AP_P = sqrt(AP_x² + AP_y² + AP_z²),  (AP_x, AP_y, AP_z) = x̄ − x_c: the mean attained
  position minus the commanded one, x̄ = (1/n) Σ_j a_ij;
- orientation accuracy  AP_a = ā − a_c, AP_b = b̄ − b_c, AP_c = c̄ − c_c: the mean attained orientation
  angles minus the commanded ones about the base x, y, z axes. The angle differences are taken as
  (a_ij − a_c, b_ij − b_c, c_ij − c_c) := rotvec(R_ij R_ciᵀ), the small rotation from the commanded to
  the attained orientation written in the base frame: to first order the difference of the standard's
  angles, and free of the wrap-around and gimbal-lock trouble of differencing Euler angles;
- position repeatability RP_l = l̄ + 3 S_l, l_ij = |a_ij − x̄|, l̄ = (1/n) Σ_j l_ij,
  S_l = sqrt(Σ_j (l_ij − l̄)² / (n − 1));
- orientation repeatability RP_a = ±3 S_a, S_a = sqrt(Σ_j (a_ij − ā)² / (n − 1)), likewise b, c.

Repeatability needs n ≥ 2 cycles: with one cycle it is NaN (never zero). Missing cycles (a skipped visit)
are NaN transforms and are left out pose by pose.

Test poses (ISO 9283 Sect. 6.2): a cube in the working space with edges parallel to the base axes, one of
its four diagonal planes, P1 at the cube's centre and P2-P5 on the plane's diagonals at 10 % of the
diagonal's length from its corners. Corners are numbered C1-C4 counter-clockwise on the bottom face from
(−,−,−), C5-C8 above C1-C4, so the diagonal planes are C1-C2-C7-C8, C2-C3-C8-C5, C3-C4-C5-C6, C4-C1-C6-C7;
P2..P5 lie near the plane's corners in that order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from calib import se3
from calib.errors import DataError, InputError
from calib.se3 import Array

# ISO 9283 Sect. 6.2.3: the corners of each diagonal plane (indices into cube_corners).
DIAGONAL_PLANES = {
    "C1-C2-C7-C8": (0, 1, 6, 7), "C2-C3-C8-C5": (1, 2, 7, 4),
    "C3-C4-C5-C6": (2, 3, 4, 5), "C4-C1-C6-C7": (3, 0, 5, 6),
}
DEFAULT_PLANE = "C1-C2-C7-C8"
CORNER_FRACTION = 0.10  # P2-P5 at 10 % of the diagonal from its corners
# ISO 9283 Sect. 7.2.1: each cycle visits P1, P5, P4, P3, P2 (then back to P1 for the next cycle)
CYCLE_ORDER = (0, 4, 3, 2, 1)
_SIGNS = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                   [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=float)


@dataclass(frozen=True)
class PoseStatistics:
    """ISO 9283 accuracy and repeatability per pose (P poses): mm and radians, frame of the inputs."""

    AP_P_mm: Array  # (P,)
    AP_xyz_mm: Array  # (P, 3) AP_x, AP_y, AP_z
    AP_abc_rad: Array  # (P, 3) AP_a, AP_b, AP_c
    RP_l_mm: Array  # (P,) l̄ + 3 S_l, NaN below 2 cycles
    RP_abc_rad: Array  # (P, 3) 3 S_a, 3 S_b, 3 S_c (the ± is implied), NaN below 2 cycles
    l_mean_mm: Array  # (P,) l̄
    S_l_mm: Array  # (P,)
    cycles: np.ndarray  # (P,) attained cycles counted per pose

    def to_dict(self, names: list[str] | None = None) -> dict[str, Any]:
        """Degrees and mm, one entry per pose (names default to P1, P2, ...)."""
        names = names or [f"P{i + 1}" for i in range(len(self.AP_P_mm))]
        ap, rp = np.degrees(self.AP_abc_rad), np.degrees(self.RP_abc_rad)
        return {"poses": [{
            "pose": n, "cycles": int(self.cycles[i]), "AP_P_mm": _num(self.AP_P_mm[i]),
            **{f"AP_{k}_mm": _num(self.AP_xyz_mm[i, m]) for m, k in enumerate("xyz")},
            **{f"AP_{k}_deg": _num(ap[i, m]) for m, k in enumerate("abc")},
            "RP_l_mm": _num(self.RP_l_mm[i]), "l_mean_mm": _num(self.l_mean_mm[i]),
            "S_l_mm": _num(self.S_l_mm[i]),
            **{f"RP_{k}_deg": _num(rp[i, m]) for m, k in enumerate("abc")},
        } for i, n in enumerate(names)]}


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def orientation_deviation(R_att: ArrayLike, R_cmd: ArrayLike) -> Array:
    """(..., 3) rad: rotvec(R_att R_cmdᵀ), the attained orientation's small angles about the base x, y, z
    axes relative to the commanded one (NaN where R_att is NaN)."""
    R_att, R_cmd = np.asarray(R_att, dtype=float)[..., :3, :3], np.asarray(R_cmd, dtype=float)[..., :3, :3]
    D = R_att @ np.swapaxes(R_cmd, -1, -2)
    bad = ~np.isfinite(D).all(axis=(-1, -2))
    w = se3.to_rotvec(np.where(bad[..., None, None], np.eye(3), D))
    return np.where(bad[..., None], np.nan, w)


def pose_statistics(T_cmd: ArrayLike, T_att: ArrayLike) -> PoseStatistics:
    """ISO 9283 accuracy and repeatability of P commanded poses (P, 4, 4), each attained over n cycles
    (P, n, 4, 4); NaN attained transforms are missing cycles. Formulas: see the module docstring."""
    T_cmd, T_att = np.asarray(T_cmd, dtype=float), np.asarray(T_att, dtype=float)
    if T_cmd.ndim != 3 or T_att.ndim != 4 or T_att.shape[0] != T_cmd.shape[0]:
        raise ValueError(f"commanded poses (P, 4, 4) and attained (P, n, 4, 4); got {T_cmd.shape}, "
                         f"{T_att.shape}")
    ok = np.isfinite(T_att).all(axis=(-1, -2))  # (P, n)
    n = ok.sum(axis=1)
    if (n == 0).any():
        raise DataError(f"pose {int(np.argmin(n)) + 1} has no attained cycle")
    a = np.where(ok[..., None], T_att[..., :3, 3], 0.0)  # (P, n, 3)
    x_bar = a.sum(axis=1) / n[:, None]
    ap_xyz = x_bar - T_cmd[:, :3, 3]
    d_abc = orientation_deviation(T_att, T_cmd[:, None])  # (P, n, 3)
    d_abc = np.where(ok[..., None], d_abc, 0.0)
    abc_bar = d_abc.sum(axis=1) / n[:, None]
    l = np.linalg.norm(a - x_bar[:, None], axis=-1)  # (P, n)
    l_bar = np.where(ok, l, 0.0).sum(axis=1) / n
    dof = np.where(n > 1, n - 1, np.nan)
    S_l = np.sqrt(np.where(ok, (l - l_bar[:, None]) ** 2, 0.0).sum(axis=1) / dof)
    S_abc = np.sqrt(np.where(ok[..., None], (d_abc - abc_bar[:, None]) ** 2, 0.0).sum(axis=1) / dof[:, None])
    return PoseStatistics(
        AP_P_mm=np.linalg.norm(ap_xyz, axis=-1), AP_xyz_mm=ap_xyz, AP_abc_rad=abc_bar,
        RP_l_mm=l_bar + 3.0 * S_l, RP_abc_rad=3.0 * S_abc, l_mean_mm=np.where(n > 1, l_bar, np.nan),
        S_l_mm=S_l, cycles=n,
    )


# ---- the test poses -------------------------------------------------------------------------------
def cube_corners(centre_mm: ArrayLike, edge_mm: float) -> Array:
    """(8, 3) mm: corners C1..C8 of the axis-parallel cube (numbering in the module docstring)."""
    return np.asarray(centre_mm, dtype=float) + 0.5 * float(edge_mm) * _SIGNS


def check_plane(plane: str) -> tuple[int, int, int, int]:
    if plane not in DIAGONAL_PLANES:
        raise InputError(f"diagonal plane {plane!r}: one of {', '.join(DIAGONAL_PLANES)}")
    return DIAGONAL_PLANES[plane]


def cube_positions(centre_mm: ArrayLike, edge_mm: float, plane: str = DEFAULT_PLANE,
                   fraction: float = CORNER_FRACTION) -> Array:
    """(5, 3) mm: P1 at the centre, P2..P5 on the plane's diagonals at `fraction` of the diagonal's length
    from the corners: P_i = C_i + fraction (C_opposite − C_i) = P1 + (1 − 2 fraction)(C_i − P1)."""
    if not 0.0 <= fraction < 0.5:
        raise InputError(f"corner fraction {fraction}: expected 0 <= fraction < 0.5")
    if not edge_mm > 0:
        raise InputError(f"cube edge {edge_mm} mm: expected a positive length")
    c = np.asarray(centre_mm, dtype=float)
    corners = cube_corners(c, edge_mm)[list(check_plane(plane))]
    return np.vstack([c, c + (1.0 - 2.0 * fraction) * (corners - c)])


def cube_poses(centre_mm: ArrayLike, edge_mm: float, R: ArrayLike | None = None, plane: str = DEFAULT_PLANE,
               fraction: float = CORNER_FRACTION) -> Array:
    """(5, 4, 4): the test positions with one orientation R (3, 3) (identity by default), base frame."""
    p = cube_positions(centre_mm, edge_mm, plane, fraction)
    Rm = np.eye(3) if R is None else np.asarray(R, dtype=float)[:3, :3]
    return se3.make(np.broadcast_to(Rm, (5, 3, 3)), p)


def cycle_sequence(cycles: int) -> np.ndarray:
    """(5 cycles,) pose indices of the ISO visiting order P1, P5, P4, P3, P2 repeated: every pose is
    approached from the same pose (hence the same direction) in every cycle."""
    if cycles < 1:
        raise InputError(f"cycles {cycles}: expected at least 1")
    return np.tile(np.array(CYCLE_ORDER), cycles)
