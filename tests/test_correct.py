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


# ---- issue 8 §3: the configuration the robot was measured in ---------------------------------------
def test_ik_answers_the_whole_turn_nearest_the_seed_within_the_limits(cell) -> None:
    _, model, _ = cell
    rng = np.random.default_rng(4)
    q = rng.uniform(-2.5, 2.5, (40, 6))
    q[:, 3], q[:, 5] = rng.uniform(0.1, 2.5, 40), rng.uniform(-2.5, -0.1, 40)
    T = model.fk(q)
    # the seed says joint 6 is one turn up, joint 4 one turn down (both inside the UR10's ±360°)
    seed = q + np.array([0, 0, 0, -2 * np.pi, 0, 2 * np.pi]) + np.radians(rng.uniform(-3, 3, q.shape))
    qs, ok = model.ik(T, seed)
    assert ok.mean() > 0.9
    assert np.abs(qs[ok] - (q[ok] + [0, 0, 0, -2 * np.pi, 0, 2 * np.pi])).max() < 1e-6
    one, ok1 = model.ik(T[0], seed[0])
    assert ok1 == ok[0] and np.abs(one - qs[0]).max() < 1e-9
    # a whole-turn equivalent outside the limits is never answered: the one inside is
    near = model.nearest_turn(np.array([0, 0, 0, 0, 0, -0.2]), np.array([0, 0, 0, 0, 0, 9.0]))
    assert np.isclose(near[5], 2 * np.pi - 0.2)  # the whole turn nearest the seed
    near = model.nearest_turn(np.array([0, 0, 0, 0, 0, 0.2]), np.array([0, 0, 0, 0, 0, 9.0]))
    assert np.isclose(near[5], 0.2) and model.within_limits(near)


def test_path_ik_stays_in_the_seeds_configuration(cell) -> None:
    """From a far seed (a whole elbow-up arm 40-60° away), plain Gauss-Newton may land anywhere; the
    path IK answers in the seed's configuration or not at all (never another configuration)."""
    _, model, _ = cell
    rng = np.random.default_rng(5)
    q = np.column_stack([rng.uniform(-1, 1, 60), rng.uniform(-2.0, -1.2, 60), rng.uniform(1.0, 2.0, 60),
                         rng.uniform(-2, -1, 60), rng.uniform(0.6, 2.0, 60), rng.uniform(-1, 1, 60)])
    T = model.fk(q)
    seed = q + np.radians(rng.choice([-1, 1], q.shape) * rng.uniform(20, 30, q.shape))
    qp, okp = model.ik(T, seed, path_steps=8)
    assert okp.mean() > 0.8
    # the same configuration: UR elbow (sign of sin q3) and wrist (sign of sin q5) as the seed's
    for j in (2, 4):
        assert np.all(np.sign(np.sin(qp[okp, j])) == np.sign(np.sin(seed[okp, j])))
    assert np.abs(model.fk(qp[okp]) - T[okp]).max() < 1e-5


def test_known_joints_choose_the_configuration(cell) -> None:
    """The same flange pose in the elbow-down configuration: seeded there (q_seed), correct answers
    there; seeded by the table alone (elbow up), in the table's configuration."""
    c, model, tab = cell
    ti = np.flatnonzero(c.poses.is_target_pose)[:5]
    q_up = c.poses.q_rad[ti]
    T_R = model.fk(q_up)
    # the elbow-flipped solution of the same pose: path IK from a mirrored elbow
    mirror = q_up.copy()
    mirror[:, 2] = -q_up[:, 2]
    q_dn, ok = model.ik(T_R, mirror, path_steps=12)
    assert ok.any()
    T_S = se3.inv(tab.Y0) @ model.fk(q_dn[ok]) @ tab.X0
    cr = correct.correct(tab, T_S, model, q_seed=q_dn[ok])
    assert cr.ik_ok.all() and np.abs(cr.q_rad - q_dn[ok]).max() < np.radians(2)
    blind = correct.correct(tab, T_S, model)
    assert np.all(np.sign(blind.q_rad[blind.ik_ok, 2]) == np.sign(q_up[ok][blind.ik_ok, 2]))


def test_the_joint_domain_margin_is_one_degree(cell) -> None:
    """Stage-1 joints 3° outside an entry's joint domain (and every other) fall back to the global one;
    0.5° outside is still in (the 1° margin)."""
    import dataclasses

    c, model, tab = cell
    k = 3
    q0 = tab.q_centre_rad[k]
    for off_deg, inside in ((3.0, False), (0.5, True)):
        lo = np.full_like(tab.domain_lo_rad, 10.0)
        hi = np.full_like(tab.domain_hi_rad, 10.0)  # no other entry holds anything
        lo[k], hi[k] = q0 - np.radians(10), q0 + np.radians(10)
        hi[k, 1] = q0[1] - np.radians(off_deg)  # q0's joint 2 lies off_deg above the domain
        t = dataclasses.replace(tab, domain_lo_rad=np.minimum(lo, hi), domain_hi_rad=hi)
        T_S = se3.inv(tab.Y0) @ model.fk(q0) @ tab.X0  # the global solution of this pose is q0
        cr = correct.correct(t, T_S[None], model, choice="joint", ik=False)
        assert bool(cr.in_domain[0]) == inside and (cr.entry[0] == k) == inside
        one = correct.correct(t, T_S, model, choice="joint", ik=False)
        assert bool(one.in_domain) == inside
