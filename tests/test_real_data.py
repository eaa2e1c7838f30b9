"""Real UR10 + Leica T-Mac data (ipa-robot-accuracy, MIT licence, see collector/data/ipa-ur10/LICENSE.md).

The README of the data states: series B's global calibration has a median target position error of
about 1 mm and orientation about 0.08 deg with the nominal UR10 model; local calibrations from the 16
poses nearest in joint space do better in median. The probe orientation convention (intrinsic XYZ Euler
angles) is checked independently on the hand-eye file, whose flange poses come from the controller.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import evaluation, handeye, se3
from calib.kinematics import RobotModel
from collector.data import IPA_UR10
from collector.formats import measurements, sixdof, tables

DATA = IPA_UR10
SERIES_B = DATA / "series_B_joint_configurations.csv"
HANDEYE = DATA / "series_B_calibration_handeye.csv"


@pytest.fixture(scope="module")
def series_b() -> tuple:
    return measurements.read_poses(SERIES_B, preset="ipa-ur10"), RobotModel.load("ur10")


@pytest.mark.parametrize("seed", [0, 1])
def test_series_b_holdout_matches_the_published_figures(series_b: tuple, seed: int) -> None:
    poses, model = series_b
    h = evaluation.holdout_evaluation(poses, model, H=200, seed=seed, N=16).to_dict()
    assert 0.5 <= h["p_global_median_mm"] <= 2.0
    assert 0.04 <= h["eta_global_median_deg"] <= 0.15
    assert h["p_local_median_mm"] < h["p_global_median_mm"]
    assert h["eta_local_median_deg"] < h["eta_global_median_deg"]
    # and by a clear margin (measured: about 0.36 mm / 0.030 deg vs 1.0 mm / 0.077 deg)
    assert h["p_local_median_mm"] < 0.6 * h["p_global_median_mm"]
    assert h["eta_local_median_deg"] < 0.6 * h["eta_global_median_deg"]


def test_series_b_probe_offset_is_physical(series_b: tuple) -> None:
    """The global X puts the T-Mac ~93 mm out along the flange z axis, as mounted."""
    poses, model = series_b
    he = handeye.shah(model.fk(poses.q_rad), poses.S)
    x = he.X[:3, 3]
    assert 85.0 < x[2] < 100.0 and np.hypot(x[0], x[1]) < 5.0


@pytest.mark.parametrize("convention", ["xyz", "ZYX", "zyx"])
def test_other_euler_conventions_do_not_fit(series_b: tuple, convention: str) -> None:
    """Guards the preset: a wrong convention gives residuals far above the published ones."""
    _, model = series_b
    mapping = replace(sixdof.load_mapping("ipa-ur10"), convention=convention)
    poses = sixdof.read_6dof_csv(SERIES_B, mapping)
    R = model.fk(poses.q_rad)
    he = handeye.shah(R, poses.S, on_degenerate="flag")
    eta, p = handeye.residuals(R, poses.S, he.X, he.Y)
    assert np.degrees(np.median(eta)) > 0.2 or np.median(p) > 50.0


def test_handeye_file_confirms_the_convention() -> None:
    """Controller flange poses (m, quaternion xyzw) + tracker poses: same probe offset, small residuals."""
    t = tables.read_table(HANDEYE, separator=";")
    assert len(t.rows) == 25
    flange = se3.make(
        Rotation.from_quat(t.columns(["flange_qx", "flange_qy", "flange_qz", "flange_qw"], ",")).as_matrix(),
        1000.0 * t.columns(["flange_x", "flange_y", "flange_z"], ","),
    )
    angles = t.columns(["measurement_rx", "measurement_ry", "measurement_rz"], ",")
    pos = t.columns(["measurement_x", "measurement_y", "measurement_z"], ",")
    residual = {}
    for conv in ("XYZ", "xyz"):
        S = se3.make(Rotation.from_euler(conv, angles, degrees=True).as_matrix(), pos)
        he = handeye.shah(flange, S, on_degenerate="flag")
        eta, p = handeye.residuals(flange, S, he.X, he.Y)
        residual[conv] = (np.degrees(np.median(eta)), np.median(p), np.linalg.norm(he.X[:3, 3]))
    eta_deg, p_mm, offset_mm = residual["XYZ"]
    assert eta_deg < 0.1 and p_mm < 1.5 and 85.0 < offset_mm < 100.0
    assert residual["xyz"][0] > 1.0  # the extrinsic reading is degrees off


def test_headline_counts_every_pose_and_the_subset_is_labelled(series_b: tuple) -> None:
    """Degenerate local fits fall back to the global one and stay in the headline (n_fallback); the
    figures over the observable poses only are the labelled '_observable' / '_same' subset."""
    poses, model = series_b
    hd = evaluation.holdout_evaluation(poses, model, H=200, seed=0, N=16)
    h = hd.to_dict()
    ok = h["n_test"] - h["n_degenerate"]
    assert 0 < ok < h["n_test"] and h["n_fallback"] == h["n_degenerate"]
    assert h["eta_global_median_same_deg"] != h["eta_global_median_deg"]
    assert h["p_local_median_observable_mm"] < 0.6 * h["p_global_median_same_mm"]
    # the headline is over all 200 (measured 0.383 mm) and is worse than the observable subset (0.358)
    p_all = np.where(hd.degenerate, hd.p_global_mm, hd.p_local_mm)
    assert h["p_local_median_mm"] == float(np.median(p_all))
    assert h["p_local_median_mm"] > h["p_local_median_observable_mm"]
