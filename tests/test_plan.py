"""calib.plan (patterns, ordering, estimate, plan file), calib.plan_checks and calib.visibility against
constructed cases, brute force and the simulated cell (which knows the true arm)."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from calib import metrics, se3
from calib import plan as cplan
from calib import plan_checks as pc
from calib import visibility as vis
from calib.kinematics import RobotModel
from collector.campaign import planning
from drivers.sim.cell import Cell, CellConfig, _trapezoid_duration


@pytest.fixture(scope="module")
def ur10() -> RobotModel:
    return RobotModel.load("ur10")


@pytest.fixture(scope="module")
def cell_plan() -> cplan.Plan:
    return planning.sample_plan(None, 6, seed=3)


def random_targets(model: RobotModel, k: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-2.5, 2.5, (k, model.n_joints))


# ---- patterns and the plan file -----------------------------------------------------------------
def test_patterns() -> None:
    paper = np.degrees(cplan.pattern_offsets("paper", 7))
    assert paper.shape == (16, 7) and np.all(paper[:, 2] == 0)  # joint 3 held
    assert np.allclose(np.abs(paper[:, [0, 1, 3, 4, 5, 6]]), [2, 2, 2, 3, 3, 4])
    assert np.all(paper[:, 0] == 2) and np.all(paper[:, 1] == -2)
    assert len({tuple(r) for r in paper}) == 16
    ur6 = np.degrees(cplan.pattern_offsets("ur6", 6))
    assert np.allclose(np.abs(ur6), [2, 2, 2, 3, 3, 4]) and len({tuple(r) for r in ur6}) == 16
    with pytest.raises(ValueError, match="7-joint"):
        cplan.pattern_offsets("paper", 6)
    with pytest.raises(ValueError, match="six joints"):
        cplan.pattern_offsets("ur6", 7)


def test_plan_file_round_trip(tmp_path, ur10: RobotModel, cell_plan: cplan.Plan) -> None:
    for plan in (cell_plan, cplan.build_plan(ur10, random_targets(ur10, 4, 1), [5, 7, 9, 11],
                                             cplan.pattern_offsets("ur6", 6), "holder", pattern="ur6")):
        back = cplan.load_plan(cplan.save_plan(plan, tmp_path / "plan.json"))
        for name in ("offsets_rad", "q_rad", "target_q_rad", "envelope_lo_rad", "envelope_hi_rad"):
            assert np.allclose(getattr(back, name), getattr(plan, name), atol=1e-10), name
        for name in ("target", "fiducial", "visit_pose", "target_id"):
            assert np.array_equal(getattr(back, name), getattr(plan, name)), name
        assert back.visit_holders == plan.visit_holders and back.order == plan.order
        assert back.checks == json.loads(cplan.dumps_readable(plan.checks)) and back.robot == plan.robot
        assert back.estimate["smr_moves"] == plan.estimate["smr_moves"]
        assert back.samples == plan.samples and np.isclose(back.speed_rad_s, plan.speed_rad_s)
    text = (tmp_path / "plan.json").read_text()
    assert text.count('{"pose": ') == plan.n_poses + len(plan.visit_pose)  # one pose or visit per line


def test_build_plan_structure(ur10: RobotModel) -> None:
    t = random_targets(ur10, 5, 2)
    offs = cplan.pattern_offsets("ur6", 6)
    for order in cplan.ORDERS:
        p = cplan.build_plan(ur10, t, np.arange(10, 15), offs, order)
        assert p.n_poses == 5 * 17
        # every pose is the target's joints plus its pattern row (fiducial 0: the target itself)
        k = p.target - 10
        full = np.concatenate([np.zeros((1, 6)), offs])
        assert np.allclose(p.q_rad, t[k] + full[p.fiducial])
        # targets first in their group, every pose measured with each holder exactly once
        first = np.r_[True, p.target[1:] != p.target[:-1]]
        assert np.all(p.fiducial[first] == 0)
        seen = sorted((int(v), h) for v, hs in zip(p.visit_pose, p.visit_holders, strict=True) for h in hs)
        assert seen == [(q, h) for q in range(p.n_poses) for h in (1, 2, 3)]
        assert np.all(p.envelope_lo_rad <= p.q_rad.min(0)) and np.all(p.envelope_hi_rad >= p.q_rad.max(0))
        assert np.all(p.envelope_lo_rad >= ur10.lower_rad) and np.all(p.envelope_hi_rad <= ur10.upper_rad)


# ---- ordering -----------------------------------------------------------------------------------
def path_length(C: np.ndarray, order: np.ndarray, start: np.ndarray | None = None) -> float:
    s = 0.0 if start is None else start[order[0]]
    return float(s + C[order[:-1], order[1:]].sum())


def test_order_path_is_two_opt_optimal_and_never_longer() -> None:
    rng = np.random.default_rng(0)
    for trial in range(20):
        K = int(rng.integers(2, 12))
        C = rng.uniform(0, 1, (K, K))  # asymmetric
        start = rng.uniform(0, 1, K) if trial % 2 else None
        order = cplan.order_path(C, start)
        assert sorted(order) == list(range(K))
        if start is None:
            assert order[0] == 0
        L = path_length(C, order, start)
        assert L <= path_length(C, np.arange(K), start) + 1e-12
        # no single segment reversal shortens it: the O(1) asymmetric 2-opt delta is right
        lo = 0 if start is not None else 1
        for i, j in itertools.combinations(range(lo, K), 2):
            alt = order.copy()
            alt[i:j + 1] = alt[i:j + 1][::-1]
            assert path_length(C, alt, start) >= L - 1e-9


def test_order_path_near_brute_force() -> None:
    rng = np.random.default_rng(1)
    ratios = []
    for _ in range(10):
        q = rng.uniform(-3, 3, (7, 6))
        C = cplan.max_abs_distance(q[:, None], q[None])
        best = min(path_length(C, np.array((0, *p))) for p in itertools.permutations(range(1, 7)))
        ratios.append(path_length(C, cplan.order_path(C)) / best)
    assert max(ratios) < 1.15 and np.median(ratios) < 1.02


def test_ordering_shortens_travel_on_random_targets(ur10: RobotModel) -> None:
    offs = cplan.pattern_offsets("ur6", 6)
    for seed in range(5):
        t = random_targets(ur10, 25, seed)
        start = np.zeros(6) if seed % 2 else None
        for order in cplan.ORDERS:
            p = cplan.build_plan(ur10, t, np.arange(25), offs, order, start_rad=start)
            q0 = cplan.build_plan(ur10, t, np.arange(25), offs, order, start_rad=start, optimize=False)
            travel = np.degrees(cplan.travel_rad(p.q_rad[p.visit_pose], start))
            unordered = np.degrees(cplan.travel_rad(q0.q_rad[q0.visit_pose], start))
            assert np.isclose(p.estimate["travel_deg"], travel)
            assert np.isclose(p.estimate["travel_unordered_deg"], unordered)
            assert np.isclose(q0.estimate["travel_deg"], unordered)
            assert travel < 0.8 * unordered  # random targets: a large saving


def test_holder_order_needs_17_times_fewer_smr_moves(ur10: RobotModel) -> None:
    t = random_targets(ur10, 8, 4)
    offs = cplan.pattern_offsets("ur6", 6)
    by_target = cplan.build_plan(ur10, t, np.arange(8), offs, "target")
    by_holder = cplan.build_plan(ur10, t, np.arange(8), offs, "holder")
    assert by_target.estimate["smr_moves"] == 3 * 8 * 17
    assert by_holder.estimate["smr_moves"] == 3 * 8
    assert by_target.estimate["smr_moves"] == 17 * by_holder.estimate["smr_moves"]
    # a holder change in order holder costs no motion: the next pass starts where the last one ended
    vp, vh = by_holder.visit_pose, by_holder.visit_holders
    changes = [i for i in range(1, len(vp)) if vh[i] != vh[i - 1] and by_holder.target[vp[i]] ==
               by_holder.target[vp[i - 1]]]
    assert changes and all(vp[i] == vp[i - 1] for i in changes)


# ---- the estimate -------------------------------------------------------------------------------
def test_trapezoid_matches_the_cell() -> None:
    for d in (0.0, 0.01, 0.1, 0.3, 1.0, 3.0):
        for v, a in ((0.35, 0.7), (0.5, 1.0), (0.1, 2.0)):
            assert np.isclose(cplan.trapezoid_duration(d, v, a), _trapezoid_duration(d, v, a))


def test_estimate_equals_hand_computation(ur10: RobotModel) -> None:
    target = np.radians([[10.0, -80.0, 70.0, -40.0, 60.0, 5.0]])
    offs = np.radians([[2.0, 0, 0, 0, 0, 0], [2.0, 0, 0, 0, 0, 30.0]])
    v, a, settle, samples, rate, smr_s = 20.0, 40.0, 0.5, 40, 200.0, 15.0
    p = cplan.build_plan(ur10, target, [1], offs, "target", speed_rad_s=np.radians(v),
                         accel_rad_s2=np.radians(a), settle_s=settle, samples=samples, sample_rate_hz=rate,
                         smr_move_s=smr_s, optimize=False)
    # moves: 2 deg (triangular: 2 deg < v^2/a = 10 deg): 2 sqrt(2/40) s; 30 deg: 30/20 + 20/40 s
    motion = 2 * np.sqrt(2.0 / 40.0) + (30.0 / 20.0 + 20.0 / 40.0)
    hand = motion + 2 * settle + 9 * samples / rate + 9 * smr_s  # 3 poses x 3 holders, 9 SMR placements
    assert np.isclose(p.estimate["duration_s"], hand)
    assert np.isclose(p.estimate["motion_s"], motion) and p.estimate["moves"] == 2
    assert np.isclose(p.estimate["travel_deg"], 32.0)
    h = cplan.build_plan(ur10, target, [1], offs, "holder", speed_rad_s=np.radians(v),
                         accel_rad_s2=np.radians(a), settle_s=settle, samples=samples, sample_rate_hz=rate,
                         smr_move_s=smr_s, optimize=False)
    # holder order: forward (2 moves), back (2 moves), forward (2 moves); 3 SMR placements
    assert np.isclose(h.estimate["duration_s"], 3 * motion + 6 * settle + 9 * samples / rate + 3 * smr_s)


# ---- checks -------------------------------------------------------------------------------------
def test_joint_limits_check() -> None:
    kuka = RobotModel.load("kuka-lwr4p")
    offs = cplan.pattern_offsets("paper", 7)
    good = np.radians([[10.0, 30, 0, -60, 20, 40, 0]])
    bad = np.radians([[168.5, 30, 0, -60, 20, 40, 0]])  # +2 deg on joint 1 leaves the 170 deg limit
    for t, n_bad in ((good, 0), (bad, 16)):
        q, k, f = cplan.joint_plan(t, offs)
        r = pc.check_joint_limits(kuka, q)
        assert r.bad.sum() == n_bad and r.ok == (n_bad == 0)
    assert "joint 1 at 170.50°" in r.detail and r.to_json()["poses"] == list(range(1, 17))


def test_configuration_check_flags_the_wrist_singularity(ur10: RobotModel) -> None:
    offs = np.zeros((2, 6))
    offs[:, 4] = np.radians([4.0, -4.0])
    near = np.radians([[20.0, -70.0, 80.0, -60.0, 3.0, 0.0]])  # q5 = 3 deg: -4 deg crosses q5 = 0
    ordinary = np.radians([[20.0, -70.0, 80.0, -60.0, 60.0, 0.0]])
    q, k, f = cplan.joint_plan(near, offs)
    r = pc.check_configuration(ur10, near, q, k, f)
    assert list(np.flatnonzero(r.bad)) == [2] and "singularity" in r.detail
    q, k, f = cplan.joint_plan(ordinary, offs)
    assert pc.check_configuration(ur10, ordinary, q, k, f).ok
    # a target on a singularity: the wrist at q5 = 1 deg (dexterity 0.006 < 0.01) fails with every pose
    q, k, f = cplan.joint_plan(near - np.radians([0, 0, 0, 0, 2.0, 0]), offs)
    r = pc.check_configuration(ur10, near - np.radians([0, 0, 0, 0, 2.0, 0]), q, k, f)
    assert r.bad.all() and "dexterity" in r.detail
    # the elbow (q3 = 0) is a singularity too: the -2 deg half of the ur6 pattern crosses it from 1.5 deg
    ur6 = cplan.pattern_offsets("ur6", 6)
    for q3, n_bad in ((1.5, 17), (10.0, 0)):
        elbow = np.radians([[20.0, -70.0, q3, -60.0, 60.0, 0.0]])
        q, k, f = cplan.joint_plan(elbow, ur6)
        assert pc.check_configuration(ur10, elbow, q, k, f).bad.sum() == n_bad


def test_configuration_check_reports_delta_theta(ur10: RobotModel) -> None:
    t = random_targets(ur10, 6, 5)
    offs = cplan.pattern_offsets("ur6", 6)
    q, k, f = cplan.joint_plan(t, offs)
    r = pc.check_configuration(ur10, t, q, k, f)
    ref = np.degrees(metrics.delta_theta(t, q.reshape(6, 17, 6)[:, 1:]))
    assert np.allclose(list(r.values["delta_theta_deg"].values()), ref)
    assert np.allclose(ref, 16.0)  # the paper's value for its pattern (Sect. 6)


def test_seven_joint_arm_uses_the_six_moved_joints() -> None:
    kuka = RobotModel.load("kuka-lwr4p")
    offs = cplan.pattern_offsets("paper", 7)
    assert pc.free_joints(7, offs) == [0, 1, 3, 4, 5, 6]
    t = np.radians([[10.0, 30, 0, -60, 20, 40, 0]])
    q, k, f = cplan.joint_plan(t, offs)
    assert pc.check_configuration(kuka, t, q, k, f, columns=pc.free_joints(7, offs)).ok
    # joint 6 (the LWR's wrist) through zero flips det J of the six moved joints
    t = np.radians([[10.0, 30, 0, -60, 20, 2.5, 0]])  # the pattern moves joint 6 by +-3 deg
    q, k, f = cplan.joint_plan(t, offs)
    r = pc.check_configuration(kuka, t, q, k, f, columns=pc.free_joints(7, offs))
    assert r.bad.sum() == 8 and np.array_equal(r.bad, q[:, 5] < 0)


def test_segment_distance_against_brute_force() -> None:
    rng = np.random.default_rng(2)
    P = rng.normal(0, 100, (120, 4, 3))
    P[:20, 1] = P[:20, 0]  # degenerate (point) segments
    P[20:40, 3] = P[20:40, 2] + 0.3 * (P[20:40, 1] - P[20:40, 0])  # parallel segments
    d = vis.segment_distance(P[:, 0], P[:, 1], P[:, 2], P[:, 3])
    s = np.linspace(0, 1, 201)
    A = P[:, None, 0] + s[:, None] * (P[:, 1] - P[:, 0])[:, None]
    B = P[:, None, 2] + s[:, None] * (P[:, 3] - P[:, 2])[:, None]
    brute = np.linalg.norm(A[:, :, None] - B[:, None], axis=-1).min(axis=(1, 2))
    step = (np.linalg.norm(P[:, 1] - P[:, 0], axis=-1) + np.linalg.norm(P[:, 3] - P[:, 2], axis=-1)) / 200
    assert np.all(d <= brute + 1e-9) and np.all(brute - d <= step)


def _tracker_view_of(model: RobotModel, q: np.ndarray, holder: np.ndarray, towards: np.ndarray,
                     distance: float) -> vis.TrackerView:
    T = model.fk(q)
    return vis.TrackerView(se3.apply(T, holder) + distance * towards / np.linalg.norm(towards))


def test_visibility_checks_flag_constructed_cases(ur10: RobotModel) -> None:
    q = np.radians([0.0, -100.0, 100.0, -90.0, -90.0, 0.0])[None]
    holder = np.array([[0.0, 0.0, 30.0]])
    frames, T = ur10.joint_frames(q[0])
    z = T[:3, 2]
    tilt = T[:3, 0]
    def off_axis(deg: float) -> np.ndarray:
        return np.cos(np.radians(deg)) * z + np.sin(np.radians(deg)) * tilt

    cases = {  # tracker placement -> the check that must fail (None: all pass)
        "along the SMR axis": (z, 2000.0, None),
        "20 deg off the axis": (off_axis(20), 2000.0, None),
        "40 deg off the axis": (off_axis(40), 2000.0, "incidence"),
        "too close": (z, 300.0, "range"),
    }
    smr = se3.apply(T, holder[0])
    mid = 0.5 * (frames[1, :3, 3] + frames[2, :3, 3])  # the upper arm's middle
    cases["behind the upper arm"] = (mid - smr, 2.0 * np.linalg.norm(mid - smr), "line_of_sight")
    for name, (towards, dist, fails) in cases.items():
        view = _tracker_view_of(ur10, q[0], holder[0], towards, dist)
        beam = (mid - smr) / np.linalg.norm(mid - smr)
        facing = (0, 0, 1) if fails != "line_of_sight" else T[:3, :3].T @ beam  # faces the tracker
        res = {r.name: r for r in pc.check_visibility(view, ur10, q, holder, facing)}
        for check, r in res.items():
            assert r.ok == (check != fails), (name, check, r.detail)
        if fails:
            assert res[fails].to_json()["poses"] == [0]


def test_visibility_agrees_with_the_simulated_cell() -> None:
    cell = Cell(CellConfig.default())
    cfg = cell.config
    q = np.random.default_rng(4).uniform(-np.pi, np.pi, (1500, 6))
    T = cell.true_flange(q)
    ref = cell._beam_states(q, T)  # sampled beam on the true arm
    view = planning.setup_from_cell(cfg).view
    frames, _ = cell.arm.joint_frames(q)
    rep = vis.beam_report(view, se3.apply(T[:, None], cell.holders_mm), T[:, :3, :3] @ cell._facing,
                          frames[..., :3, 3])
    assert set(np.unique(ref)) == {0, 1} and (rep.code == 0).sum() > 100
    assert (rep.code == ref).mean() > 0.999
    assert np.all(rep.code[rep.code != ref] == 1)  # the exact distance only adds grazing blocks


def test_self_collision_check(ur10: RobotModel) -> None:
    holders = np.asarray(CellConfig.default().holders_mm)
    home = np.radians([[-178.0, -67.0, 75.0, -13.0, 83.0, 0.0]])
    folded = np.radians([[0.0, -90.0, 150.0, 150.0, 90.0, 0.0]])  # wrist folded back onto the arm
    assert pc.check_self_collision(ur10, home, 60.0, holders).ok
    r = pc.check_self_collision(ur10, folded, 60.0, holders)
    assert not r.ok and "apart" in r.detail
    # brute force on the same capsules: the closest checked pair is below the summed radii
    i, j = pc.collision_pairs(ur10, 60.0, *pc.plate_sphere(holders))
    a, b = pc._bodies(ur10.joint_frames(folded), pc.plate_sphere(holders)[0])
    radius = pc._radii(a.shape[-2], 60.0, True, pc.plate_sphere(holders)[1])
    s = np.linspace(0, 1, 400)
    gaps = []
    for x, y in zip(i, j, strict=True):
        A = a[0, x] + s[:, None] * (b[0, x] - a[0, x])
        B = a[0, y] + s[:, None] * (b[0, y] - a[0, y])
        gaps.append(np.linalg.norm(A[:, None] - B[None], axis=-1).min() - radius[x] - radius[y])
    assert min(gaps) < 0
    # neighbours along the chain are never checked
    assert not any(y == x + 1 for x, y in zip(i, j, strict=True) if y < ur10.n_joints - 1)


# ---- sampled plans in the simulated cell ------------------------------------------------------------
def test_sampled_plan_is_visible_to_the_true_cell(cell_plan: cplan.Plan) -> None:
    assert len(cell_plan.target_id) == 6 and cell_plan.n_poses == 6 * 17
    assert all(c["ok"] for c in cell_plan.checks.values())
    assert set(cell_plan.checks) == {"joint_limits", "configuration", "range", "incidence", "line_of_sight",
                                     "self_collision", "planes", "paths"}
    cell = Cell(CellConfig.default())
    assert cell.smr_visible(cell_plan.q_rad).all()  # the true arm, not the nominal model the checks use
    again = planning.sample_plan(None, 6, seed=3)
    assert np.array_equal(again.q_rad, cell_plan.q_rad)
    other = planning.sample_plan(None, 6, seed=4)
    assert not np.allclose(other.target_q_rad, cell_plan.target_q_rad)
    assert cell_plan.extra["start_deg"] == CellConfig.default().home_deg


def test_sampled_plan_for_a_seven_joint_arm() -> None:
    cfg = CellConfig.default().replace(model="kuka-lwr4p", home_deg=[], link_masses_kg=[])
    plan = planning.sample_plan(cfg, 3, seed=1)
    assert plan.pattern == "paper" and plan.n_poses == 3 * 17
    assert np.all(plan.q_rad[:, 2] == 0.0)  # joint 3 held at zero, as in the paper
    assert all(c["ok"] for c in plan.checks.values())
    assert Cell(cfg).smr_visible(plan.q_rad).all()
