"""Synthetic campaigns: the paper's fiducial pattern, exact truth, a sane measurement model."""

from __future__ import annotations

import numpy as np
import pytest

from calib import plan, se3, synthetic
from calib.kinematics import RobotModel


@pytest.fixture(scope="module")
def ur10() -> RobotModel:
    return RobotModel.load("ur10")


@pytest.fixture(scope="module")
def kuka() -> RobotModel:
    return RobotModel.load("kuka-lwr4p")


def test_paper_fiducial_pattern_six_joints() -> None:
    d = np.degrees(plan.fiducial_offsets(6, 16))
    assert d.shape == (16, 6)
    assert len({tuple(r) for r in d.round(9)}) == 16  # every sign combination once
    assert np.allclose(d[:, 0], 2.0) and np.allclose(d[:, 1], -2.0)
    assert np.allclose(np.abs(d), [2, 2, 2, 3, 3, 4])
    assert np.allclose(np.abs(d).sum(axis=1), 16.0)  # Delta theta_k = 16 deg (paper, Sect. 4.3)


def test_fiducial_pattern_seven_joints_keeps_joint3_fixed() -> None:
    d = np.degrees(plan.fiducial_offsets(7, 16, fixed_joints=(2,)))
    assert np.all(d[:, 2] == 0.0)
    assert np.allclose(np.abs(d[:, [0, 1, 3, 4, 5, 6]]), [2, 2, 2, 3, 3, 4])


def test_fiducial_pattern_rejects_bad_requests() -> None:
    with pytest.raises(ValueError, match="sign patterns"):
        plan.fiducial_offsets(6, 17)
    with pytest.raises(ValueError, match="deltas_deg needs 6"):
        plan.fiducial_offsets(6, 16, deltas_deg=(1, 2, 3))


@pytest.mark.parametrize("name", ["ur10", "kuka-lwr4p"])
def test_exact_campaign_matches_truth(name: str) -> None:
    model = RobotModel.load(name)
    c = synthetic.make_campaign(model, n_targets=8, seed=4, errors=False, noise_mm=0.0)
    P = c.poses
    assert len(P) == 8 * 17 and P.smr_mm is not None
    assert np.array_equal(P.target, np.repeat(np.arange(8), 17))
    assert np.array_equal(P.fiducial, np.tile(np.arange(17), 8))
    # no errors, no noise: S_j = Y^-1 FK(q_j) X exactly, and the SMRs are the holders carried by the flange
    S = se3.inv(c.truth.Y) @ model.fk(P.q_rad) @ c.truth.X
    assert np.abs(S - P.S).max() < 1e-9
    smr = se3.apply((se3.inv(c.truth.Y) @ model.fk(P.q_rad))[:, None], c.holders_flange_mm)
    assert np.abs(smr - P.smr_mm).max() < 1e-9
    assert np.all(model.within_limits(P.q_rad))
    if name == "kuka-lwr4p":
        assert np.all(P.q_rad[:, 2] == 0.0)


def test_noisy_campaign_is_paper_like(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=30, seed=2, noise_mm=0.025)
    P = c.poses
    # inter-SMR distances: spread of a difference of two noisy points, sqrt(2) * 0.025 mm
    d = np.linalg.norm(P.smr_mm[:, 0] - P.smr_mm[:, 1], axis=-1)
    assert 0.025 < d.std() < 0.045
    # holders 60-100 mm apart
    h = c.holders_flange_mm
    sep = [np.linalg.norm(h[i] - h[j]) for i, j in ((0, 1), (1, 2), (0, 2))]
    assert all(60 <= s <= 100 for s in sep)
    # the plate faces the tracker at every target
    T = c.truth.flange(P.q_rad)
    centre = se3.apply(T, h.mean(axis=0))
    sight = c.truth.Y[:3, 3] - centre
    cosang = np.einsum("ij,ij->i", T[:, :3, 2], sight) / np.linalg.norm(sight, axis=1)
    assert np.all(cosang[P.is_target_pose] > np.cos(np.radians(62.0)))  # sampled at 60 on the nominal
    # hidden errors are of the paper's order: mm-level disagreement between nominal and true robot
    dp = np.linalg.norm(T[:, :3, 3] - ur10.fk(P.q_rad)[:, :3, 3], axis=-1)
    assert 0.2 < np.median(dp) < 20.0


def test_gravity_deflection_follows_the_lever_arm(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=2, seed=0)
    up = np.radians([0.0, -90.0, 0.0, -90.0, 0.0, 0.0])  # UR arm pointing straight up
    out = np.radians([0.0, 0.0, 0.0, -90.0, 0.0, 0.0])  # arm stretched horizontally
    d_up, d_out = np.abs(c.truth.deflection(np.stack([up, out])))
    assert d_out[1] > 20 * d_up[1]  # the shoulder carries the whole arm only when horizontal
    # magnitude: c * sum m g r with 4 kg per link along ~1.2 m -> a few hundredths of a degree
    assert 0.01 < np.degrees(d_out[1]) < 0.2


def test_dense_and_seed_reproducibility(kuka: RobotModel) -> None:
    a = synthetic.make_dense(kuka, 200, seed=5)
    b = synthetic.make_dense(kuka, 200, seed=5)
    assert not a.poses.has_targets and len(a.poses) == 200
    assert np.array_equal(a.poses.S, b.poses.S)
    c = synthetic.make_dense(kuka, 200, seed=6)
    assert not np.array_equal(a.poses.q_rad, c.poses.q_rad)
