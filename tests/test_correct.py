"""Correction (Fig. 1, modified cycle) checked on the simulated TRUE robot, plus the IK it relies on."""

from __future__ import annotations

import numpy as np
import pytest

from calib import calibrate, correct, se3, synthetic
from calib.kinematics import RobotModel


@pytest.fixture(scope="module")
def cell():
    model = RobotModel.load("ur10")
    c = synthetic.make_campaign(model, n_targets=30, seed=3)
    tab = calibrate.build_table(c.poses, model, c.plate)
    return c, model, tab


def _reached_error(c: synthetic.Campaign, q: np.ndarray, T_S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the TRUE robot puts the end effector at joints q, compared with the commanded T_S."""
    reached = se3.inv(c.truth.Y) @ c.truth.flange(q) @ c.truth.X
    pos = np.linalg.norm(reached[..., :3, 3] - T_S[..., :3, 3], axis=-1)
    return pos, se3.relative_angle(reached[..., :3, :3], T_S[..., :3, :3])


@pytest.mark.parametrize("choice", ["joint", "cartesian"])
def test_local_correction_lands_the_true_robot_closer(cell, choice: str) -> None:
    c, model, tab = cell
    ti = np.flatnonzero(c.poses.is_target_pose)
    # commanded poses: where the targets truly are, nudged a little (not the measured poses themselves)
    T_S = c.truth.sensor_pose(c.poses.q_rad[ti] + np.radians(0.3))
    cr = correct.correct(tab, T_S, model, choice=choice)
    assert cr.ik_ok.all() and cr.in_domain.mean() > 0.9
    assert np.mean(cr.entry == np.arange(len(ti))) > 0.9  # each target's own entry
    p_loc, a_loc = _reached_error(c, cr.q_rad, T_S)
    q_glob, ok = model.ik(tab.Y0 @ T_S @ se3.inv(tab.X0), c.poses.q_rad[ti])
    assert ok.all()
    p_glob, a_glob = _reached_error(c, q_glob, T_S)
    assert np.median(p_glob) > 4 * np.median(p_loc) and np.median(a_glob) > 4 * np.median(a_loc)
    assert np.median(p_loc) < 0.5  # mm, paper: 0.221 mm


def test_ik_stays_in_the_entrys_configuration(cell) -> None:
    c, model, tab = cell
    ti = np.flatnonzero(c.poses.is_target_pose)
    cr = correct.correct(tab, c.poses.S[ti], model, choice="cartesian")
    dq = np.abs(cr.q_rad - tab.q_centre_rad[cr.entry])
    assert np.degrees(dq).max() < 1.0  # same branch: no 2*pi wraps nor elbow/wrist flips
    T = model.fk(cr.q_rad)
    assert np.abs(T - cr.T_R).max() < 1e-5


def test_without_ik_the_transform_is_the_entrys(cell) -> None:
    c, model, tab = cell
    T_S = c.poses.S[c.poses.is_target_pose][:4]
    cr = correct.correct(tab, T_S, model, choice="cartesian", ik=False)
    expect = tab.Y[cr.entry] @ T_S @ np.linalg.inv(tab.X[cr.entry])
    assert np.abs(cr.T_R - expect).max() < 1e-9
    assert np.isnan(cr.q_rad).all() and not cr.ik_ok.any()
    one = correct.correct(tab, T_S[2], model, choice="cartesian", ik=False)  # single-pose fast path
    assert one.T_R.shape == (4, 4) and int(one.entry) == cr.entry[2]
    assert np.abs(one.T_R - cr.T_R[2]).max() < 1e-12


def test_out_of_domain_uses_global_and_flags(cell) -> None:
    c, model, tab = cell
    far = c.poses.S[0].copy()
    far[:3, 3] += [0.0, 0.0, 3000.0]  # 3 m above the work volume
    for choice in ("cartesian", "joint"):
        cr = correct.correct(tab, far[None], model, choice=choice, ik=False)
        assert cr.entry[0] == -1 and not cr.in_domain[0]
        assert np.abs(cr.T_R[0] - tab.Y0 @ far @ np.linalg.inv(tab.X0)).max() < 1e-9
        assert any("outside every entry's domain" in w for w in cr.warnings)


def test_batched_shapes_and_validation(cell) -> None:
    c, model, tab = cell
    T_S = c.poses.S[:6].reshape(2, 3, 4, 4)
    cr = correct.correct(tab, T_S, model, choice="joint")
    assert cr.T_R.shape == (2, 3, 4, 4) and cr.q_rad.shape == (2, 3, 6)
    assert cr.entry.shape == cr.in_domain.shape == cr.ik_ok.shape == (2, 3)
    with pytest.raises(ValueError, match="unknown entry choice"):
        correct.correct(tab, T_S, model, choice="nearest")
    with pytest.raises(ValueError, match="transforms"):
        correct.correct(tab, np.eye(3), model)
    with pytest.raises(ValueError, match="built for robot"):
        correct.correct(tab, T_S, RobotModel.load("ur10e"))


def test_ik_single_and_batched_paths_agree(cell) -> None:
    c, model, _ = cell
    rng = np.random.default_rng(0)
    q = c.poses.q_rad[::25]  # away from singularities
    seed = q + np.radians(rng.uniform(-5, 5, q.shape))
    qb, okb = model.ik(model.fk(q), seed)
    assert okb.all() and np.abs(qb - q).max() < 1e-8
    for i in range(3):
        qs, oks = model.ik(model.fk(q[i]), seed[i])
        assert oks and np.abs(qs - qb[i]).max() < 1e-10


def test_100000_poses_at_once_equal_one_by_one(cell) -> None:
    """The batch path (its speed: bench/bench_calib.py) gives each pose what correcting it alone gives."""
    c, model, tab = cell
    T_S = np.repeat(c.poses.S, 200, axis=0)[:100_000]
    cr = correct.correct(tab, T_S, model, choice="cartesian", ik=False)
    assert cr.T_R.shape == (100_000, 4, 4)
    each = correct.correct(tab, c.poses.S[:500], model, choice="cartesian", ik=False)
    assert np.abs(cr.T_R - np.repeat(each.T_R, 200, axis=0)).max() < 1e-9
    for i in (0, 123, 499):
        one = correct.correct(tab, c.poses.S[i], model, choice="cartesian", ik=False)
        assert np.abs(one.T_R - cr.T_R[200 * i]).max() < 1e-9


def test_fast_kinematics_equal_the_plain_chain_product(cell) -> None:
    """The optimised joint_frames/jacobian (used by IK) against T = M_0 Rot_0 M_1 ... written out."""
    _, model, _ = cell
    true = model.perturbed(np.full(6, 0.01), np.full((7, 6), 0.01))
    rng = np.random.default_rng(2)
    q = rng.uniform(-3, 3, (5, 6))
    for m in (model, true):
        qq = q
        for i in range(5):
            T = np.eye(4)
            for j in range(6):
                T = T @ m.placements[j] @ se3.make(se3.exp_so3(m.axes[j] * qq[i, j]), np.zeros(3))
            T = T @ m.placements[6]
            assert np.abs(m.fk(q[i]) - T).max() < 1e-9 and np.abs(m.fk(q)[i] - T).max() < 1e-9
        # Jacobian columns against central differences of the flange position
        _, J = m.jacobian(q[0])
        h = 1e-6
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            dp = (m.fk(q[0] + dq)[:3, 3] - m.fk(q[0] - dq)[:3, 3]) / (2 * h)
            assert np.allclose(J[:3, j], dp, atol=1e-4)


def test_failed_global_ik_is_never_placed_in_a_joint_domain(cell) -> None:
    """Unconverged stage-1 joints must not pick an entry: even a domain covering every joint angle is
    not chosen for an unreachable pose; the global calibration is used and the pose is flagged."""
    import dataclasses

    c, model, tab = cell
    wide = dataclasses.replace(tab, domain_lo_rad=np.full_like(tab.domain_lo_rad, -np.inf),
                               domain_hi_rad=np.full_like(tab.domain_hi_rad, np.inf))
    far = c.poses.S[0].copy()
    far[:3, 3] += [0.0, 0.0, 5000.0]  # 5 m above the robot: no joints reach it
    reach = c.poses.S[c.poses.is_target_pose][:2]
    T_S = np.concatenate([far[None], reach])
    for ik in (False, True):
        cr = correct.correct(wide, T_S, model, choice="joint", ik=ik)
        assert cr.entry[0] == -1 and not cr.in_domain[0] and not cr.ik_ok[0]
        assert np.abs(cr.T_R[0] - tab.Y0 @ far @ np.linalg.inv(tab.X0)).max() < 1e-9
        assert cr.in_domain[1:].all() and (cr.ik_ok[1:].all() if ik else True)
        assert any("IK with the global calibration failed" in w for w in cr.warnings)
        one = correct.correct(wide, far, model, choice="joint", ik=ik)  # single-pose fast path
        assert int(one.entry) == -1 and not one.in_domain and not one.ik_ok
        if ik:
            assert any("did not converge" in w for w in one.warnings)


def test_shipped_urdfs_equal_their_dh_tables() -> None:
    """Built-in models against the published DH parameters they were generated from, and the UR10's
    documented zero pose (x = a2 + a3, y = -(d4 + d6), z = d1 - d5)."""
    from calib.dh import MODELS, dh_fk

    rng = np.random.default_rng(7)
    for name, dh in MODELS.items():
        model = RobotModel.load(name)
        q = rng.uniform(-np.pi, np.pi, (20, model.n_joints))
        T, T_dh = model.fk(q), dh_fk(dh, q)  # the URDF text rounds to ~1e-7 mm
        assert np.abs(T[:, :3, :3] - T_dh[:, :3, :3]).max() < 1e-9, name
        assert np.abs(T[:, :3, 3] - T_dh[:, :3, 3]).max() < 1e-6, name
    T0 = RobotModel.load("ur10").fk(np.zeros(6))
    assert np.allclose(T0[:3, 3], [-612.0 - 572.3, -(163.941 + 92.2), 127.3 - 115.7], atol=1e-9)


def test_garbled_commanded_poses_are_one_line_errors(cell) -> None:
    _, model, tab = cell
    good = np.tile(tab.S_target[:1], (3, 1, 1))
    for bad, message in ((np.nan, "pose 1 contains non-finite"), (1.1, "pose 1 is not a rigid transform")):
        T = good.copy()
        T[1, 0, 0] = bad
        for choice in ("joint", "cartesian"):
            with pytest.raises(ValueError, match=message):
                correct.correct(tab, T, model, choice=choice, ik=False)
            with pytest.raises(ValueError, match=message.replace("pose 1", "pose 0")):
                correct.correct(tab, T[1], model, choice=choice, ik=False)  # single-pose fast path
    T = good[0].copy()
    T[3, 0] = 0.5  # not a homogeneous transform
    with pytest.raises(ValueError, match="last row must be 0 0 0 1"):
        correct.correct(tab, T, model)
