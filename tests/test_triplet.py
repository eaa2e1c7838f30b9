"""SMR triplet → end-effector pose, plate geometry and rigid-body diagnostics, on simulated truth."""

from __future__ import annotations

import numpy as np
import pytest

from calib import se3
from calib.triplet import (
    PlateGeometry,
    degenerate_triplets,
    kabsch,
    plate_frame,
    register,
    rigid_body,
    triplet_problem,
)

HOLDERS = np.array([[0.0, 0.0, 0.0], [120.0, 0.0, 0.0], [40.0, 90.0, 0.0]])  # a drawing's plate frame


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    return se3.from_rotvec(rng.normal(size=(n, 3)), rng.uniform(-2000, 2000, size=(n, 3)))


def test_plate_frame_definition():
    T = se3.from_rotvec([0.3, -0.4, 1.2], [100.0, 200.0, -50.0])
    P = se3.apply(T, HOLDERS)
    F = plate_frame(P)
    R = F[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(F[:3, 3], P.mean(axis=0))
    e12 = (P[1] - P[0]) / np.linalg.norm(P[1] - P[0])
    n = np.cross(P[1] - P[0], P[2] - P[0])
    assert np.allclose(R[:, 0], e12) and np.allclose(R[:, 2], n / np.linalg.norm(n))
    assert np.allclose(R[:, 1], np.cross(R[:, 2], R[:, 0]))
    # holders in the xy plane of the drawing: the plate frame is the drawing frame moved by T
    assert np.allclose(F, T @ se3.make(np.eye(3), HOLDERS.mean(axis=0)), atol=1e-9)


def test_collinear_triplet_is_rejected():
    with pytest.raises(ValueError, match="collinear"):
        plate_frame(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]))


def test_register_recovers_known_poses_noise_free():
    rng = np.random.default_rng(0)
    plate = PlateGeometry.from_nominal(HOLDERS)
    S_true = _random_poses(rng, 50)
    P = se3.apply(S_true[:, None], plate.points_mm)
    S, rms = register(plate, P)
    assert np.abs(S - S_true).max() < 1e-9 and rms.max() < 1e-9
    # the EE origin is the SMR centroid
    assert np.allclose(S[:, :3, 3], P.mean(axis=1), atol=1e-9)


def test_declared_tool_point_moves_the_origin():
    rng = np.random.default_rng(1)
    tool = np.array([5.0, -10.0, 150.0])
    plate = PlateGeometry.from_nominal(HOLDERS, tool_mm=tool)
    S_plate = _random_poses(rng, 10)
    P = se3.apply(S_plate[:, None], plate.points_mm)
    S, _ = register(plate, P)
    assert np.allclose(S[:, :3, 3], se3.apply(S_plate, tool), atol=1e-9)
    assert np.allclose(S[:, :3, :3], S_plate[:, :3, :3], atol=1e-12)
    S0, _ = register(plate, P, tool=False)
    assert np.allclose(S0, S_plate, atol=1e-9)


def test_kabsch_matches_known_transform_with_reflection_guard():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(8, 6, 3)) * 100
    T = _random_poses(rng, 8)
    Tk, rms = kabsch(A, se3.apply(T[:, None], A))
    assert np.abs(Tk - T).max() < 1e-9 and rms.max() < 1e-9
    assert np.all(np.linalg.det(Tk[:, :3, :3]) > 0)


def test_nominal_geometry_and_dict_round_trip():
    plate = PlateGeometry.from_nominal(HOLDERS, tool_mm=[1.0, 2.0, 3.0])
    assert np.allclose(plate.points_mm.mean(axis=0), 0.0, atol=1e-12)
    assert np.allclose(plate.points_mm[:, 2], 0.0, atol=1e-12)  # z is the plate normal
    d = np.linalg.norm(plate.points_mm[1] - plate.points_mm[0])
    assert np.isclose(d, 120.0)
    back = PlateGeometry.from_dict(plate.to_dict())
    assert np.allclose(back.points_mm, plate.points_mm) and np.allclose(back.tool_mm, [1, 2, 3])
    assert set(plate.to_dict()["points_mm"][0]) == {"x_mm", "y_mm", "z_mm"}
    with pytest.raises(ValueError, match="x_mm"):
        PlateGeometry.from_dict({"points_mm": [{"x": 1}]})
    with pytest.raises(ValueError, match="3 SMR"):
        PlateGeometry.from_dict({"points_mm": [{"x_mm": 0, "y_mm": 0, "z_mm": 0}] * 2})


def test_procrustes_mean_shape():
    rng = np.random.default_rng(3)
    truth = PlateGeometry.from_nominal(HOLDERS)
    S_true = _random_poses(rng, 400)
    P = se3.apply(S_true[:, None], truth.points_mm)
    exact = PlateGeometry.from_measurements(P)
    assert np.abs(exact.points_mm - truth.points_mm).max() < 1e-9
    sigma = 0.02
    noisy = PlateGeometry.from_measurements(P + rng.normal(scale=sigma, size=P.shape))
    # each coordinate of the mean shape is an average of 400 noisy ones: error ~ sigma / 20
    assert np.abs(noisy.points_mm - truth.points_mm).max() < 5 * sigma / np.sqrt(400)


def test_rigid_body_statistics_match_injected_noise():
    rng = np.random.default_rng(4)
    plate = PlateGeometry.from_nominal(HOLDERS)
    J, sigma = 2000, 0.01
    P = se3.apply(_random_poses(rng, J)[:, None], plate.points_mm)
    exact = rigid_body(P)
    assert np.all(exact.psi_rad < 1e-10) and np.all(exact.std_mm < 1e-9) and exact.outliers.size == 0
    noisy = P + rng.normal(scale=sigma, size=P.shape)
    noisy[7, 2] += np.array([0.0, 0.0, 0.5])  # one SMR not seated: a psi outlier
    rb = rigid_body(noisy)
    true_d = [120.0, np.hypot(40, 90), np.hypot(80, 90)]
    assert np.allclose(rb.mean_mm, true_d, atol=5 * sigma * np.sqrt(2 / J) + 1e-3)
    # a distance's error is the difference of two points' errors along the line: std = sqrt(2) sigma
    clean = rigid_body(np.delete(noisy, 7, axis=0))
    assert np.allclose(clean.std_mm, np.sqrt(2) * sigma, rtol=0.08)
    assert rb.std_mm[1] > clean.std_mm[1]  # the unseated SMR 3 shows in pair 1-3
    assert np.allclose(rb.ratio, rb.std_mm / rb.mean_mm)
    assert rb.distances_mm.shape == (J, 3) and rb.psi_rad.shape == (J,)
    # tilt noise of a ~100 mm plate from 0.01 mm points is ~1e-4 rad: the median psi is of that order
    assert 2e-5 < rb.psi_median_rad < 3e-4
    assert 7 in rb.outliers and len(rb.outliers) < 0.01 * J


def test_bad_point_arrays_are_rejected():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        rigid_body(np.zeros((5, 4, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        register(PlateGeometry.from_nominal(HOLDERS), np.full((2, 3, 3), np.nan))


# ---- degenerate triplets and implausible values (issue 10) ---------------------------------------
def test_degenerate_triplets_are_found_at_any_pose_and_named():
    rng = np.random.default_rng(3)
    T = _random_poses(rng, 50)
    P = se3.apply(T[:, None], HOLDERS[None])
    assert not degenerate_triplets(P).any()
    collinear = P.copy()
    collinear[7, 2] = (P[7, 0] + P[7, 1]) / 2 + 0.05  # 50 um off the line of a 120 mm side
    twice = P.copy()
    twice[11, 1] = P[11, 0] + [0.2, 0.0, 0.0]
    assert np.flatnonzero(degenerate_triplets(collinear)).tolist() == [7]
    assert np.flatnonzero(degenerate_triplets(twice)).tolist() == [11]
    assert "collinear" in triplet_problem(collinear[7])
    assert "SMRs 1-2 are 0.2 mm apart" in triplet_problem(twice[11])
    assert triplet_problem(P[0]) == ""


def test_implausible_values_are_refused_before_any_svd():
    P = se3.apply(se3.from_rotvec([0.1, 0.2, 0.3], [1000.0, 0.0, 0.0]), HOLDERS)[None]
    huge = P.copy()
    huge[0, 1, 2] = 1e308
    with pytest.raises(ValueError, match="beyond"):
        register(PlateGeometry.from_nominal(HOLDERS), huge)
    with pytest.raises(ValueError, match="tool_mm"):
        PlateGeometry(HOLDERS, [np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="tool_mm"):
        PlateGeometry(HOLDERS, [1e308, 0.0, 0.0])
