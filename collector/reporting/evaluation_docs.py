"""The typed shape of what `localcal eval` returns (and `eval --json` prints, and the report's `evaluation`
member holds): the head of the call, calib.summaries' comparison or hold-out figures, every corrector's
CorrectorSummary, the no-repeat headline and what the data adds (drift, weather).

Degrees and mm, as written; the keys are the JSON's.
"""

from __future__ import annotations

from typing import Literal, TypedDict

from calib.summaries import ComparisonSummary, CorrectorSummary, HoldoutSummary, RigidBodySummary


class NoRepeat(TypedDict):
    """The headline over the test poses with no training pose within repeat_deg (Eq.-10 distance), beside
    how many there are: global from the "global" corrector's figures, local from nearest-local's."""

    repeat_deg: float
    n: int
    n_no_repeat: int | None
    eta_global_median_deg: float | None
    p_global_median_mm: float | None
    eta_local_median_deg: float | None
    p_local_median_mm: float | None


class CrossValidation(TypedDict):
    """The training data's cross-validation: what `auto` chose and every corrector's CV figures."""

    auto_choice: str
    correctors: dict[str, CorrectorSummary]


class EvaluationHead(TypedDict):
    source: str
    robot: str
    solver: str
    corrector: str
    correctors: dict[str, CorrectorSummary]
    no_repeat: NoRepeat
    cross_validation: CrossValidation
    warnings: list[str]


class _FromData(TypedDict, total=False):
    """Present when the data has them: drift against time (reference visits) and a session's weather."""

    drift: dict[str, object]
    environment: dict[str, object]


class CampaignEvaluation(EvaluationHead, ComparisonSummary, _FromData):
    """A target campaign: per-target global vs local (the paper's comparison) and the correctors at the
    targets."""

    mode: Literal["campaign"]


class _HoldoutExtras(_FromData, total=False):
    rigid_body: RigidBodySummary


class HoldoutEvaluation(EvaluationHead, HoldoutSummary, _HoldoutExtras):
    """Dense data: H held-out poses, local calibrations from each one's N nearest training poses."""

    mode: Literal["holdout"]
    seed: int
    neighbours: int


Evaluation = CampaignEvaluation | HoldoutEvaluation


class _MaybeCorrectors(TypedDict, total=False):
    correctors: dict[str, CorrectorSummary]
    no_repeat: NoRepeat


class CampaignComparison(ComparisonSummary, _MaybeCorrectors):
    """The paper's comparison alone (the demo's step 3), as report.render_comparison shows it."""

    mode: Literal["campaign"]
    robot: str
