"""Per-pose errors of a corrector at held-out poses and what they sum to: medians over all poses and over
the poses without a repeat in training, worse-than-global counts, and the 95 % bounds' coverage per band
of distance to the nearest training pose (coverage_by_distance)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.se3 import Array
from calib.summaries import BandCoverage, CorrectorSummary, PerPose

# bands of Eq.-10 distance to the nearest training pose (deg) for coverage_by_distance: a repeat of a
# measured pose, then < 20, 20-40 and > 40 deg from every measured pose
REPEAT_DEG = 0.03
BAND_EDGES_DEG: tuple[float | None, ...] = (0.0, REPEAT_DEG, 20.0, 40.0, None)


def _median(a: Array) -> float | None:
    return float(np.median(a)) if np.size(a) else None


def coverage_by_distance(nearest_rad: Array, p_mm: Array, bound95_p_mm: Array, eta_rad: Array,
                         bound95_eta_rad: Array) -> list[BandCoverage]:
    """The 95 % bounds' coverage (p, eta) and median p per band of distance to the nearest training pose
    (BAND_EDGES_DEG): a bound must hold far from the data too, not only on average."""
    d = np.degrees(np.asarray(nearest_rad, dtype=float))
    out: list[BandCoverage] = []
    for lo, hi in zip(BAND_EDGES_DEG[:-1], BAND_EDGES_DEG[1:], strict=True):
        lo_f = float(lo or 0.0)
        sel = (d >= lo_f) & (d < (np.inf if hi is None else hi))
        n = int(sel.sum())
        out.append({
            "from_deg": lo_f, "to_deg": hi, "n": n,
            "bound95_coverage": float(np.mean(p_mm[sel] <= bound95_p_mm[sel])) if n else None,
            "eta_bound95_coverage": float(np.mean(eta_rad[sel] <= bound95_eta_rad[sel])) if n else None,
            "p_median_mm": _median(p_mm[sel])})
    return out


@dataclass
class PoseErrors:
    """Per-pose achieved and predicted errors of one corrector at test (or CV) poses."""

    eta_rad: Array
    p_mm: Array
    eta_pred_rad: Array
    p_pred_mm: Array
    bound95_p_mm: Array
    bound95_eta_rad: Array
    fallback: np.ndarray
    in_region: np.ndarray
    nearest_rad: Array | None = None  # Eq.-10 distance of each pose to the nearest training pose

    def coverage_by_distance(self) -> list[BandCoverage]:
        """coverage_by_distance of these poses (needs nearest_rad)."""
        if self.nearest_rad is None:
            raise ValueError("coverage_by_distance needs the distances to the training poses")
        return coverage_by_distance(self.nearest_rad, self.p_mm, self.bound95_p_mm, self.eta_rad,
                                    self.bound95_eta_rad)

    def summary(self, glob: PoseErrors | None, per_pose: bool = True) -> CorrectorSummary:
        """Figures over ALL poses (fallbacks included and counted)."""
        n = len(self.p_mm)
        worse = np.zeros(n, dtype=bool) if glob is None else (
            (self.eta_rad > glob.eta_rad) | (self.p_mm > glob.p_mm))
        out: CorrectorSummary = {
            "n": n, "n_fallback": int(self.fallback.sum()),
            "eta_median_deg": float(np.degrees(np.median(self.eta_rad))) if n else None,
            "p_median_mm": float(np.median(self.p_mm)) if n else None,
            "p_p90_mm": float(np.quantile(self.p_mm, 0.9)) if n else None,
            "n_worse_than_global": int(worse.sum()),
            "bound95_coverage": float(np.mean(self.p_mm <= self.bound95_p_mm)) if n else None,
            "eta_bound95_coverage": float(np.mean(self.eta_rad <= self.bound95_eta_rad)) if n else None,
            "p_pred_median_mm": float(np.median(self.p_pred_mm)) if n else None,
            "n_outside_region": int((~self.in_region).sum()),
        }
        if self.nearest_rad is not None:
            far = np.degrees(self.nearest_rad) >= REPEAT_DEG  # no repeat of a training pose
            eta_far = _median(self.eta_rad[far])
            out["n_no_repeat"] = int(far.sum())
            out["p_median_no_repeat_mm"] = _median(self.p_mm[far])
            out["eta_median_no_repeat_deg"] = None if eta_far is None else float(np.degrees(eta_far))
            out["coverage_by_distance"] = self.coverage_by_distance()
        if per_pose:
            out["per_pose"] = self.per_pose()
        return out

    def per_pose(self) -> PerPose:
        return {"p_mm": self.p_mm.tolist(), "eta_deg": np.degrees(self.eta_rad).tolist(),
                "p_pred_mm": self.p_pred_mm.tolist(), "eta_pred_deg": np.degrees(self.eta_pred_rad).tolist(),
                "bound95_p_mm": self.bound95_p_mm.tolist(), "fallback": self.fallback.tolist(),
                "in_region": self.in_region.tolist()}
