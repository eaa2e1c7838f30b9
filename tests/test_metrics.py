"""The paper's metrics against explicit loops over the equations and against simulated truth."""

from __future__ import annotations

import numpy as np
import pytest

from calib import calibrate, dataset, evaluation, metrics, rotations, se3, synthetic
from calib.kinematics import RobotModel


@pytest.fixture(scope="module")
def ur10() -> RobotModel:
    return RobotModel.load("ur10")


@pytest.fixture(scope="module")
def campaign(ur10: RobotModel) -> synthetic.Campaign:
    return synthetic.make_campaign(ur10, n_targets=12, seed=11)


def _angle(R: np.ndarray) -> float:
    """Eq. 7 in double precision, one matrix at a time (reference)."""
    return float(se3.rotation_angle(R))


def test_quat_angle_is_exact_for_tiny_and_large_angles() -> None:
    rng = np.random.default_rng(0)
    for scale in (1e-9, 1e-5, 1e-2, 1.0, 3.0):
        rv = rng.normal(size=(50, 3))
        rv = rv / np.linalg.norm(rv, axis=1, keepdims=True) * scale
        Ra = se3.from_rotvec(rng.normal(size=(50, 3)))[:, :3, :3]
        Rb = se3.exp_so3(rv) @ Ra
        got = rotations.quat_angle(rotations.quaternions(Ra), rotations.quaternions(Rb))
        assert np.allclose(got, scale, rtol=1e-6, atol=1e-15)


def test_group_betas_are_quat_angles_bit_for_bit() -> None:
    """beta_groups works on quaternion components: the same values as quat_angle, to the last bit, on
    either side of the sign choice (q and -q are one rotation)."""
    rng = np.random.default_rng(7)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[::3] *= -1.0
    qS = rotations.quaternions(se3.from_rotvec(rng.normal(scale=0.01, size=(200, 3))))
    centre, members = rng.integers(0, 200, 40), rng.integers(0, 200, (40, 16))
    b = metrics.beta_groups(q, qS, centre, members, np.ones((40, 16)))
    want = rotations.quat_angle(qS[centre][:, None], qS[members]) - rotations.quat_angle(
        q[centre][:, None], q[members])
    assert np.array_equal(b, want)


def test_beta_all_pairs_equals_double_loop(campaign: synthetic.Campaign, ur10: RobotModel) -> None:
    P = campaign.poses.subset(np.arange(20))
    R = ur10.fk(P.q_rad)
    ref = []
    for i in range(20):
        for j in range(i + 1, 20):
            omega = _angle(R[i, :3, :3] @ R[j, :3, :3].T)  # Eq. 5a
            phi = _angle(P.S[i, :3, :3] @ P.S[j, :3, :3].T)  # Eq. 5b
            ref.append(phi - omega)  # Eq. 5c
    got = metrics.beta_all_pairs(R, P.S)
    assert got.shape == (190,) and np.allclose(got, ref, atol=1e-12)
    # blocks that split rows anywhere give the same pairs in the same order
    assert np.allclose(metrics.beta_all_pairs(R, P.S, block_pairs=7), ref, atol=1e-12)


def test_target_pairs_and_sigma_equal_loops(campaign: synthetic.Campaign, ur10: RobotModel) -> None:
    P = campaign.poses
    R = ur10.fk(P.q_rad)
    beta, w, ids = metrics.beta_target_pairs(R, P.S, P)
    ids2, sigma = metrics.sigma_per_target(R, P.S, P)
    assert np.array_equal(ids, ids2) and beta.shape == (12, 16)
    for k, t in enumerate(ids):
        kt = np.flatnonzero((P.target == t) & (P.fiducial == 0))[0]
        js = np.flatnonzero((P.target == t) & (P.fiducial > 0))
        ref = [_angle(P.S[kt, :3, :3] @ P.S[j, :3, :3].T) - _angle(R[kt, :3, :3] @ R[j, :3, :3].T)
               for j in js]
        assert np.allclose(beta[k], ref, atol=1e-12)
        assert np.isclose(sigma[k], np.std(ref, ddof=1), atol=1e-12)


def test_target_errors_and_deviations_equal_the_equations(campaign: synthetic.Campaign,
                                                          ur10: RobotModel) -> None:
    P = campaign.poses
    R = ur10.fk(P.q_rad)
    g = calibrate.global_calibration(R, P.S, P.fiducial > 0)
    loc = calibrate.local_calibrations(R, P.S, P)
    ti = loc.target_index
    eg, pg = metrics.target_errors(R[ti], P.S[ti], g.X, g.Y)
    el, pl = metrics.target_errors(R[ti], P.S[ti], loc.he.X, loc.he.Y)
    dev = metrics.deviations(loc.he.X, loc.he.Y, g.X, g.Y)
    for k, j in enumerate(ti):
        for X, Y, eta, p in ((g.X, g.Y, eg[k], pg[k]), (loc.he.X[k], loc.he.Y[k], el[k], pl[k])):
            Rk, Sk = R[j], P.S[j]
            ang = _angle(Y[:3, :3] @ Sk[:3, :3] @ np.linalg.inv(Rk[:3, :3] @ X[:3, :3]))  # Eq. 4a
            pos = np.linalg.norm(Rk[:3, :3] @ X[:3, 3] + Rk[:3, 3] - (Y[:3, :3] @ Sk[:3, 3] + Y[:3, 3]))  # 4b
            assert np.isclose(eta, ang, atol=1e-12) and np.isclose(p, pos, atol=1e-9)
        Xk, Yk = loc.he.X[k], loc.he.Y[k]
        assert np.isclose(dev["kappa_X_rad"][k], _angle(Xk[:3, :3] @ g.X[:3, :3].T), atol=1e-12)  # Eq. 9a
        assert np.isclose(dev["kappa_Y_rad"][k], _angle(Yk[:3, :3] @ g.Y[:3, :3].T), atol=1e-12)  # Eq. 9b
        assert np.isclose(dev["dx_mm"][k], np.linalg.norm(Xk[:3, 3] - g.X[:3, 3]))  # Eq. 10a
        assert np.isclose(dev["dy_mm"][k], np.linalg.norm(Yk[:3, 3] - g.Y[:3, 3]))  # Eq. 10b


def test_delta_theta_of_the_paper_pattern_is_16_deg(campaign: synthetic.Campaign) -> None:
    P = campaign.poses
    ids, tgt, members, w = dataset.group_members(P)
    dth = metrics.delta_theta(P.q_rad[tgt], P.q_rad[members], w)
    assert np.allclose(np.degrees(dth), 16.0)


def test_compare_reproduces_the_papers_finding(ur10: RobotModel) -> None:
    cmp = evaluation.compare(synthetic.make_campaign(ur10, n_targets=50, seed=1).poses, ur10)  # paper's size
    d = cmp.to_dict()
    assert d["eta_global_median_deg"] > 5 * d["eta_local_median_deg"]
    assert d["p_global_median_mm"] > 5 * d["p_local_median_mm"]
    assert d["beta_all_pairs_std_deg"] > 3 * d["beta_target_pairs_std_deg"]  # Fig. 8: 0.326 vs 0.044 deg
    assert d["n_pairs_all"] == 800 * 799 // 2
    assert d["rigid_body"] is not None and len(d["targets"]) == 50
    assert d["n_local_worse"] == int(cmp.local_worse.sum())
    assert set(d["flagged_targets"]) == set(cmp.target_ids[cmp.sigma_rad > np.radians(0.04)].tolist())


def test_compare_on_exact_data_has_zero_local_error(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=5, seed=2, errors=False, noise_mm=0.0)
    cmp = evaluation.compare(c.poses, ur10)
    assert cmp.eta_local_rad.max() < 1e-9 and cmp.p_local_mm.max() < 1e-6
    assert cmp.eta_global_rad.max() < 1e-9 and np.all(cmp.sigma_rad < 1e-9)


def test_holdout_evaluation(ur10: RobotModel) -> None:
    d = synthetic.make_dense(ur10, 600, seed=4)
    h = evaluation.holdout_evaluation(d.poses, ur10, H=40, seed=1)
    assert len(h.test_index) == 40 and len(np.unique(h.test_index)) == 40
    # the global calibration is the one of the other 560 poses
    R = ur10.fk(d.poses.q_rad)
    train = np.setdiff1d(np.arange(600), h.test_index)
    g = calibrate.global_calibration(R[train], d.poses.S[train])
    eg, pg = metrics.target_errors(R[h.test_index], d.poses.S[h.test_index], g.X, g.Y)
    assert np.allclose(eg, h.eta_global_rad) and np.allclose(pg, h.p_global_mm)
    out = h.to_dict()
    assert out["p_local_median_mm"] < out["p_global_median_mm"]
    with pytest.raises(ValueError, match="holdout of"):
        evaluation.holdout_evaluation(d.poses, ur10, H=590)


def test_degenerate_local_solves_fall_back_and_are_counted(ur10: RobotModel) -> None:
    """Target 0's fiducials turn only the last joint: its local solve is unobservable, flagged, counted
    in the local medians with the global calibration it falls back to (n_fallback), and the figures over
    the observable targets only are labelled '_observable' (its own row says degenerate)."""
    from calib.dataset import PoseSet

    c = synthetic.make_campaign(ur10, n_targets=6, seed=2)
    P = c.poses
    q = P.q_rad.copy()
    g0 = (P.target == 0) & (P.fiducial > 0)
    q[g0] = q[P.is_target_pose][0]
    q[g0, 5] += np.radians(np.linspace(-8, 8, g0.sum()))
    S = c.truth.sensor_pose(q)
    cmp = evaluation.compare(PoseSet(q, S, P.target, P.fiducial, None, "degenerate-test"), ur10)
    assert cmp.degenerate.tolist() == [True] + [False] * 5
    d = cmp.to_dict()
    ok = ~cmp.degenerate
    eta_fb = np.where(ok, cmp.eta_local_rad, cmp.eta_global_rad)
    p_fb = np.where(ok, cmp.p_local_mm, cmp.p_global_mm)
    assert d["eta_local_median_deg"] == pytest.approx(float(np.median(np.degrees(eta_fb))))
    assert d["p_local_median_mm"] == pytest.approx(float(np.median(p_fb)))
    assert d["n_fallback"] == 1 and d["n_targets"] == 6
    assert d["eta_local_median_observable_deg"] == pytest.approx(
        float(np.median(np.degrees(cmp.eta_local_rad[ok]))))
    assert d["p_local_median_observable_mm"] == pytest.approx(float(np.median(cmp.p_local_mm[ok])))
    # the global on the same observable targets (a mutation of the mask would change it)
    assert d["p_global_median_same_mm"] == pytest.approx(float(np.median(cmp.p_global_mm[ok])))
    assert d["p_global_median_same_mm"] != pytest.approx(d["p_global_median_mm"])
    assert d["n_degenerate"] == 1 and d["degenerate_targets"] == [0] and 0 in d["flagged_targets"]
    assert 0 not in d["local_worse_targets"] and d["targets"][0]["degenerate"]
