"""The typed shapes of the result summaries that `evaluate()`, the report, the figures and the JSON share
(degrees and mm, as written). The dicts themselves are unchanged: these name their keys and types.

calib.evaluation returns ComparisonSummary and HoldoutSummary from its to_dict methods and TableOnData
from table_on_data; calib.correctors' PoseErrors.summary a CorrectorSummary. tests/test_vocabulary.py
checks the keys agree.
"""

from __future__ import annotations

from typing import TypedDict


class RigidBodySummary(TypedDict):
    """calib.metrics.rigid_summary: the SMR triplets' rigid-body check (Figs. 6-7)."""

    distance_mean_mm: list[float]
    distance_std_mm: list[float]
    std_over_mean: list[float]
    psi_median_deg: float
    n_psi_outliers: int


class TargetRow(TypedDict):
    """One target of a comparison (a degenerate target keeps its own local errors here)."""

    target: int
    eta_global_deg: float
    p_global_mm: float
    eta_local_deg: float
    p_local_mm: float
    sigma_deg: float | None
    delta_theta_deg: float
    flagged: bool
    degenerate: bool


class _Medians(TypedDict):
    """Medians shared by both summaries: local over all (degenerate counted with the global fallback),
    '_observable' over the observable ones only, '_same' the global on those."""

    eta_global_median_deg: float | None
    p_global_median_mm: float | None
    eta_local_median_deg: float | None
    p_local_median_mm: float | None
    n_fallback: int
    eta_local_median_observable_deg: float | None
    p_local_median_observable_mm: float | None
    eta_global_median_same_deg: float | None
    p_global_median_same_mm: float | None
    n_local_worse: int
    n_degenerate: int
    delta_theta_median_deg: float | None


class ComparisonSummary(_Medians):
    """calib.evaluation.Comparison.to_dict: global vs local at the targets (the paper's Table/Figs.)."""

    n_targets: int
    local_worse_targets: list[int]
    degenerate_targets: list[int]
    flagged_targets: list[int]
    sigma_threshold_deg: float
    beta_all_pairs_std_deg: float
    beta_target_pairs_std_deg: float
    n_pairs_all: int
    kappa_X_median_deg: float | None
    kappa_Y_median_deg: float | None
    dx_median_mm: float | None
    dy_median_mm: float | None
    rigid_body: RigidBodySummary | None
    targets: list[TargetRow]


class HoldoutSummary(_Medians):
    """calib.evaluation.Holdout.to_dict: global vs local at H held-out poses of dense data."""

    n_test: int


class TableOnData(TypedDict):
    """calib.evaluation.table_on_data: a stored table's global and nearest-entry errors on data."""

    source: str
    n_poses: int
    eta_global_median_deg: float
    p_global_median_mm: float
    eta_local_median_deg: float
    p_local_median_mm: float
    n_local_worse: int


# ---- the correctors (calib.correctors) ----------------------------------------------------------------
class BandCoverage(TypedDict):
    """One band of Eq.-10 distance to the nearest training pose (calib.correctors.coverage): how often the
    95 % bounds held there and the median position error; None where the band is empty."""

    from_deg: float
    to_deg: float | None
    n: int
    bound95_coverage: float | None
    eta_bound95_coverage: float | None
    p_median_mm: float | None


class PerPose(TypedDict):
    """A corrector's per-pose errors and predictions at its test poses (degrees and mm)."""

    p_mm: list[float]
    eta_deg: list[float]
    p_pred_mm: list[float]
    eta_pred_deg: list[float]
    bound95_p_mm: list[float]
    fallback: list[bool]
    in_region: list[bool]


class _CorrectorCore(TypedDict):
    n: int
    n_fallback: int
    eta_median_deg: float | None
    p_median_mm: float | None
    p_p90_mm: float | None
    n_worse_than_global: int
    bound95_coverage: float | None
    eta_bound95_coverage: float | None
    p_pred_median_mm: float | None
    n_outside_region: int


class CorrectorSummary(_CorrectorCore, total=False):
    """calib.correctors.PoseErrors.summary: one corrector over ALL its test (or CV) poses, fallbacks
    included and counted. With the distances to the training poses: the same medians over the poses
    without a repeat in training (no training pose within REPEAT_DEG) and the coverage per distance band;
    'chosen': auto's pick; per_pose on request."""

    n_no_repeat: int
    p_median_no_repeat_mm: float | None
    eta_median_no_repeat_deg: float | None
    coverage_by_distance: list[BandCoverage]
    chosen: str
    per_pose: PerPose
