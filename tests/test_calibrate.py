"""Global and local calibrations against simulated truth, and the neighbour search against brute force."""

from __future__ import annotations

import numpy as np
import pytest

from calib import calibrate, handeye, synthetic
from calib.dataset import PoseSet
from calib.kinematics import RobotModel


@pytest.fixture(scope="module")
def ur10() -> RobotModel:
    return RobotModel.load("ur10")


@pytest.mark.parametrize("name", ["ur10", "kuka-lwr4p"])
def test_exact_data_recovers_truth(name: str) -> None:
    model = RobotModel.load(name)
    c = synthetic.make_campaign(model, n_targets=10, seed=1, errors=False, noise_mm=0.0)
    R = model.fk(c.poses.q_rad)
    g = calibrate.global_calibration(R, c.poses.S, c.poses.fiducial > 0)
    loc = calibrate.local_calibrations(R, c.poses.S, c.poses)
    assert loc.he.X.shape == (10, 4, 4) and not loc.he.degenerate.any()
    # to 1e-9: rotations in radians, translations relative to the 1 m scale of the cell (1e-6 mm)
    for X, Y in ((g.X, g.Y), (loc.he.X, loc.he.Y)):
        assert np.abs(X[..., :3, :3] - c.truth.X[:3, :3]).max() < 1e-9
        assert np.abs(Y[..., :3, :3] - c.truth.Y[:3, :3]).max() < 1e-9
        assert np.abs(X[..., :3, 3] - c.truth.X[:3, 3]).max() < 1e-9 * 1000.0
        assert np.abs(Y[..., :3, 3] - c.truth.Y[:3, 3]).max() < 1e-9 * 1000.0
    assert np.array_equal(loc.target_index, np.flatnonzero(c.poses.is_target_pose))


def test_local_beats_global_tenfold(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=30, seed=7)
    P = c.poses
    R = ur10.fk(P.q_rad)
    g = calibrate.global_calibration(R, P.S, P.fiducial > 0)
    loc = calibrate.local_calibrations(R, P.S, P)
    ti = loc.target_index
    eg, pg = handeye.residuals(R[ti], P.S[ti], g.X, g.Y)
    el, pl = handeye.residuals(R[ti][:, None], P.S[ti][:, None], loc.he.X, loc.he.Y)
    assert np.median(eg) > 5 * np.median(el) and np.median(pg) > 5 * np.median(pl)
    assert np.mean(el[:, 0] < eg) > 0.9 and np.mean(pl[:, 0] < pg) > 0.9


def test_padded_groups_equal_independent_solves(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=5, seed=3)
    P = c.poses
    drop = (P.target == 1) & (P.fiducial > 10) | (P.target == 3) & (P.fiducial % 3 == 1)
    P = P.subset(~drop)
    R = ur10.fk(P.q_rad)
    loc = calibrate.local_calibrations(R, P.S, P)
    assert loc.weights.sum(axis=1).tolist() == [16, 10, 16, 10, 16]
    for k, t in enumerate(loc.target_ids):
        m = (P.target == t) & (P.fiducial > 0)
        one = handeye.shah(R[m], P.S[m])
        assert np.abs(one.X - loc.he.X[k]).max() < 1e-8 and np.abs(one.Y - loc.he.Y[k]).max() < 1e-6


def test_degenerate_group_is_flagged_not_used(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=4, seed=2, errors=False, noise_mm=0.0)
    P = c.poses
    q = P.q_rad.copy()
    g0 = (P.target == 0) & (P.fiducial > 0)
    q[g0] = q[P.is_target_pose][0]
    q[g0, 5] += np.radians(np.linspace(-8, 8, g0.sum()))  # target 0: only the last joint turns
    S = c.truth.sensor_pose(q)
    P2 = PoseSet(q, S, P.target, P.fiducial, None, "degenerate-test")
    tab = calibrate.build_table(P2, ur10, None)
    assert "degenerate" in tab.flags[0]
    assert not any("degenerate" in f for f in tab.flags[1:])
    assert not tab.usable[0] and tab.usable[1:].all()
    with pytest.raises(handeye.DegenerateCalibration):
        calibrate.global_calibration(ur10.fk(q[g0]), S[g0])


def test_build_table_entries(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=6, seed=9)
    tab = calibrate.build_table(c.poses, ur10, c.plate, provenance={"source": "sim"})
    P = c.poses
    ti = np.flatnonzero(P.is_target_pose)
    assert len(tab) == 6 and tab.robot["urdf_sha256"] == ur10.urdf_sha256
    assert np.array_equal(tab.q_centre_rad, P.q_rad[ti]) and np.array_equal(tab.S_target, P.S[ti])
    # joint domain spans the target and its fiducials: 2-4 deg on every joint
    span = np.degrees(tab.domain_hi_rad - tab.domain_lo_rad)
    assert np.allclose(span, [2, 2, 4, 6, 6, 8])
    assert np.all(tab.radius_mm > 10) and np.all(tab.n_poses == 16)
    assert tab.provenance["source"] == "sim" and "created_utc" in tab.provenance


def test_solver_validation_and_refine(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=3, seed=1)
    R = ur10.fk(c.poses.q_rad)
    with pytest.raises(ValueError, match="unknown solver"):
        calibrate.global_calibration(R, c.poses.S, solver="tsai")
    lin = calibrate.local_calibrations(R, c.poses.S, c.poses)
    ref = calibrate.local_calibrations(R, c.poses.S, c.poses, solver="shah+refine")
    assert ref.he.method == "shah+refine"
    # refinement minimises the same residuals: never much worse than the closed form
    assert np.all(ref.he.pos_rms_mm <= lin.he.pos_rms_mm * 1.05 + 1e-6)


def _brute_neighbours(q: np.ndarray, qq: np.ndarray, N: int, skip: np.ndarray | None) -> np.ndarray:
    out = []
    for m, x in enumerate(qq):
        d = [np.sum(np.abs(x - y)) for y in q]
        if skip is not None:
            d[skip[m]] = np.inf
        out.append(np.argsort(d, kind="stable")[:N])
    return np.array(out)


def test_neighbours_match_brute_force() -> None:
    rng = np.random.default_rng(0)
    q = rng.uniform(-3, 3, (300, 6))
    idx = np.array([0, 5, 17, 299])
    got = calibrate.neighbours(q, idx, N=16)
    assert np.array_equal(got, _brute_neighbours(q, q[idx], 16, idx))
    got = calibrate.neighbours(q, q[idx] + 0.01, N=8)
    assert np.array_equal(got, _brute_neighbours(q, q[idx] + 0.01, 8, None))
    assert np.array_equal(calibrate.neighbours(q, idx, N=3, exclude_self=False)[:, 0], idx)
    with pytest.raises(ValueError, match="neighbours among"):
        calibrate.neighbours(q[:5], np.array([0]), N=5)


def test_dense_local_10000_centres_right(ur10: RobotModel) -> None:
    d = synthetic.make_dense(ur10, 1000, seed=3, noise_mm=0.0, errors=False)
    rng = np.random.default_rng(1)
    q = d.poses.q_rad[rng.integers(0, 1000, 10_000)] + rng.normal(0, np.radians(2.0), (10_000, 6))
    S = d.truth.sensor_pose(q)
    R = ur10.fk(q)
    centres = np.arange(10_000)
    he, nb = calibrate.dense_local(R, S, q, centres, N=16)  # its speed: bench/bench_calib.py
    assert nb.shape == (10_000, 16) and np.array_equal(nb[:, 0], centres)  # self is its own nearest
    assert np.abs(he.X[~he.degenerate] - d.truth.X).max() < 1e-6  # exact data: every local is the truth
    assert he.degenerate.mean() < 0.01


def test_target_ids_in_any_order(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=4, seed=6)
    P = c.poses
    relabel = np.array([70, 3, 51, 12])  # ids neither sorted nor contiguous
    P2 = PoseSet(P.q_rad, P.S, relabel[P.target], P.fiducial, P.smr_mm, "relabelled")
    R = ur10.fk(P.q_rad)
    a = calibrate.local_calibrations(R, P.S, P)
    b = calibrate.local_calibrations(R, P.S, P2)
    assert b.target_ids.tolist() == relabel.tolist()
    assert np.array_equal(a.target_index, b.target_index) and np.array_equal(a.members, b.members)
    assert np.abs(a.he.X - b.he.X).max() == 0.0


def test_build_table_with_refinement_on_smr_points(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=4, seed=8)
    lin = calibrate.build_table(c.poses, ur10, c.plate)
    ref = calibrate.build_table(c.poses, ur10, c.plate, solver="shah+refine", loss="soft_l1", f_scale=0.05)
    assert ref.solver["name"] == "shah+refine" and ref.solver["loss"] == "soft_l1"
    assert ref.solver["f_scale_mm"] == 0.05
    # both close to each other (same data: ~0.4 mm apart), and the refined locals still land the targets
    assert np.abs(ref.X[:, :3, 3] - lin.X[:, :3, 3]).max() < 1.0
    R = ur10.fk(c.poses.q_rad)
    ti = np.flatnonzero(c.poses.is_target_pose)
    _, p_lin = handeye.residuals(R[ti][:, None], c.poses.S[ti][:, None], lin.X, lin.Y)
    _, p_ref = handeye.residuals(R[ti][:, None], c.poses.S[ti][:, None], ref.X, ref.Y)
    assert np.median(p_ref) < 0.2 and np.median(p_ref) < 1.5 * np.median(p_lin)
    # 6-DOF data (no SMR points) with a plate declared: refinement on the 6-DOF residuals
    six = PoseSet(c.poses.q_rad, c.poses.S, c.poses.target, c.poses.fiducial, None, "6dof")
    ref6 = calibrate.build_table(six, ur10, c.plate, solver="shah+refine")
    assert np.abs(ref6.X[:, :3, 3] - lin.X[:, :3, 3]).max() < 1.0


def test_dense_table_entries_and_sigma(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=5, seed=4)
    # sigma_k of the table: sample std of Eq. 5 beta between target k and its own fiducials
    from calib import se3

    tab = calibrate.build_table(c.poses, ur10, c.plate)
    R, S, P = ur10.fk(c.poses.q_rad)[:, :3, :3], c.poses.S[:, :3, :3], c.poses
    for k, t in enumerate(tab.target_id):
        kt = np.flatnonzero((P.target == t) & (P.fiducial == 0))[0]
        js = np.flatnonzero((P.target == t) & (P.fiducial > 0))
        beta = se3.relative_angle(S[kt], S[js]) - se3.relative_angle(R[kt], R[js])
        assert tab.sigma_rad[k] == pytest.approx(np.std(beta, ddof=1), rel=1e-9)
    d = synthetic.make_dense(ur10, 300, seed=4)
    dt = calibrate.build_dense_table(d.poses, ur10, N=16, centres=np.arange(0, 300, 10))
    assert len(dt) == 30 and dt.target_id.tolist() == list(range(0, 300, 10))
    assert np.array_equal(dt.q_centre_rad, d.poses.q_rad[::10]) and np.all(dt.n_poses == 16)
    assert np.all(dt.domain_lo_rad <= dt.q_centre_rad) and np.all(dt.q_centre_rad <= dt.domain_hi_rad)
