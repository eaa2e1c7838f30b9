"""The typed shapes of the result summaries that `evaluate()`, the report, the figures and the JSON share
(degrees and mm, as written). The dicts themselves are unchanged: these name their keys and types.

calib.evaluation (being rewritten, issue 18) returns ComparisonSummary and HoldoutSummary from its
to_dict methods; tests/test_vocabulary.py checks the keys agree.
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
