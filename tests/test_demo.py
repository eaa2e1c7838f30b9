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


def test_an_unmeasurable_job_pose_is_skipped_with_its_reason() -> None:
    """land(): a broken beam at one pose loses that pose (reported), never the others or the demo."""
    from types import SimpleNamespace

    from calib import se3, triplet
    from collector.demo import land
    from drivers.base import MeasurementFailed

    holders = np.array([[45.0, 0.0, 40.0], [-25.0, 40.0, 40.0], [-20.0, -45.0, 40.0]])
    plate = triplet.PlateGeometry.from_nominal(holders)
    truth = se3.from_rotvec(np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 0.0], [-0.3, 0.1, 0.0]]),
                            np.array([[1000.0, 0, 0], [0, 1000.0, 0], [0, 0, 1000.0]]))
    at = {"i": 0}

    def move_joints(q, speed, accel):
        at["i"] = int(q[0])
        return q

    def measure(holder, n):
        if at["i"] == 1:
            raise MeasurementFailed("beam broken")
        p = se3.apply(truth[at["i"]], plate.points_mm[holder - 1])  # SMR centres, sensor frame
        return SimpleNamespace(point_mm=p)

    robot, tracker = SimpleNamespace(move_joints=move_joints), SimpleNamespace(measure=measure)
    console = Console(record=True, width=120)
    T, ok = land(robot, tracker, np.arange(3.0)[:, None] * np.ones(6), plate, 5, console, "local")
    assert ok.tolist() == [True, False, True]
    assert np.isnan(T[1]).all()
    np.testing.assert_allclose(T[[0, 2]], truth[[0, 2]], atol=1e-9)
    assert "job pose 1 (local): skipped (beam broken)" in console.export_text()
