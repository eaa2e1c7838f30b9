"""The demo's job on the simulated cell: corrected moves land where told, measured by the tracker."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console

from calib import table
from collector.demo import plan_campaign, run_demo


def test_plan_is_in_joint_space_with_the_papers_offsets() -> None:
    targets = np.radians([[10.0, -80, 90, -90, -90, 0], [20, -70, 80, -100, -90, 10]])
    plan = plan_campaign(targets)
    assert plan.q_rad.shape == (34, 6)
    assert np.array_equal(plan.fiducial[:17], np.arange(17))
    d = np.degrees(plan.q_rad[1:17] - targets[0])
    assert np.allclose(np.abs(d), [2, 2, 2, 3, 3, 4])  # Sect. 4.1: [2, -2, ±2, ±3, ±3, ±4]
    assert np.all(d[:, 0] > 0) and np.all(d[:, 1] < 0)


def test_local_calibration_lands_the_true_robot_where_told(tmp_path: Path) -> None:
    figures = run_demo(tmp_path, n_targets=5, seed=3, n_samples=10, console=Console(quiet=True))
    land = figures["landing"]
    # the simulated UR10 has ~1 mm of hidden kinematic and gravity error: global keeps it, local removes it
    assert land["global"]["p_median_mm"] > 0.4
    assert land["local"]["p_median_mm"] < 0.1
    assert land["local"]["p_median_mm"] < land["global"]["p_median_mm"] / 5
    assert land["local"]["eta_median_deg"] < land["global"]["eta_median_deg"]
    camp = figures["campaign"]
    assert camp["p_local_median_mm"] < camp["p_global_median_mm"] / 5
    assert table.load(tmp_path / "table.json").target_id.tolist() == [0, 1, 2, 3, 4]
    assert (tmp_path / "campaign.csv").read_text().startswith("target,fiducial,q1_deg")
