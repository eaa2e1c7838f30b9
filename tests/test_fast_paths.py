"""The one-pose fast paths (IK, correction) against the batched code they shortcut, and the one-solve
build of table + comparison against the separate calls."""

from __future__ import annotations

import numpy as np
import pytest

from calib import calibrate, correct, evaluation, se3, synthetic
from calib.kinematics import RobotModel


@pytest.fixture(scope="module")
def cell():
    model = RobotModel.load("kuka-lwr4p")
    c = synthetic.make_campaign(model, n_targets=12, seed=5)
    return c, model, calibrate.build_table(c.poses, model, c.plate)


@pytest.mark.parametrize("name", ["ur10", "kuka-lwr4p"])
def test_single_pose_ik_matches_batched_ik(name: str) -> None:
    rng = np.random.default_rng(1)
    model = RobotModel.load(name)
    true = model.perturbed(rng.normal(0, 1e-3, model.n_joints), rng.normal(0, 1e-3, (model.n_joints + 1, 6)))
    q = rng.uniform(0.8 * model.lower_rad, 0.8 * model.upper_rad, (20, model.n_joints))
    T = true.fk(q)
    seed = q + rng.normal(0, 0.05, q.shape)
    qb, okb = true.ik(T, seed)
    for k in range(len(q)):
        q1, ok1 = true.ik(T[k], seed[k])
        assert ok1.shape == () and bool(ok1) == bool(okb[k])
        assert np.abs(q1 - qb[k]).max() < 1e-8  # same Gauss-Newton iterates up to the linear solver
        fr, T1 = true.joint_frames(q[k])
        frb, Tb = true.joint_frames(q[k : k + 1])
        assert np.abs(fr - frb[0]).max() < 1e-9 and np.abs(T1 - T[k]).max() < 1e-9
    assert okb.all()


@pytest.mark.parametrize("choice,ik", [("joint", True), ("joint", False), ("cartesian", False)])
def test_one_pose_correction_equals_the_batched_one(cell, choice: str, ik: bool) -> None:
    c, model, tab = cell
    rng = np.random.default_rng(2)
    ti = np.flatnonzero(c.poses.is_target_pose)
    # near targets, between them, and far outside every domain (global fallback)
    q = np.concatenate([c.poses.q_rad[ti] + rng.normal(0, 0.02, (len(ti), model.n_joints)),
                        c.poses.q_rad[ti[:4]] + 0.5])
    T_S = se3.inv(tab.Y0) @ model.fk(q) @ tab.X0
    batch = correct.correct(tab, T_S, model, choice=choice, ik=ik)
    assert not batch.in_domain.all() and batch.in_domain.any()
    for k in range(len(T_S)):
        one = correct.correct(tab, T_S[k], model, choice=choice, ik=ik)
        assert int(one.entry) == batch.entry[k] and bool(one.in_domain) == batch.in_domain[k]
        assert np.abs(one.T_R - batch.T_R[k]).max() < 1e-9
        assert bool(one.ik_ok) == batch.ik_ok[k]
        if ik:
            assert np.abs(one.q_rad - batch.q_rad[k]).max() < 1e-8
        else:
            assert np.isnan(one.q_rad).all() and one.q_rad.shape == (model.n_joints,)
        assert (not one.in_domain) == any("outside every entry" in w for w in one.warnings)


def test_build_and_compare_equals_separate_calls(cell) -> None:
    c, model, _ = cell
    tab, cmp = evaluation.build_and_compare(c.poses, model, c.plate, provenance="p")
    ref_tab = calibrate.build_table(c.poses, model, c.plate, provenance="p")
    ref = evaluation.compare(c.poses, model, plate=c.plate)
    fields = ("X0", "Y0", "X", "Y", "S_target", "q_centre_rad", "radius_mm", "domain_lo_rad", "domain_hi_rad")
    for f in fields:
        assert np.array_equal(getattr(tab, f), getattr(ref_tab, f)), f
    assert np.array_equal(tab.sigma_rad, cmp.sigma_rad) and tab.flags == ref_tab.flags
    a, b = cmp.to_dict(), ref.to_dict()
    assert a == b
    # strategy 1 straight from Eq. 5 on rotation matrices (no quaternions): every pair of FIDUCIALS
    R = model.fk(c.poses.q_rad)[:, :3, :3]
    S = c.poses.S[:, :3, :3]
    fid = np.flatnonzero(c.poses.fiducial > 0)
    i, j = np.triu_indices(len(fid), k=1)
    i, j = fid[i], fid[j]
    b1 = se3.relative_angle(S[i], S[j]) - se3.relative_angle(R[i], R[j])  # phi - omega, Eq. 5a-c
    assert cmp.n_pairs_all == len(b1) == 192 * 191 // 2
    assert cmp.beta_all_std_rad == pytest.approx(np.std(b1, ddof=1), rel=1e-9)
    # strategy 2: each target with its own fiducials, over all J pairs
    t = np.flatnonzero(c.poses.is_target_pose)[c.poses.target[fid]]
    b2 = se3.relative_angle(S[t], S[fid]) - se3.relative_angle(R[t], R[fid])
    assert cmp.beta_target_std_rad == pytest.approx(np.std(b2, ddof=1), rel=1e-9)
