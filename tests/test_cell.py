"""The simulated cell against its own truth: coupling, hidden errors, noise, shared state, stops."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calib import se3
from calib.triplet import plate_frame
from drivers.base import MotionRejected, ProtectiveStop, TrackerState
from drivers.fake import FakeRobot, FakeTracker
from drivers.sim.cell import DEFAULT_CONFIG, Cell, CellConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cfg() -> CellConfig:
    return CellConfig.default()


def visible_poses(cell: Cell, n: int, spread_deg: float = 6.0, seed: int = 0) -> np.ndarray:
    """n joint configurations near home where all three SMRs face the tracker."""
    rng = np.random.default_rng(seed)
    q = cell.actual_joints() + np.radians(rng.uniform(-spread_deg, spread_deg, (4 * n, cell.n_joints)))
    q = q[cell.smr_visible(q).all(axis=-1)]
    assert len(q) >= n
    return q[:n]


def measure_triplet(tracker: FakeTracker, n_samples: int = 50) -> np.ndarray:
    return np.stack([tracker.measure(h, n_samples).point_mm for h in (1, 2, 3)])


def test_default_file_is_the_default_config(cfg: CellConfig) -> None:
    assert DEFAULT_CONFIG.is_file()
    assert cfg.model == "ur10" and len(cfg.home_deg) == 6
    assert CellConfig.load(None) == cfg


def test_coupled_cell_triplet_matches_true_plate_pose(cfg: CellConfig) -> None:
    """Move the fake robot, measure three SMRs: the triplet frame is Y^-1 FK_true(q) X within the noise."""
    cell = Cell(cfg)
    q_all = visible_poses(cell, 8)
    pos_err, ang_err = [], []
    with FakeRobot(cell) as robot, FakeTracker(cell) as tracker:
        for q in q_all:
            q_back = robot.move_joints(q, 0.3, 0.6)
            np.testing.assert_allclose(q_back, q, atol=1e-12)
            S = plate_frame(measure_triplet(tracker))
            t = cell.truth()
            S_true = se3.inv(t.Y) @ t.flange_true @ t.X
            pos_err.append(np.linalg.norm(S[:3, 3] - S_true[:3, 3]))
            ang_err.append(np.degrees(se3.relative_angle(S[:3, :3], S_true[:3, :3])))
            # truth's flange is FK_true at the deflected joints, up to the tiny per-move repeatability
            dev = se3.inv(cell.true_model.fk(q + t.deflection_rad)) @ t.flange_true
            assert np.linalg.norm(dev[:3, 3]) < 0.06
    pos_err, ang_err = np.array(pos_err), np.array(ang_err)
    # per-axis error of an averaged point ~ sqrt(0.010^2 + (2 ppm * 1.3 m)^2 + 0.02^2 / 50) ~ 0.011 mm
    assert pos_err.max() < 0.06, pos_err
    assert ang_err.max() < 0.03, ang_err
    assert pos_err.min() > 1e-4  # the noise is really there


def test_noise_free_cell_is_exact_and_rigid(cfg: CellConfig) -> None:
    quiet = cfg.replace(point_noise_mm=0.0, ppm=0.0, sample_noise_mm=0.0, repeatability_mm=0.0,
                        compliance_deg_per_nm=0.0)
    cell = Cell(quiet)
    with FakeRobot(cell) as robot, FakeTracker(cell) as tracker:
        for q in visible_poses(cell, 3, seed=1):
            robot.move_joints(q, 0.3, 0.6)
            P = measure_triplet(tracker, 2)
            expected = se3.apply(se3.inv(cell.Y) @ cell.true_model.fk(q), cell.holders_mm)
            np.testing.assert_allclose(P, expected, atol=1e-9)
            S = plate_frame(P)
            np.testing.assert_allclose(cell.Y @ S, cell.true_model.fk(q) @ cell.X, atol=1e-9)
    d_meas = np.linalg.norm(P - np.roll(P, 1, axis=0), axis=1)
    d_true = np.linalg.norm(cell.holders_mm - np.roll(cell.holders_mm, 1, axis=0), axis=1)
    np.testing.assert_allclose(d_meas, d_true, atol=1e-9)


def test_hidden_errors_are_realistic_and_seeded(cfg: CellConfig) -> None:
    cell = Cell(cfg)
    q = np.random.default_rng(3).uniform(-np.pi, np.pi, (500, 6))
    err = np.linalg.norm(cell.model.fk(q)[:, :3, 3] - cell.true_flange(q)[:, :3, 3], axis=-1)
    assert 0.3 < np.median(err) < 5.0, np.median(err)  # mm level, like an uncalibrated UR10
    same = Cell(cfg)
    np.testing.assert_array_equal(same.true_model.placements, cell.true_model.placements)
    np.testing.assert_array_equal(same.truth().joint_offsets_rad, cell.truth().joint_offsets_rad)
    other = Cell(cfg.replace(seed=cfg.seed + 1))
    assert not np.allclose(other.truth().joint_offsets_rad, cell.truth().joint_offsets_rad)


def test_gravity_compliance_pulls_a_horizontal_arm_down(cfg: CellConfig) -> None:
    stiff = Cell(cfg.replace(compliance_deg_per_nm=0.0))
    soft = Cell(cfg)
    q = np.radians([0.0, 0.0, 0.0, -90.0, 0.0, 0.0])  # UR arm stretched horizontally
    assert np.all(stiff.deflection(q) == 0.0)
    dz = soft.true_flange(q)[2, 3] - stiff.true_flange(q)[2, 3]
    # ~190 N·m on the shoulder x 2e-4 deg/N·m = 0.04 deg over 1.3 m: about a millimetre of sag
    assert -2.0 < dz < -0.1, dz
    double = Cell(cfg.replace(compliance_deg_per_nm=2 * cfg.compliance_deg_per_nm))
    np.testing.assert_allclose(double.deflection(q), 2 * soft.deflection(q), rtol=1e-12)


def test_repeatability_matches_iso_9283_figure(cfg: CellConfig) -> None:
    cell = Cell(cfg.replace(compliance_deg_per_nm=0.0))
    q = cell.actual_joints()
    p = []
    for _ in range(300):
        cell.set_joints(q)
        p.append(cell.truth().flange_true[:3, 3])
    p = np.array(p)
    dist = np.linalg.norm(p - p.mean(axis=0), axis=1)
    rp = dist.mean() + 3 * dist.std(ddof=1)
    assert 0.035 < rp < 0.065, rp  # configured 0.05 mm


def test_each_arrival_at_a_pose_draws_its_own_repeatability(cfg: CellConfig) -> None:
    """ISO 9283 cycles on the cell: every return to a pose lands elsewhere (RP_l near the configured
    figure), re-commanding the pose the arm is at does not move it, and the same history lands the same."""
    from calib import iso9283

    cells = [Cell(cfg.replace(compliance_deg_per_nm=0.0)) for _ in range(2)]
    p, other = cells[0].actual_joints(), cells[0].actual_joints() + np.radians(3.0)
    landed = []
    for cycle in range(60):
        for c in cells:
            c.command_joints(other, 0.5, 1.0)
            c.command_joints(p, 0.5, 1.0)
        T = cells[0].truth().flange_true
        assert np.array_equal(T, cells[1].truth().flange_true)  # reproducible for a given history
        if cycle % 7 == 0:  # a resume re-commands the pose the arm is at: the same landing
            cells[0].command_joints(p, 0.5, 1.0)
            assert np.array_equal(cells[0].truth().flange_true, T)
        landed.append(T)
    landed = np.array(landed)
    assert len({tuple(np.round(T[:3, 3], 9)) for T in landed}) == 60  # every arrival its own draw
    st = iso9283.pose_statistics(landed.mean(axis=0)[None], landed[None])
    assert 0.035 < st.RP_l_mm[0] < 0.065, st.RP_l_mm  # configured 0.05 mm
    # a stop short of the pose does not use up an arrival: the move that gets there lands as it would have
    a, b = (Cell(cfg) for _ in range(2))
    for c in (a, b):
        c.command_joints(other, 0.5, 1.0)
    a.command_joints(p, 0.5, 1.0)
    b.command_joints(p + 0.5 * (other - p), 0.5, 1.0)  # stopped halfway
    b.command_joints(p, 0.5, 1.0)
    np.testing.assert_array_equal(a.truth().flange_true, b.truth().flange_true)


def test_beam_states(cfg: CellConfig) -> None:
    cell = Cell(cfg)
    assert cell.measure(1, 3)[1] == TrackerState.OK
    cell.set_beam_blocked(True)
    samples, state = cell.measure(2, 3)
    assert state == TrackerState.BEAM_BROKEN and samples.shape == (0, 3)
    cell.set_beam_blocked(False)
    # flip the wrist so the SMRs face away from the tracker
    q = cell.actual_joints()
    q[4] += np.pi
    cell.set_joints(q)
    assert cell.measure(1, 3)[1] == TrackerState.BEAM_BROKEN
    assert not cell.smr_visible(q).any()
    near = Cell(cfg.replace(max_range_mm=1000.0))
    assert near.measure(1, 3)[1] == TrackerState.OUT_OF_RANGE


def test_line_of_sight_blocked_by_the_arm(cfg: CellConfig) -> None:
    """Put the tracker behind the upper arm, the SMRs facing it: the arm itself breaks the beam."""
    cell = Cell(cfg)
    q = cell.actual_joints()
    frames, flange = cell.true_model.joint_frames(q + cell.deflection(q))
    smr = se3.apply(flange, cell.holders_mm[0])
    mid = 0.5 * (frames[1, :3, 3] + frames[2, :3, 3])  # on the upper-arm segment
    tracker = smr + 3.0 * (mid - smr)
    facing = flange[:3, :3].T @ (tracker - smr)
    through = cfg.replace(tracker_position_mm=list(tracker), smr_facing=list(facing / np.linalg.norm(facing)))
    assert Cell(through.replace(link_radius_mm=0.0)).smr_visible(q)[0]  # faces it: only the arm is in the way
    blocked = Cell(through)
    assert not blocked.smr_visible(q)[0]
    assert blocked.measure(1, 3)[1] == TrackerState.BEAM_BROKEN


class FakeClock:
    """A clock the test moves by hand: what the cell reads then does not depend on the machine's load."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_motion_takes_time_and_tracker_is_not_locked_meanwhile(cfg: CellConfig) -> None:
    clock = FakeClock()
    cell = Cell(cfg.replace(time_scale=1.0, settle_s=0.05), clock=clock)
    q0 = cell.actual_joints()
    q1 = q0 + np.radians(3.0)
    dur = cell.command_joints(q1, 1.0, 10.0)
    # 3 deg at 1 rad/s, 10 rad/s^2: triangular profile 2 sqrt(d/a) = 0.145 s
    assert dur == pytest.approx(2 * np.sqrt(np.radians(3.0) / 10.0), rel=1e-9)
    assert cell.is_moving()
    assert cell.measure(1, 5)[1] == TrackerState.NOT_LOCKED
    clock.t += dur / 2
    mid = cell.actual_joints()
    np.testing.assert_allclose(mid, (q0 + q1) / 2, atol=1e-12)  # a symmetric profile is halfway at T/2
    clock.t += dur / 2
    assert not cell.is_moving()
    np.testing.assert_allclose(cell.actual_joints(), q1)
    assert cell.measure(1, 5)[1] == TrackerState.NOT_LOCKED  # still settling
    clock.t += 0.05
    assert cell.wait_until_settled(0.0)
    assert cell.measure(1, 5)[1] == TrackerState.OK


def test_trapezoid_peaks_at_the_commanded_speed_and_qd_is_its_derivative(cfg: CellConfig) -> None:
    """Joint space trapezoid: the farthest joint cruises at exactly v, ramps at exactly a; qd, qdd are the
    exact derivatives of q (central differences of q agree), the other joints in proportion."""
    clock = FakeClock()
    cell = Cell(cfg.replace(time_scale=1.0), clock=clock)
    q0 = cell.actual_joints()
    step = np.array([0.6, -0.3, 0.2, 0.1, -0.45, 0.5])
    v, a = 1.0, 4.0
    dur = cell.command_joints(q0 + step, v, a)
    assert dur == pytest.approx(0.6 / v + v / a, rel=1e-12)
    t0, h = clock.t, 1e-6
    ts = np.linspace(0.0, dur, 401)[1:-1]
    q, qd, qdd = [], [], []
    for t in ts:
        for dt in (-h, 0.0, h):
            clock.t = t0 + t + dt
            _, qi, qdi, qddi = cell.motion_state()
            q.append(qi)
            if dt == 0.0:
                qd.append(qdi)
                qdd.append(qddi)
    q = np.array(q).reshape(len(ts), 3, 6)
    qd, qdd = np.array(qd), np.array(qdd)
    np.testing.assert_allclose((q[:, 2] - q[:, 0]) / (2 * h), qd, atol=1e-6)
    np.testing.assert_allclose(qd, np.outer(qd[:, 0] / step[0], step), atol=1e-12)  # synchronized
    speed = qd[:, 0]
    assert speed.max() == pytest.approx(v, rel=1e-12) and speed.min() > 0
    cruise = (ts > v / a + 1e-9) & (ts < dur - v / a - 1e-9)
    np.testing.assert_allclose(speed[cruise], v, rtol=1e-12)
    np.testing.assert_allclose(qdd[ts < v / a - 1e-9, 0], a, rtol=1e-12)
    np.testing.assert_allclose(qdd[ts > dur - v / a + 1e-9, 0], -a, rtol=1e-12)
    np.testing.assert_allclose(qdd[cruise], 0.0, atol=1e-12)


def test_halt_with_a_deceleration_brakes_along_the_path_to_rest(cfg: CellConfig) -> None:
    """A program stop: from the speed it has, the arm brakes at the given rate along the same path and
    comes to rest short of the target; a move already braking harder keeps its own end."""
    clock = FakeClock()
    cell = Cell(cfg.replace(time_scale=1.0), clock=clock)
    q0 = cell.actual_joints()
    step = np.array([1.0, 0.5, 0.0, -0.5, 0.2, 0.0])
    dur = cell.command_joints(q0 + step, 1.0, 2.0)  # 0.5 s ramps, 0.5 s cruise
    clock.t += 0.75  # cruising at 1 rad/s
    _, q_stop_cmd, qd_before, _ = cell.motion_state()
    assert qd_before[0] == pytest.approx(1.0, rel=1e-12)
    t_rest = cell.halt(4.0)
    assert t_rest == pytest.approx(0.25, rel=1e-12)  # 1 rad/s down at 4 rad/s^2
    _, q, qd, qdd = cell.motion_state()
    np.testing.assert_allclose(q, q_stop_cmd, atol=1e-12)  # no jump in position ...
    np.testing.assert_allclose(qd, qd_before, atol=1e-12)  # ... nor in speed
    np.testing.assert_allclose(qdd, -4.0 * step, atol=1e-12)
    clock.t += 0.125
    assert cell.motion_state()[2][0] == pytest.approx(0.5, rel=1e-12)
    clock.t += 0.125 + 1e-9
    assert not cell.is_moving()
    np.testing.assert_allclose(cell.actual_joints(), q_stop_cmd + 0.125 * step, atol=1e-9)  # v t_rest / 2
    np.testing.assert_allclose(cell.target_joints(), cell.actual_joints())
    assert cell.move_count == 1
    # a gentler brake than its own 2 rad/s^2 would overshoot the target: the move ends as planned
    dur = cell.command_joints(q0, 1.0, 2.0)
    clock.t += 0.75
    assert cell.halt(0.5) == pytest.approx(dur - 0.75, rel=1e-9)
    clock.t += dur - 0.75
    np.testing.assert_allclose(cell.actual_joints(), q0, atol=1e-12)
    dur = cell.command_joints(q0 + step, 1.0, 2.0)
    clock.t += dur - 0.2
    assert cell.halt(0.5) == pytest.approx(0.2, rel=1e-9)
    clock.t += 0.2
    np.testing.assert_allclose(cell.actual_joints(), q0 + step, atol=1e-12)
    assert cell.halt(0.5) == 0.0  # at rest: nothing to brake
    with pytest.raises(MotionRejected, match="deceleration must be > 0"):
        cell.halt(0.0)


def test_protective_stop_refuses_motion(cfg: CellConfig) -> None:
    cell = Cell(cfg)
    q = cell.actual_joints()
    cell.trigger_protective_stop()
    assert cell.in_protective_stop
    with pytest.raises(ProtectiveStop, match="protective stop"):
        cell.command_joints(q + 0.01, 0.5, 1.0)
    with FakeRobot(cell) as robot:
        with pytest.raises(ProtectiveStop):
            robot.move_joints(q + 0.01, 0.5, 1.0)
        assert robot.status().safety == "protective_stop"
        cell.clear_protective_stop()
        robot.move_joints(q + 0.01, 0.5, 1.0)
        assert robot.status().safety == "normal"


def test_simulated_protective_stop_halts_halfway(cfg: CellConfig) -> None:
    cell = Cell(cfg.replace(protective_stop_every=2))
    q0 = cell.actual_joints()
    with FakeRobot(cell) as robot:
        robot.move_joints(q0 + 0.02, 0.5, 1.0)
        with pytest.raises(ProtectiveStop, match="during the move"):
            robot.move_joints(q0, 0.5, 1.0)
    np.testing.assert_allclose(cell.actual_joints(), q0 + 0.01)
    assert cell.in_protective_stop


def test_cell_refuses_out_of_limits_and_bad_targets(cfg: CellConfig) -> None:
    cell = Cell(cfg)
    q = cell.actual_joints()
    q[2] = np.radians(400.0)
    with pytest.raises(MotionRejected, match=r"joint 3 target 400\.000 deg"):
        cell.command_joints(q, 0.5, 1.0)
    with pytest.raises(MotionRejected, match="6 finite"):
        cell.command_joints(np.full(6, np.nan), 0.5, 1.0)
    with pytest.raises(ValueError, match="holder"):
        cell.measure(4, 3)


def test_two_cells_share_one_state_file(cfg: CellConfig, tmp_path: Path) -> None:
    state = tmp_path / "cell.state"
    a, b = Cell(cfg, shared_state=state), Cell(cfg, shared_state=state)
    q = a.actual_joints() + np.radians([2.0, -1.0, 1.5, 0.5, -2.0, 3.0])
    a.command_joints(q, 0.5, 1.0)
    np.testing.assert_allclose(b.actual_joints(), q)
    assert b.move_count == a.move_count == 1
    # b measures the arm a moved: the same true SMR centres (same seed, same per-move repeatability)
    np.testing.assert_allclose(b.truth().smr_true_mm, a.truth().smr_true_mm, atol=1e-12)
    pts, state_b = b.measure(1, 50)
    assert state_b == TrackerState.OK
    assert np.linalg.norm(pts.mean(axis=0) - a.truth().smr_true_mm[0]) < 0.06
    b.trigger_protective_stop()
    assert a.in_protective_stop
    a.clear_protective_stop()
    assert not b.in_protective_stop
    a.close()
    b.close()


def test_state_file_is_shared_across_processes(cfg: CellConfig, tmp_path: Path) -> None:
    state = tmp_path / "cell.state"
    a = Cell(cfg, shared_state=state)
    q = a.actual_joints() + np.radians(1.0)
    a.command_joints(q, 0.5, 1.0)
    code = (
        "import sys, numpy as np; from drivers.sim.cell import Cell, CellConfig; "
        f"c = Cell(CellConfig.default(), shared_state={str(state)!r}); "
        "print(','.join(repr(float(v)) for v in c.actual_joints())); "
        "c.command_joints(c.actual_joints() + 0.01, 0.5, 1.0)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    np.testing.assert_allclose([float(v) for v in out.stdout.split(",")], q)
    np.testing.assert_allclose(a.actual_joints(), q + 0.01)  # the other process moved our arm
    a.close()


def test_config_file_errors_name_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot]\nmodel = 'ur10'\nspeed = 3\n")
    with pytest.raises(ValueError, match=r"bad\.toml: \[robot\] has no key 'speed'"):
        CellConfig.load(bad)
    bad.write_text("[tracker]\nppm = 'high'\n")
    with pytest.raises(ValueError, match=r"bad\.toml: \[tracker\] ppm = 'high' has the wrong type"):
        CellConfig.load(bad)
    for text, message in [
        ("[robot]\nmodel = 'ur11'\n", r"bad\.toml: \[robot\] model: unknown robot model 'ur11'"),
        ("[robot]\nlink_masses_kg = [1.0, 2.0]\n", r"bad\.toml: \[robot\] link_masses_kg has 2 values"),
        ("[robot]\nhome_deg = [0, 0, 0, 0, 0, 0, 0]\n", r"bad\.toml: \[robot\] home_deg has 7 values"),
        ("seed = -3\n", r"bad\.toml: seed must be >= 0"),
        ("[plate]\nholders_mm = [['a', 0, 0], [1, 2, 3], [4, 5, 6]]\n", r"\[plate\] holders_mm must hold"),
    ]:
        bad.write_text(text)
        with pytest.raises(ValueError, match=message):
            CellConfig.load(bad)
    bad.write_text("[lasers]\nx = 1\n")
    with pytest.raises(ValueError, match=r"unknown section \[lasers\]"):
        CellConfig.load(bad)
    bad.write_text("[plate]\nholders_mm = [[1, 2, 3]]\n")
    with pytest.raises(ValueError, match="holders_mm"):
        CellConfig.load(bad)
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        CellConfig.load(tmp_path / "nope.toml")
    good = tmp_path / "good.toml"
    good.write_text("seed = 9\n[tracker]\nposition_mm = [3000, 0, 500]\n[motion]\ntime_scale = 0.5\n")
    c = CellConfig.load(good)
    assert (c.seed, c.tracker_position_mm, c.time_scale) == (9, [3000, 0, 500], 0.5)
