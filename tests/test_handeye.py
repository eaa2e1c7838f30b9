"""Hand-eye solvers against simulated truth, OpenCV as a peer, and real UR10 data (series D)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import se3
from calib.errors import DataError
from calib.handeye import (
    DegenerateCalibration,
    HandEye,
    refine,
    residuals,
    rotation_spread,
    shah,
    shah_groups,
)
from calib.kinematics import RobotModel
from calib.triplet import PlateGeometry, register
from collector.data import IPA_UR10

DATA = IPA_UR10 / "series_D_iso_cubes.csv"
UR_JOINTS = [
    "shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
    "wrist_1_joint", "wrist_2_joint", "wrist_3_joint",
]
X_TRUE = se3.from_rotvec([0.2, -0.5, 0.9], [12.0, -30.0, 180.0])
Y_TRUE = se3.from_rotvec([-1.0, 0.4, 2.2], [1500.0, -700.0, 300.0])


@pytest.fixture(scope="module")
def ur10() -> RobotModel:
    return RobotModel.load("ur10")


def _poses(model: RobotModel, rng: np.random.Generator, shape: tuple[int, ...], spread: float = np.pi):
    """Flange poses R over random joints, and the exact sensor poses S = Y^-1 R X."""
    R = model.fk(rng.uniform(-spread, spread, size=shape + (model.n_joints,)))
    return R, se3.inv(Y_TRUE) @ R @ X_TRUE


def _noisy(S: np.ndarray, rng: np.random.Generator, rot_rad: float, pos_mm: float) -> np.ndarray:
    n = S.shape[:-2]
    dT = se3.from_rotvec(rng.normal(scale=rot_rad, size=n + (3,)), rng.normal(scale=pos_mm, size=n + (3,)))
    return S @ dT


def _errors(h_X, h_Y, X=X_TRUE, Y=Y_TRUE):
    return (
        se3.relative_angle(h_X[..., :3, :3], X[:3, :3]), np.linalg.norm(h_X[..., :3, 3] - X[:3, 3], axis=-1),
        se3.relative_angle(h_Y[..., :3, :3], Y[:3, :3]), np.linalg.norm(h_Y[..., :3, 3] - Y[:3, 3], axis=-1),
    )


# ---- Shah, simulated ---------------------------------------------------------------------------
def test_shah_noise_free_recovers_truth(ur10):
    R, S = _poses(ur10, np.random.default_rng(0), (40,))
    h = shah(R, S)
    assert np.abs(h.X - X_TRUE).max() < 1e-9 and np.abs(h.Y - Y_TRUE).max() < 1e-9
    assert h.rot_rms_rad < 1e-12 and h.pos_rms_mm < 1e-9 and h.n_poses == 40
    assert not h.degenerate and h.reasons == [""] and h.method == "shah"


def test_shah_with_noise_is_within_statistical_bounds(ur10):
    rng = np.random.default_rng(1)
    R, S = _poses(ur10, rng, (800,))
    sr, sp = 1e-4, 0.05  # per-axis noise of the sensor: 0.006 deg, 50 um
    h = shah(R, _noisy(S, rng, sr, sp))
    ex, tx, ey, ty = _errors(h.X, h.Y)
    # averages over 800 poses: errors ~ sigma / sqrt(J) (x a small factor), far below the per-pose noise
    assert ex < 10 * sr / np.sqrt(800) and ey < 10 * sr / np.sqrt(800)
    assert tx < 10 * sp / np.sqrt(800) + 2000 * ex and ty < 10 * sp / np.sqrt(800) + 3000 * ey
    # per-pose residuals are the injected noise: angle rms sqrt(3) sr, position rms sqrt(3) sp
    assert h.rot_rms_rad == pytest.approx(np.sqrt(3) * sr, rel=0.1)
    assert h.pos_rms_mm == pytest.approx(np.sqrt(3) * sp, rel=0.1)


def test_shah_batched_with_padding_equals_one_by_one(ur10):
    rng = np.random.default_rng(2)
    R, S = _poses(ur10, rng, (6, 16))
    S = _noisy(S, rng, 2e-4, 0.1)
    w = np.ones((6, 16))
    w[2, 10:] = 0.0  # a smaller group padded to 16
    w[4, :3] = 0.0
    R[2, 10:] = se3.identity(6)  # padding content must not matter
    h = shah(R, S, weights=w)
    assert h.X.shape == (6, 4, 4) and h.rot_rms_rad.shape == (6,) and len(h.reasons) == 6
    assert list(h.n_poses) == [16, 16, 10, 16, 13, 16]
    for b in range(6):
        keep = w[b] > 0
        one = shah(R[b][keep], S[b][keep])
        assert np.abs(one.X - h.X[b]).max() < 1e-9 and np.abs(one.Y - h.Y[b]).max() < 1e-7
        assert one.pos_rms_mm == pytest.approx(h.pos_rms_mm[b], rel=1e-9)


def test_many_small_groups_and_one_at_a_time_give_the_same_bits(ur10):
    """Many small groups are summed on contiguous components, one group by einsum: the same values,
    bit for bit (a dense table is its groups' solutions, whichever way they were batched)."""
    rng = np.random.default_rng(5)
    R, S = _poses(ur10, rng, (24, 16), spread=0.3)
    S = _noisy(S, rng, 2e-4, 0.05)
    w = rng.uniform(0.5, 2.0, size=(24, 16)) * (rng.uniform(size=(24, 16)) > 0.2)
    for weights in (None, w):
        h = shah(R, S, weights=weights, on_degenerate="flag")
        for b in range(24):
            one = shah(R[b:b + 1], S[b:b + 1], weights=None if weights is None else weights[b:b + 1],
                       on_degenerate="flag")
            for field in ("X", "Y", "rot_rms_rad", "pos_rms_mm", "degenerate"):
                assert np.array_equal(getattr(one, field)[0], getattr(h, field)[b]), (b, field)
    rms, spread, axis = rotation_spread(R[..., :3, :3], w)
    for b in range(24):
        assert [np.array_equal(a[b], c[0]) for a, c in zip((rms, spread, axis), rotation_spread(
            R[b:b + 1, :, :3, :3], w[b:b + 1]), strict=True)] == [True] * 3


def test_shah_groups_is_shah_of_the_gathered_groups(ur10):
    """Groups given as indices into one set of poses: the same solutions as shah on the gathered groups, bit
    for bit; only the poses in some group are checked."""
    rng = np.random.default_rng(6)
    R, S = _poses(ur10, rng, (300,), spread=1.0)
    S = _noisy(S, rng, 2e-4, 0.05)
    idx = rng.integers(0, 299, size=(40, 16))  # pose 299 in no group
    h, want = shah_groups(R, S, idx, on_degenerate="flag"), shah(R[idx], S[idx], on_degenerate="flag")
    for field in ("X", "Y", "rot_rms_rad", "pos_rms_mm", "degenerate", "n_poses"):
        assert np.array_equal(getattr(h, field), getattr(want, field)), field
    R[299, 0, 3] = np.nan
    assert np.array_equal(shah_groups(R, S, idx, on_degenerate="flag").X, h.X)
    with pytest.raises(DataError, match="non-finite"):
        shah_groups(R, S, np.vstack([idx, np.full((1, 16), 299)]), on_degenerate="flag")


def test_paper_style_local_groups_are_observable(ur10):
    # 16 fiducials around each target: joints changed by [2, -2, ±2, ±3, ±3, ±4] deg (paper Sect. 4.1)
    signs = np.array(np.meshgrid(*[[1, -1]] * 4)).reshape(4, -1).T
    d = np.zeros((16, 6))
    d[:, :2] = np.deg2rad([2, -2])
    d[:, 2:] = signs * np.deg2rad([2, 3, 3, 4])
    q = np.random.default_rng(16).uniform(-2, 2, size=(50, 1, 6)) + d
    R = ur10.fk(q)
    h = shah(R, se3.inv(Y_TRUE) @ R @ X_TRUE)  # raises if any group were judged degenerate
    assert h.X.shape == (50, 4, 4) and not h.degenerate.any()
    assert np.abs(h.X - X_TRUE).max() < 1e-7 and np.abs(h.Y - Y_TRUE).max() < 1e-6


def test_shah_many_groups(ur10):
    """10,000 groups of 16 in one call (its speed: bench/bench_calib.py), each solved exactly."""
    rng = np.random.default_rng(3)
    R, S = _poses(ur10, rng, (10_000, 16))
    h = shah(R, S)
    assert h.X.shape == (10_000, 4, 4) and not h.degenerate.any()
    assert np.abs(h.X - X_TRUE).max() < 1e-8


# ---- OpenCV as a peer ----------------------------------------------------------------------------
# cv2.calibrateRobotWorldHandEye solves  cTw · wTb = cTg · gTb  (A X = Z B), returning wTb ("base2world")
# and cTg ("gripper2cam"). With A_j = R_j ("world2cam"), B_j = S_j ("base2gripper"), it is exactly
# R_j X = Y S_j, so OpenCV's base2world is our X and its gripper2cam our Y. The round trip below checks
# this mapping on exact data before the comparison relies on it.
def _opencv(R: np.ndarray, S: np.ndarray, method: int) -> tuple[np.ndarray, np.ndarray]:
    Rw, tw, Rg, tg = cv2.calibrateRobotWorldHandEye(
        [r[:3, :3] for r in R], [r[:3, 3].reshape(3, 1) for r in R],
        [s[:3, :3] for s in S], [s[:3, 3].reshape(3, 1) for s in S], method=method,
    )
    return se3.make(Rw, tw.ravel()), se3.make(Rg, tg.ravel())


@pytest.mark.parametrize("method", [cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI])
def test_opencv_agrees(ur10, method):
    rng = np.random.default_rng(5)
    R, S = _poses(ur10, rng, (60,))
    Xc, Yc = _opencv(R, S, method)  # round trip on exact data: the mapping is right
    assert se3.relative_angle(Xc, X_TRUE) < 1e-9 and se3.relative_angle(Yc, Y_TRUE) < 1e-9
    h = shah(R, S)
    assert se3.relative_angle(h.X, Xc) < 1e-9 and se3.relative_angle(h.Y, Yc) < 1e-9
    assert np.abs(h.X[:3, 3] - Xc[:3, 3]).max() < 1e-6 and np.abs(h.Y[:3, 3] - Yc[:3, 3]).max() < 1e-6
    Sn = _noisy(S, rng, 2e-4, 0.05)
    Xc, Yc = _opencv(R, Sn, method)
    h = shah(R, Sn)
    # Shah is the same estimator as ours (agrees to round-off); Li's is a different one (agrees closely)
    tol = 1e-9 if method == cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH else 5e-5
    assert se3.relative_angle(h.X, Xc) < tol and se3.relative_angle(h.Y, Yc) < tol
    assert np.abs(h.X[:3, 3] - Xc[:3, 3]).max() < 0.05


def test_opencv_agrees_at_benchmark_size(ur10):
    """800 noisy poses, the size bench/bench_calib.py times us against OpenCV at: the same answer."""
    rng = np.random.default_rng(6)
    R, S = _poses(ur10, rng, (800,))
    S = _noisy(S, rng, 2e-4, 0.05)
    Xc, Yc = _opencv(R, S, cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    h = shah(R, S)
    assert se3.relative_angle(h.X, Xc) < 1e-9 and se3.relative_angle(h.Y, Yc) < 1e-9
    assert np.abs(h.X[:3, 3] - Xc[:3, 3]).max() < 1e-6 and np.abs(h.Y[:3, 3] - Yc[:3, 3]).max() < 1e-6
    assert se3.relative_angle(h.X, X_TRUE) < 1e-4 and np.abs(h.X[:3, 3] - X_TRUE[:3, 3]).max() < 0.05


# ---- degeneracy ----------------------------------------------------------------------------------
def test_fewer_than_three_poses(ur10):
    R, S = _poses(ur10, np.random.default_rng(7), (5,))
    with pytest.raises(DegenerateCalibration, match="only 2 poses"):
        shah(R[:2], S[:2])
    with pytest.raises(DegenerateCalibration, match="only 2 poses"):
        shah(R, S, weights=[1, 0, 0, 1, 0])


def test_rotations_about_one_axis_name_the_axis(ur10):
    rng = np.random.default_rng(8)
    q = np.tile(rng.uniform(-1, 1, size=6), (12, 1))
    q[:, 5] = np.linspace(-2, 2, 12)  # only the last joint turns
    R = ur10.fk(q)
    S = se3.inv(Y_TRUE) @ R @ X_TRUE
    axis = ur10.placements[-1][:3, :3].T @ ur10.axes[-1]  # wrist 3 axis in the flange frame
    with pytest.raises(DegenerateCalibration, match="share one axis") as err:
        shah(R, S)
    assert abs(err.value.direction @ axis) > 0.9999
    assert "not observable" in str(err.value) and "flange frame" in str(err.value)
    # with the axis-spread test switched off, the rank test of the translation system still catches it
    with pytest.raises(DegenerateCalibration, match="rank deficient") as err:
        shah(R, S, min_axis_spread_deg=0.0)
    assert abs(err.value.direction @ axis) > 0.9999
    flagged = shah(R, S, min_axis_spread_deg=0.0, on_degenerate="flag")
    assert flagged.degenerate and abs(flagged.X[:3, 3] @ axis) < 1e-6  # no made-up offset along it
    # near-identical rotations: nothing observable
    q2 = np.tile(rng.uniform(-1, 1, size=6), (8, 1)) + rng.normal(scale=1e-4, size=(8, 6))
    R2 = ur10.fk(q2)
    with pytest.raises(DegenerateCalibration, match="nearly identical"):
        shah(R2, se3.inv(Y_TRUE) @ R2 @ X_TRUE)
    r = refine(R2, se3.inv(Y_TRUE) @ R2 @ X_TRUE, X_TRUE, Y_TRUE)  # the refinement says the same
    assert r.degenerate and "nearly identical" in r.reasons[0]


def test_flag_mode_marks_only_the_bad_group_and_raise_names_it(ur10):
    rng = np.random.default_rng(9)
    R, S = _poses(ur10, rng, (3, 10))
    R[1] = R[1, :1]  # group 1: one rotation repeated
    S[1] = se3.inv(Y_TRUE) @ R[1] @ X_TRUE
    h = shah(R, S, on_degenerate="flag")
    assert list(h.degenerate) == [False, True, False]
    assert h.reasons[0] == "" and "nearly identical" in h.reasons[1]
    assert np.abs(h.X[[0, 2]] - X_TRUE).max() < 1e-9
    with pytest.raises(DegenerateCalibration, match="problem 1"):
        shah(R, S)


def _series_d():
    text = DATA.read_text().replace(",", ".").splitlines()
    head = text[0].split(";")
    rows = np.array([[float(v) for v in line.split(";")] for line in text[1:] if line.strip()])
    col = {name: i for i, name in enumerate(head)}
    q = rows[:, [col[c] for c in UR_JOINTS]]
    p = rows[:, [col[f"measurement_{c}"] for c in "xyz"]]
    e = rows[:, [col[f"measurement_r{c}"] for c in "xyz"]]
    return q, se3.make(Rotation.from_euler("XYZ", e, degrees=True).as_matrix(), p)


def test_series_d_degeneracy_is_reported_not_hidden(ur10):
    q, S = _series_d()
    R = ur10.fk(q)
    assert len(R) == 632
    with pytest.raises(DegenerateCalibration, match="share one axis") as err:
        shah(R, S)
    assert abs(err.value.direction[2]) > 0.999  # the tool axis (flange z)
    # what a plain solver does: a fine-looking orientation residual, the tool hundreds of metres away
    plain = shah(R, S, min_axis_spread_deg=0.0)
    assert not plain.degenerate and np.rad2deg(plain.rot_rms_rad) < 0.2
    assert np.linalg.norm(plain.X[:3, 3]) > 100_000
    flagged = shah(R, S, on_degenerate="flag")
    assert flagged.degenerate and np.linalg.norm(flagged.X[:3, 3]) < 1000
    # the joint refinement fixes the rotation from positions, holds the tool length and says so
    r = refine(R, S, flagged.X, flagged.Y)
    assert "not observable" in r.reasons[0] and r.degenerate
    assert r.pos_rms_mm < 2.0 and np.rad2deg(r.rot_rms_rad) < 0.2
    a = err.value.direction
    assert abs(r.X[:3, 3] @ a - flagged.X[:3, 3] @ a) < 1e-9 and abs(r.X[:3, 3] @ a) < 1e-6
    # with a prior tool length, that value is kept instead
    prior = se3.make(np.eye(3), [0.0, 0.0, 340.0])
    rp = refine(R, S, flagged.X, flagged.Y, prior=(prior, np.eye(4)))
    assert abs(rp.X[:3, 3] @ a - 340.0 * a[2]) < 1e-9 and rp.pos_rms_mm < 2.0 and "prior" in rp.reasons[0]


# ---- refinement -----------------------------------------------------------------------------------
def _start(X, Y, rng):
    dX = se3.from_rotvec(rng.normal(scale=0.02, size=3), rng.normal(scale=5.0, size=3))
    dY = se3.from_rotvec(rng.normal(scale=0.02, size=3), rng.normal(scale=20.0, size=3))
    return dX @ X, dY @ Y


def test_refine_6dof_from_perturbed_start(ur10):
    rng = np.random.default_rng(10)
    R, S = _poses(ur10, rng, (200,))
    X0, Y0 = _start(X_TRUE, Y_TRUE, rng)
    h = refine(R, S, X0, Y0)
    assert np.abs(h.X - X_TRUE).max() < 1e-7 and np.abs(h.Y - Y_TRUE).max() < 1e-6
    assert isinstance(h, HandEye) and h.reasons == [""] and h.pos_rms_mm < 1e-6
    Sn = _noisy(S, rng, 1e-4, 0.05)
    hn = refine(R, Sn, X0, Y0)
    ex, tx, ey, ty = _errors(hn.X, hn.Y)
    assert ex < 1e-4 and ey < 1e-4 and tx < 0.5 and ty < 0.5


def test_refine_on_smr_points(ur10):
    rng = np.random.default_rng(11)
    plate = PlateGeometry.from_nominal(
        np.array([[0.0, 0, 0], [110, 0, 0], [30, 80, 0]]), tool_mm=[0.0, 0.0, 40.0]
    )
    R, S_tool = _poses(ur10, rng, (300,))
    # S_true is the tool-point frame; the plate frame is S_tool @ Trans(-tool)
    S_plate = S_tool @ se3.make(np.eye(3), -plate.tool_mm)
    P = se3.apply(S_plate[:, None], plate.points_mm)
    S, _ = register(plate, P)
    assert np.abs(S - S_tool).max() < 1e-8
    X0, Y0 = _start(X_TRUE, Y_TRUE, rng)
    h = refine(R, S, X0, Y0, smr_mm=P, plate=plate)
    assert np.abs(h.X - X_TRUE).max() < 1e-7 and np.abs(h.Y - Y_TRUE).max() < 1e-6
    assert h.method.startswith("refine-points")
    Pn = P + rng.normal(scale=0.02, size=P.shape)
    hn = refine(R, register(plate, Pn)[0], X0, Y0, smr_mm=Pn, plate=plate)
    ex, tx, ey, ty = _errors(hn.X, hn.Y)
    assert ex < 5e-5 and tx < 0.1 and ey < 5e-5 and ty < 0.2


def test_refine_robust_loss_resists_outliers(ur10):
    rng = np.random.default_rng(12)
    R, S = _poses(ur10, rng, (300,))
    S = _noisy(S, rng, 5e-5, 0.02)
    bad = rng.choice(300, size=15, replace=False)  # 5 % of poses mis-measured by ~10 mm
    S[bad, :3, 3] += rng.normal(scale=10.0, size=(15, 3))
    X0, Y0 = shah(R, S).X, shah(R, S).Y
    plain = refine(R, S, X0, Y0)
    robust = refine(R, S, X0, Y0, loss="soft_l1", f_scale=0.1)
    _, tx_plain, _, ty_plain = _errors(plain.X, plain.Y)
    _, tx_rob, _, ty_rob = _errors(robust.X, robust.Y)
    assert tx_rob < 0.05 and ty_rob < 0.1
    assert tx_rob < tx_plain / 3 and ty_rob < ty_plain / 3


# ---- residuals and inputs -------------------------------------------------------------------------
def test_residuals_of_eq4(ur10):
    R, S = _poses(ur10, np.random.default_rng(13), (20,))
    eta, p = residuals(R, S, X_TRUE, Y_TRUE)
    assert eta.shape == (20,) and eta.max() < 1e-12 and p.max() < 1e-9
    d = np.array([0.3, -0.4, 1.2])
    eta, p = residuals(R, S, X_TRUE @ se3.from_rotvec(np.array([0.0, 0.0, 0.01])), Y_TRUE)
    assert np.allclose(eta, 0.01, atol=1e-12)
    eta, p = residuals(R, S, X_TRUE @ se3.make(np.eye(3), d), Y_TRUE)  # tool moved by |d| in its own frame
    assert np.allclose(p, np.linalg.norm(d)) and eta.max() < 1e-12
    # batched X, Y broadcast over groups
    eta2, p2 = residuals(np.stack([R, R]), np.stack([S, S]), np.stack([X_TRUE] * 2), np.stack([Y_TRUE] * 2))
    assert eta2.shape == (2, 20) and p2.max() < 1e-9


def test_rotation_spread_of_random_and_single_axis_sets(ur10):
    R, _ = _poses(ur10, np.random.default_rng(14), (50,))
    rms, spread, _ = rotation_spread(R)
    assert rms > 0.5 and np.rad2deg(spread) > 20
    Rz = se3.exp_so3(np.outer(np.linspace(-1, 1, 9), [0.0, 0.0, 1.0]))
    _, spread, axis = rotation_spread(Rz)
    assert spread < 1e-9 and np.allclose(axis, [0, 0, 1])


def test_bad_inputs_are_clear_errors(ur10):
    R, S = _poses(ur10, np.random.default_rng(15), (5,))
    with pytest.raises(ValueError, match="R and S must both be"):
        shah(R, S[:4])
    with pytest.raises(ValueError, match="weights must be"):
        shah(R, S, weights=[1, 1])
    with pytest.raises(ValueError, match="on_degenerate"):
        shah(R, S, on_degenerate="ignore")
    with pytest.raises(ValueError, match="both smr_mm and plate"):
        refine(R, S, X_TRUE, Y_TRUE, smr_mm=np.zeros((5, 3, 3)))


def test_values_near_the_float_range_are_refused_not_solved() -> None:
    """1e308 mm passes a finiteness check, and LAPACK may never return on it: refused up front."""
    rng = np.random.default_rng(5)
    R = se3.from_rotvec(rng.normal(size=(10, 3)), rng.uniform(-900, 900, (10, 3)))
    S = R.copy()
    S[3, 0, 3] = 1e308
    with pytest.raises(ValueError, match="implausible transforms"):
        shah(R, S)
    with pytest.raises(ValueError, match="implausible transforms"):
        refine(R, S, np.eye(4), np.eye(4))
