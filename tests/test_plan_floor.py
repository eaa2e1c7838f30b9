"""The planes check (mounting plane, the cell's floor) and the joint-path check (every commanded moveJ
sampled), against constructed poses and dense brute-force sampling of the same kinematics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calib import plan as cplan
from calib import plan_checks as pc
from calib.kinematics import RobotModel
from collector.campaign import planning
from collector.errors import UserError
from drivers.sim.cell import CellConfig

RADIUS = 60.0
HOLDERS = np.asarray(CellConfig.default().holders_mm, dtype=float)


@pytest.fixture(scope="module")
def ur10() -> RobotModel:
    return RobotModel.load("ur10")


def origins_z(model: RobotModel, q_deg: np.ndarray) -> np.ndarray:
    """Heights (..., n) of the joint origins over the base, straight from the kinematics."""
    frames, _ = model.joint_frames(np.radians(q_deg))
    return frames[..., :3, 3][..., 2]


def dense_path(a: np.ndarray, b: np.ndarray, n: int = 2001) -> np.ndarray:
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def test_planes_check_names_the_body_and_the_depth(ur10: RobotModel) -> None:
    down = np.array([[0.0, 90.0, 0.0, 0.0, 0.0, 0.0]])  # upper arm hanging below the mounting plane
    up = np.array([[0.0, -90.0, 0.0, 0.0, 0.0, 0.0]])
    plane = pc.mounting_plane(50.0)
    r = pc.check_planes(ur10, np.radians(np.concatenate([down, up])), [plane], RADIUS)
    assert list(r.bad) == [True, False]
    z = origins_z(ur10, down[0])
    worst = int(np.argmin(z[2:])) + 2  # the base and shoulder are not tested against the mounting plane
    assert f"{pc.body_names(6)[worst]} {-(z[worst] - RADIUS):.0f} mm below the mounting plane" in r.detail
    # the shoulder stands on the mounting plane: 127 mm up, 67 mm of capsule clearance, not a failure at
    # a 100 mm clearance; a floor plane at the same height does test it
    assert origins_z(ur10, up[0])[1] - RADIUS < 100
    assert pc.check_planes(ur10, np.radians(up), [pc.mounting_plane(100.0)], RADIUS).ok
    floor = pc.Plane("a shelf", np.zeros(3), np.array([0.0, 0.0, 1.0]), 100.0)
    r = pc.check_planes(ur10, np.radians(up), [floor], RADIUS)
    assert not r.ok and "base" in r.detail and "above a shelf (clearance 100 mm)" in r.detail


def test_a_wall(ur10: RobotModel) -> None:
    q = np.radians([[0.0, 190.0, 0.0, 0.0, 0.0, 0.0]])  # the arm stretched along +x
    frames, T = ur10.joint_frames(q[0])
    reach_x = max(frames[:, 0, 3].max(), T[0, 3])
    wall = pc.Plane("the wall", np.array([reach_x + 100.0, 0.0, 0.0]), np.array([-2.0, 0.0, 0.0]), 0.0)
    assert np.allclose(wall.normal, [-1, 0, 0])
    assert pc.check_planes(ur10, q, [wall], 90.0).ok  # capsules of 90 mm stay 10 mm off the wall
    r = pc.check_planes(ur10, q, [wall], 110.0)
    assert not r.ok and "10 mm below the wall" in r.detail  # 110 mm capsules cross it by 10 mm
    with pytest.raises(ValueError, match="normal must not be zero"):
        pc.Plane("bad", np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="clearance_mm"):
        pc.Plane.from_json({"name": "x", "point_mm": [0, 0, 0], "normal": [0, 0, 1], "clearance_mm": -1})
    back = pc.Plane.from_json(wall.to_json())
    assert back.name == wall.name and np.allclose(back.point_mm, wall.point_mm) and not back.mounting


def test_a_transit_the_long_way_round_dips_below_the_floor(ur10: RobotModel) -> None:
    a = np.array([0.0, -10.0, 0.0, 0.0, 0.0, 0.0])
    b_long = np.array([0.0, 190.0, 0.0, 0.0, 0.0, 0.0])  # the same pose as q2 = -170, reached the long way
    b_short = np.array([0.0, -170.0, 0.0, 0.0, 0.0, 0.0])
    planes = [pc.mounting_plane(50.0), pc.Plane("the floor", np.array([0, 0, -800.0]), np.array([0, 0, 1.0]),
                                               50.0)]
    ends = np.radians(np.array([a, b_long, b_short]))
    assert pc.check_planes(ur10, ends, planes, RADIUS).ok and pc.check_self_collision(ur10, ends).ok
    paths = pc.Paths(np.radians([a, a]), np.radians([b_long, b_short]), np.array([1, 2]),
                     ["transit visit 0 → 1 (pose 0 → 1)", "transit visit 1 → 2 (pose 0 → 2)"])
    r = pc.check_paths(ur10, paths, 3, planes, RADIUS)
    assert list(r.bad) == [False, True, False] and r.values["bad_paths"] == [paths.labels[0]]
    # brute force: the long way takes wrist 1 more than a metre below the base, the short way never low
    z_long = origins_z(ur10, dense_path(a, b_long))[:, 2:]
    z_short = origins_z(ur10, dense_path(a, b_short))[:, 2:]
    assert z_long.min() < -800 - RADIUS and z_short.min() - RADIUS > 50
    s, b = np.unravel_index(np.argmin(z_long), z_long.shape)  # the deepest point of the move
    name = pc.body_names(6)[b + 2]
    assert (f"transit visit 0 → 1 (pose 0 → 1): {name} {-(z_long[s, b] - RADIUS):.0f} mm below the "
            f"mounting plane (clearance 50 mm) at {100 * s / 2000:.0f} % of the way") in r.detail
    r = pc.check_paths(ur10, paths, 3, planes[1:], RADIUS)  # the floor alone: crossed too
    assert list(r.bad) == [False, True, False]
    assert f"{name} {-(z_long[s, b] - RADIUS + 800):.0f} mm below the floor" in r.detail
    assert r.values["samples"] == (200 - 1) + (160 - 1)  # 1 deg steps, the ends (the poses) left out


def test_a_transit_in_self_collision_between_two_clear_poses(ur10: RobotModel) -> None:
    # two poses of the README's 12-target plan before paths were checked: both ends pass, the move not
    a = np.radians([-130.9371740984, 53.0090142875, -117.6283126197, -98.6234163963, -157.5240925428,
                    36.901525833])
    b = np.radians([98.2754094989, -7.4094438748, -110.6012540078, 103.2813788692, 5.0794992886,
                    109.8843946533])
    assert pc.check_self_collision(ur10, np.array([a, b]), RADIUS, HOLDERS).ok
    r = pc.check_paths(ur10, pc.Paths(a[None], b[None], np.array([1]), ["transit visit 169 → 170"]), 2,
                       (), RADIUS, HOLDERS)
    assert list(r.bad) == [False, True] and "link 3 and the plate" in r.detail
    dense = pc.check_self_collision(ur10, dense_path(a, b), RADIUS, HOLDERS)
    assert dense.bad.any()  # brute force agrees: the capsules touch somewhere along the move
    step = np.degrees(np.abs(b - a).max()) / (r.values["samples"] + 1)
    assert step <= 1.0


def test_sample_paths_steps() -> None:
    a = np.radians([[0.0, 0, 0], [10.0, 0, 0], [0.0, 0, 0]])
    b = np.radians([[2.5, -1, 0], [10.0, 0, 0], [0.0, 0, 0.5]])
    qs, path, frac = pc.sample_paths(a, b, np.radians(1.0))
    assert list(path) == [0, 0] and np.allclose(frac, [1 / 3, 2 / 3])  # 3 steps; ends are the poses
    steps = np.diff(np.concatenate([a[:1], qs, b[:1]]), axis=0)
    assert np.allclose(steps, steps[0]) and np.abs(steps).max() <= np.radians(1.0) + 1e-12


def test_the_readme_sampled_plan_is_clear_along_every_move(ur10: RobotModel) -> None:
    """`localcal plan --sample-targets 12 --seed 0`: every pose and every move between them (dense
    brute force, 0.2 deg) keeps the capsules 50 mm above the mounting plane and free of each other."""
    plan = planning.sample_plan(None, 12, 0)
    assert all(c["ok"] for c in plan.checks.values()), plan.checks
    assert plan.extra["sampled"]["replaced"] > 0  # some targets were replaced for their moves
    start = np.radians(CellConfig.default().home_deg)
    q = np.concatenate([start[None], plan.q_rad[plan.visit_pose]])
    k = np.maximum(np.ceil(np.degrees(np.abs(np.diff(q, axis=0)).max(axis=1)) / 0.2), 1).astype(int)
    dense = np.concatenate([q[i] + np.linspace(0, 1, n + 1)[:, None] * (q[i + 1] - q[i])
                            for i, n in enumerate(k)])
    z = origins_z(ur10, np.degrees(dense))[:, 2:]  # elbow, wrists
    assert z.min() - RADIUS >= 50.0 - 1.0  # 1 mm: the 1 deg sampling of the check against 0.2 deg here
    assert pc.check_self_collision(ur10, dense, RADIUS, HOLDERS).ok


def test_sample_targets_fails_clearly_when_nothing_fits() -> None:
    with pytest.raises(UserError, match=r"found only 0 of 3 targets whose poses and joint paths pass"):
        planning.sample_plan(None, 3, 0, mount_clearance_mm=3000.0, max_rounds=2)


def test_cell_planes_are_read_and_recorded(tmp_path: Path) -> None:
    cfg = CellConfig.default()
    assert [p["name"] for p in cfg.planes] == ["the floor"]
    setup = planning.setup_from_cell(cfg)
    assert [p.name for p in setup.planes] == ["the floor"]
    plan = planning.sample_plan(None, 2, 1, mount_clearance_mm=80.0)
    planes = plan.check_setup["planes"]
    assert [p["name"] for p in planes] == ["the mounting plane", "the floor"]
    assert planes[0]["clearance_mm"] == 80.0 and planes[0]["mounting"] and planes[1]["point_mm"][2] == -800
    # a wall with the tracker behind it is refused with one line
    cell = tmp_path / "cell.toml"
    cell.write_text('[[planes]]\nname = "wall"\npoint_mm = [1000.0, 0, 0]\nnormal = [-1.0, 0, 0]\n'
                    'clearance_mm = 0.0\n')
    with pytest.raises(UserError, match="the tracker .* is behind plane 'wall'"):
        planning.setup_from_cell(CellConfig.load(cell), str(cell))
    cell.write_text('[[planes]]\nname = "wall"\npoint_mm = [1000.0, 0]\nnormal = [-1.0, 0, 0]\n')
    with pytest.raises(ValueError, match=r"\[\[planes\]\] 1: plane .wall.: point_mm and normal must be"):
        CellConfig.load(cell)
    cell.write_text('[[planes]]\nname = "wall"\npoint_mm = [1000.0, 0, 0]\nnormal = [-1.0, 0, 0]\nfoo = 1\n')
    with pytest.raises(ValueError, match="unknown foo"):
        CellConfig.load(cell)


def test_plan_paths_cover_the_visits_in_order(ur10: RobotModel) -> None:
    t = np.radians([[10.0, -80, 70, -40, 60, 5], [-20.0, -90, 100, -60, 45, 30]])
    offs = cplan.pattern_offsets("ur6", 6)
    for order in cplan.ORDERS:
        p = cplan.build_plan(ur10, t, [0, 1], offs, order, start_rad=np.zeros(6))
        paths = pc.plan_paths(p.target_q_rad, p.q_rad, p.target, p.fiducial, p.visit_pose, np.zeros(6))
        moves, seen = [], set()  # each move once: order holder walks back over the same paths
        for i in range(1, len(p.visit_pose)):
            a, b = int(p.visit_pose[i - 1]), int(p.visit_pose[i])
            if a != b and (min(a, b), max(a, b)) not in seen:
                seen.add((min(a, b), max(a, b)))
                moves.append((a, b))
        assert len(moves) == 2 * 16 + 1  # within the two groups, and from one to the other
        assert len(paths.mark) == 1 + len(moves) + 2 * 16
        assert np.allclose(paths.q_from[0], 0) and paths.mark[0] == p.visit_pose[0]
        assert np.allclose(paths.q_from[1:1 + len(moves)], p.q_rad[[a for a, _ in moves]])
        assert np.allclose(paths.q_to[1:1 + len(moves)], p.q_rad[[b for _, b in moves]])
        assert paths.labels[0] == f"transit start → visit 0 (pose {p.visit_pose[0]})"
