"""Documented properties that a one-token change of the code would break unnoticed: each test here kills a
mutation that survived the rest of the suite (the η-or-p rule, the exact β of near pairs, first record wins
on resume, degenerate entries never chosen, "arrived" means at rest)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_ur_backend import FakeArm, arm, connected  # noqa: F401 - arm is a fixture

from calib import calibrate, correct, metrics, synthetic
from calib.evaluation import Comparison, Holdout
from calib.kinematics import RobotModel
from collector.campaign.mcap_io import Segment
from collector.campaign.records import Record
from collector.campaign.session import merge
from drivers.base import DriverError


# ---- local worse than global: in η OR in p ------------------------------------------------------------
def test_local_worse_counts_a_target_worse_in_eta_only_or_in_p_only() -> None:
    # target 0: worse in η only; 1: worse in p only; 2: better in both; 3: worse in both
    eg, pg = np.array([1.0, 1.0, 1.0, 1.0]), np.array([1.0, 1.0, 1.0, 1.0])
    el, pl = np.array([2.0, 0.5, 0.5, 2.0]), np.array([0.5, 2.0, 0.5, 2.0])
    z = np.zeros(4)
    c = Comparison(np.arange(4), eg, pg, el, pl, z, z, z, z, z, z, 1.0, 0.0, 0.0, 0, np.zeros(4, bool))
    assert c.local_worse.tolist() == [True, True, False, True]
    assert c.to_dict()["n_local_worse"] == 3
    h = Holdout(np.arange(4), eg, pg, el, pl, z, np.zeros(4, bool)).to_dict()
    assert h["n_local_worse"] == 3


# ---- β of pairs closer than 1°: recomputed exactly, with its sign --------------------------------------
def test_beta_of_pairs_under_one_degree_keeps_its_sign_and_value() -> None:
    rng = np.random.default_rng(4)
    base = Rotation.random(random_state=5)
    axes = rng.normal(size=(6, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    # robot poses 0.1-0.6° apart; the sensor sees each rotation scaled by 1.3 (β > 0) or 0.7 (β < 0)
    angles = np.radians(np.linspace(0.1, 0.6, 6))
    R = np.tile(np.eye(4), (6, 1, 1))
    S = np.tile(np.eye(4), (6, 1, 1))
    scale = np.where(np.arange(6) % 2 == 0, 1.3, 0.7)
    R[:, :3, :3] = (base * Rotation.from_rotvec(axes * angles[:, None])).as_matrix()
    S[:, :3, :3] = (base * Rotation.from_rotvec(axes * (scale * angles)[:, None])).as_matrix()
    got = metrics.beta_all_pairs(R, S)
    i, j = np.triu_indices(6, 1)
    ang = lambda A: np.array([Rotation.from_matrix(A[a, :3, :3].T @ A[b, :3, :3]).magnitude()  # noqa: E731
                              for a, b in zip(i, j, strict=True)])
    expect = ang(S) - ang(R)
    assert np.all(np.degrees(ang(R)) < 1.0)  # every pair takes the exact near-pair path
    assert (expect > 0).any() and (expect < 0).any()
    np.testing.assert_allclose(got, expect, atol=1e-12)


# ---- resume: the first (pose, holder) record wins ---------------------------------------------------
def _smr(pose: int, holder: int, x: float) -> Record:
    return Record("/smr", {"visit": pose, "pose": pose, "holder": holder, "point_mm": [x, 0.0, 0.0],
                           "std_mm": [0.0, 0.0, 0.0], "n_samples": 1, "faults": [], "q_cmd_deg": [],
                           "q_act_deg": []})


def test_on_resume_the_first_record_of_a_pose_and_holder_wins() -> None:
    first = Segment(Path("segment-001.mcap"), [_smr(0, 1, 1.0), _smr(0, 2, 2.0)])
    second = Segment(Path("segment-002.mcap"), [_smr(0, 1, 99.0), _smr(0, 3, 3.0)])
    rec = merge([first, second], n_poses=1)
    assert rec.state.smr[(0, 1)]["point_mm"][0] == 1.0  # not the later 99
    assert rec.state.smr[(0, 3)]["point_mm"][0] == 3.0 and rec.duplicates == 1


# ---- degenerate entries are never chosen ----------------------------------------------------------
@pytest.fixture(scope="module")
def table_with_a_degenerate_entry():
    model = RobotModel.load("ur10")
    c = synthetic.make_campaign(model, n_targets=6, seed=3)
    tab = calibrate.build_table(c.poses, model, c.plate)
    flags = [list(f) for f in tab.flags]
    flags[2] = [*flags[2], "degenerate"]
    return c, model, dataclasses.replace(tab, flags=flags)


@pytest.mark.parametrize("choice", ["joint", "cartesian"])
@pytest.mark.parametrize("ik", [False, True])
def test_a_degenerate_entry_is_never_chosen(table_with_a_degenerate_entry, choice: str, ik: bool) -> None:
    c, model, tab = table_with_a_degenerate_entry
    assert not tab.usable[2] and tab.usable.sum() == len(tab.usable) - 1
    ti = np.flatnonzero(c.poses.is_target_pose)
    cr = correct.correct(tab, c.poses.S[ti], model, choice=choice, ik=ik, corrector="nearest-local")
    assert 2 not in set(np.asarray(cr.entry).tolist())
    own = np.asarray(cr.entry)[[0, 1, 3, 4, 5]]
    assert own.tolist() == [0, 1, 3, 4, 5]  # the others still get their own entry
    one = correct.correct(tab, c.poses.S[ti[2]], model, choice=choice, ik=ik, corrector="nearest-local")
    assert int(one.entry) != 2  # the single-pose fast paths too


# ---- "arrived" means within the tolerance AND at rest -----------------------------------------------
def test_a_move_is_not_arrived_while_the_arm_still_moves(arm: FakeArm, monkeypatch) -> None:  # noqa: F811
    import drivers.ur.worker as ub

    robot = connected()
    moving = np.full(6, 0.05)  # at the target, but passing through it at 0.05 rad/s
    real_state = ub._as_state
    monkeypatch.setattr(ub, "_as_state", lambda d: dataclasses.replace(real_state(d), qd=moving))
    with pytest.raises(DriverError, match="did not reach the target"):
        robot._wait_arrival(np.zeros(6), bound_s=0.2, estimate_s=0.1)
    moving = np.zeros(6)
    np.testing.assert_array_equal(robot._wait_arrival(np.zeros(6), bound_s=5.0, estimate_s=0.1), np.zeros(6))
    robot.close()
