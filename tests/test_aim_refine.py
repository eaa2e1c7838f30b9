"""The tracker pose learnt from the measured SMRs: a plan registered 40 mm off aims with a 20 mm search
radius once one plate is measured (the rigid fit of SMR centres to their FK-predicted positions), against
the simulated cell's truth; a fit that does not fit is refused; a resume learns from earlier segments."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import run, stop_process, write_targets

from calib import se3
from calib.plan import HOLDERS, Plan
from collector.campaign import session
from collector.campaign.engine import Aimer, CampaignState, Engine, RunOptions, fit_tracker_pose
from collector.campaign.planning import sample_plan
from collector.campaign.records import CHECKPOINT, Record
from drivers.fake import FakeRobot, FakeTracker
from drivers.sim.cell import Cell, CellConfig

pytestmark = [pytest.mark.sim, pytest.mark.timeout(120)]
REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def _off(plan: Plan, Y: np.ndarray, shift_mm: float = 40.0) -> Plan:
    """The plan with its tracker pose `shift_mm` off the true Y along the base x axis."""
    W = se3.make(np.eye(3), [shift_mm, 0.0, 0.0]) @ Y
    pose = [*W[:3, 3], *np.degrees(se3.rotvec_of(W[:3, :3]))]
    return dataclasses.replace(plan, extra={**plan.extra, "tracker_pose": pose})


def _pose_error(Y: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    d = se3.inv(truth) @ Y
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(np.linalg.norm(se3.rotvec_of(d[:3, :3]))))


def test_the_fit_recovers_a_rigid_transform_and_refuses_too_few_or_collinear_points() -> None:
    rng = np.random.default_rng(3)
    Y = se3.from_rotvec(rng.normal(size=3), rng.normal(scale=500.0, size=3))
    P = rng.normal(scale=200.0, size=(7, 3))
    f = fit_tracker_pose(P, se3.apply(Y, P))
    assert f is not None and f.n == 7 and f.max_mm < 1e-9 and np.abs(f.Y - Y).max() < 1e-9
    assert fit_tracker_pose(P[:2], se3.apply(Y, P[:2])) is None
    line = np.outer(np.linspace(0.0, 300.0, 5), [1.0, 2.0, 0.5]) + rng.normal(scale=0.1, size=(5, 3))
    assert fit_tracker_pose(line, se3.apply(Y, line)) is None  # the rotation about the line is free


def test_one_plate_teaches_the_aim_every_smr_of_the_campaign_against_the_cells_truth() -> None:
    cell = Cell(CellConfig.default())
    plan = _off(sample_plan(cell.config, 2, 2, samples=2), cell.Y)
    assert cell.model is not None
    aimer = Aimer.of(plan, cell.model, 20.0)
    assert aimer is not None
    truth, base_true = [], []
    for q in plan.q_rad:  # where every SMR of the plan truly is (tracker frame, and robot base)
        cell.set_joints(q)
        truth.append([cell.reflectors_mm()[h] for h in HOLDERS])
        t = cell.truth()
        base_true.append(se3.apply(t.flange_true, t.holders_mm))
    T = np.array(truth)

    def aim_errors() -> np.ndarray:
        got = np.array([[aimer.smr(q, h).point_mm for h in HOLDERS] for q in plan.q_rad])
        return np.linalg.norm(got - T, axis=-1)

    assert aim_errors().min() > 35.0  # the planned pose: nowhere within 20 mm
    p0 = int(plan.visit_pose[0])
    aimer.add(T[p0, :2], plan.q_rad[[p0, p0]], np.array([1, 2]))
    assert aimer.refit() is None and aimer.fit is None  # two SMRs: not enough
    aimer.add(T[p0, 2:], plan.q_rad[[p0]], np.array([3]))
    fit = aimer.refit()
    assert fit is not None and aimer.fit is fit and fit.rms_mm < 0.1
    first = aim_errors()
    assert first.max() < 5.0, first.max()  # one plate: every SMR of both targets found within 20 mm
    aimer.add(T.reshape(-1, 3), np.repeat(plan.q_rad, 3, axis=0), np.tile(HOLDERS, plan.n_poses))
    fit = aimer.refit()
    assert fit is not None and aimer.fit is fit and aim_errors().max() < 1.5
    # the nominal model's fit takes up the arm's hidden errors near the targets: a few mm from the truth
    shift, turn = _pose_error(fit.Y, cell.Y)
    assert shift < 5.0 and turn < 0.3, (shift, turn)
    # from the true flange poses (hidden errors, deflection) and plate: the fit is the cell's tracker pose
    f = fit_tracker_pose(T.reshape(-1, 3), np.concatenate(base_true))
    assert f is not None and f.max_mm < 1e-6
    shift, turn = _pose_error(f.Y, cell.Y)
    assert shift < 1e-6 and turn < 1e-7, (shift, turn)

def test_a_fit_worse_than_the_search_radius_is_refused_and_the_planned_pose_kept() -> None:
    cell = Cell(CellConfig.default())
    plan = _off(sample_plan(cell.config, 1, 2, samples=2), cell.Y, 10.0)
    assert cell.model is not None
    aimer = Aimer.of(plan, cell.model, 20.0)
    assert aimer is not None
    p = plan.visit_pose[:2].astype(int)
    pts = []
    for i in p:
        cell.set_joints(plan.q_rad[i])
        pts += [cell.reflectors_mm()[h] for h in HOLDERS]
    labels = np.array([1, 2, 3, 2, 1, 3])  # the second visit's SMRs swapped: 100 mm apart
    aimer.add(np.array(pts), np.repeat(plan.q_rad[p], 3, axis=0), labels)
    fit = aimer.refit()
    assert fit is not None and fit.max_mm > 20.0 and aimer.fit is None
    assert np.allclose(aimer.Y, aimer.Y_planned)


def _engine(plan: Plan, cell: Cell, state: CampaignState, radius_mm: float, events: list[dict],
            stop_after: int | None = None) -> Engine:
    done = [0]

    def sub(rec: Record) -> None:
        if rec.topic == "/event":
            events.append(rec.data)
        if rec.topic == CHECKPOINT and rec.data.get("visit") is not None:
            done[0] += 1
            if done[0] == stop_after:
                raise KeyboardInterrupt

    return Engine(plan, FakeRobot(cell), FakeTracker(cell, aims=True), [sub],
                  RunOptions(aim_radius_mm=radius_mm), state, model=cell.model)


def test_a_campaign_registered_40_mm_off_completes_at_20_mm_after_one_wide_visit() -> None:
    cell = Cell(CellConfig.default())
    plan = _off(sample_plan(cell.config, 2, 2, samples=2, settle_s=0.0), cell.Y)
    V = len(plan.visit_pose)
    events: list[dict] = []
    state = CampaignState()
    e = _engine(plan, cell, state, 20.0, events)
    with e.robot, e.tracker:
        r = e.run()
    assert r.finished and r.poses_complete == 0 and len(r.skipped) == V  # the planned pose: nothing found
    assert not [x for x in events if x["kind"] == "aim"]
    e = _engine(plan, cell, state, 80.0, events, stop_after=1)  # one visit searched wide, then stopped
    with e.robot, e.tracker:
        assert e.run().interrupted
    assert len(state.smr) == 3
    events.clear()
    e = _engine(plan, cell, state, 20.0, events)  # the resume learns from the earlier segment's plate
    with e.robot, e.tracker:
        r = e.run()
    assert r.complete and not r.skipped, r.skipped
    aims = [x for x in events if x["kind"] == "aim"]
    assert aims[0]["points"] == 3 and all(x["adopted"] for x in aims), aims
    assert [x["points"] for x in aims] == sorted(x["points"] for x in aims) and aims[-1]["points"] >= 48
    assert aims[0]["shift_mm"] == pytest.approx(40.0, abs=5.0)
    Y = se3.from_rotvec(np.radians(aims[-1]["rotvec_deg"]), aims[-1]["position_mm"])
    shift, turn = _pose_error(Y, cell.Y)
    assert shift < 5.0 and turn < 0.3 and aims[-1]["max_mm"] < 2.0
    assert not [x for x in events if x["kind"] in ("skip", "fault")]


def _start(argv: list[str], ready: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "collector", *argv], cwd=REPO, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.startswith(ready), proc.stderr.read() if proc.poll() is not None and proc.stderr else line
    return proc


def test_a_real_run_registered_40_mm_off_learns_the_tracker_from_its_first_visit(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """`localcal run --tracker tpi://…` against `sim ur` + `sim tpi` (one arm): a plan whose tracker pose is
    40 mm off; the first visit searched wide (80 mm), then the socket drops (drop@3: the next visit's first
    measurement); --resume with a 20 mm radius, which the planned pose misses everywhere, aims from the
    first segment's plate and measures every other visit, the refined pose recorded as "aim" events."""
    pytest.importorskip("rtde_control")
    cell_file = tmp_path / "cell.toml"
    cell_file.write_text("[motion]\ntime_scale = 0.01\nsettle_s = 0.0\n")
    cfg = CellConfig.load(cell_file)
    plan_a = sample_plan(cfg, 1, 2, samples=2, settle_s=0.0)
    W = _off(plan_a, Cell(cfg).Y).extra["tracker_pose"]
    targets = tmp_path / "targets.csv"
    write_targets(targets, plan_a)
    d = tmp_path / "s"
    code, _, err = run(["plan", str(targets), "--robot", "ur10", "--tracker-pose", ",".join(map(str, W)),
                        "--samples", "4", "--settle-s", "0", "-o", str(d)], capsys)
    assert code == 0, err
    plan = session.Session.open(d).plan
    host = f"127.{40 + os.getpid() % 200}.11.{9 + os.getpid() % 200}"
    state = tmp_path / "arm.state"
    ur = _start(["sim", "ur", "--host", host, "--cell", str(cell_file), "--state", str(state)],
                "ur_controller: ready")
    try:
        tpi = _start(["sim", "tpi", "--host", host, "--port", "7702", "--cell", str(cell_file), "--state",
                      str(state), "--faults", "drop@3"], "tpi_emulator: ready")
        try:
            args = [str(d), "--robot", f"ur://{host}", "--tracker", f"tpi://{host}:7702"]
            r = subprocess.run([sys.executable, "-m", "collector", "run", *args, "--aim-radius-mm", "80"],
                               cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60)
            assert r.returncode == 1 and "closed the connection" in r.stderr, r.stderr[-800:]
            assert len(session.Session.open(d).read().state.smr) == 3  # the first visit, searched wide
            r = subprocess.run([sys.executable, "-m", "collector", "run", *args, "--aim-radius-mm", "20",
                                "--resume"], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60)
            assert r.returncode == 0 and f"campaign complete: {plan.n_poses} of" in r.stdout, r.stderr[-800:]
        finally:
            stop_process(tpi)
    finally:
        stop_process(ur)
    events = session.Session.open(d).read().events
    second = [e for e in events if e["segment"] == "segment-0002.mcap"]
    assert not [e for e in second if e["kind"] in ("skip", "fault")], second
    aims = [e for e in second if e["kind"] == "aim"]
    assert aims[0]["points"] == 3 and all(e["adopted"] for e in aims)
    assert aims[0]["shift_mm"] == pytest.approx(40.0, abs=5.0)  # the planned pose was 40 mm off
    Y = se3.from_rotvec(np.radians(aims[-1]["rotvec_deg"]), aims[-1]["position_mm"])
    shift, turn = _pose_error(Y, Cell(cfg).Y)
    assert shift < 5.0 and turn < 0.3 and aims[-1]["max_mm"] < 2.0, (shift, turn, aims[-1])
