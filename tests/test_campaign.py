"""The campaign engine on the in-process fakes: runs, stops, resumes, faults, skips, manual SMR mode."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calib import evaluation, table
from calib.plan import HOLDERS, Plan
from collector.campaign import session
from collector.campaign.engine import CampaignState, Engine, RunOptions
from collector.campaign.records import CHECKPOINT, Record
from collector.campaign.runner import run_session
from collector.errors import UserError
from collector.formats.campaign_csv import write_campaign_csv
from collector.services.demo import choose_targets, plan_for_targets
from drivers.base import ConnectionLost, MeasurementFailed
from drivers.fake import FakeRobot, FakeTracker
from drivers.sim.cell import Cell, CellConfig

CFG = CellConfig.default()
_TARGETS: dict[int, np.ndarray] = {}


def targets(n: int) -> np.ndarray:
    if n not in _TARGETS:
        _TARGETS[n] = choose_targets(Cell(CFG), n, np.random.default_rng(5))
    return _TARGETS[n]


def make_plan(n_targets: int = 2, order: str = "target", n_fiducials: int = 16, samples: int = 4) -> Plan:
    return plan_for_targets(Cell(CFG).model, targets(n_targets), n_fiducials=n_fiducials, order=order,
                            samples=samples)


def csv_of(folder: Path, out: Path) -> list[str]:
    write_campaign_csv(session.read_poses(folder), out)
    return out.read_text().splitlines()


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    """An uninterrupted campaign of make_plan() on a fresh default cell."""
    d = tmp_path_factory.mktemp("ref") / "s"
    out = run_session(d, "fake", "fake", plan=make_plan(), cell=Cell(CFG))
    assert out.result is not None and out.result.finished
    return d, csv_of(d, d.parent / "ref.csv")


class StopAfter:
    """A subscriber pressing Ctrl-C after n visits (checkpoints)."""

    def __init__(self, n: int) -> None:
        self.n = n

    def __call__(self, rec: Record) -> None:
        if rec.topic == CHECKPOINT and rec.data.get("visit") is not None:
            self.n -= 1
            if self.n == 0:
                raise KeyboardInterrupt


def test_a_campaign_records_every_pose_and_builds_like_its_csv(reference, tmp_path: Path) -> None:
    folder, rows = reference
    plan = session.Session.open(folder).plan
    assert len(rows) == 1 + plan.n_poses
    ps = session.read_poses(folder)
    assert np.array_equal(ps.target, plan.target) and np.array_equal(ps.fiducial, plan.fiducial)
    # the joints read back are those commanded (the fake arm arrives exactly), holder-1 visit's
    np.testing.assert_allclose(ps.q_rad, plan.q_rad, atol=1e-12)
    # the SMR centres are the cell's truth within the tracker's noise class
    cell = Cell(CFG)
    T = cell.true_flange(plan.q_rad)
    truth = np.einsum("jab,hb->jha", T[:, :3, :3], cell.holders_mm) + T[:, None, :3, 3]
    Yi = np.linalg.inv(cell.Y)
    truth = np.einsum("ab,jhb->jha", Yi[:3, :3], truth) + Yi[:3, 3]
    assert np.abs(ps.smr_mm - truth).max() < 0.3  # 10 µm point noise, 20 µm samples, 50 µm repeatability
    # rebuilding from the same session gives the same table (creation time aside), and the CSV the same
    from calib.kinematics import RobotModel

    model = RobotModel.load("ur10")
    a, _ = evaluation.build_and_compare(ps, model, ps.meta["plate"], provenance="x")
    b, _ = evaluation.build_and_compare(session.read_poses(folder), model, ps.meta["plate"], provenance="x")
    docs = []
    for i, t in enumerate((a, b)):
        docs.append(json.loads(table.save(t, tmp_path / f"t{i}.json").read_text()))
        docs[-1]["provenance"].pop("created_utc")
    assert docs[0] == docs[1] and len(docs[0]["entries"]) == 2
    assert csv_of(folder, tmp_path / "again.csv") == rows


def test_ctrl_c_stops_the_arm_and_resume_records_what_an_uninterrupted_run_does(reference, tmp_path) -> None:
    d = tmp_path / "s"
    cell = Cell(CFG)
    stops: list[int] = []
    cell_halt = cell.halt
    cell.halt = lambda: (stops.append(1), cell_halt())[1]  # type: ignore[method-assign]
    out = run_session(d, "fake", "fake", plan=make_plan(), cell=cell, subscribers=(StopAfter(7),))
    assert out.result.reason == "interrupted" and out.result.poses_complete == 7
    assert stops, "the robot was not stopped"
    assert "--resume" in out.message and "7 of 34 poses are on disk" in out.message
    with pytest.raises(UserError, match="already holds 7 of 34 poses complete.*--resume"):
        run_session(d, "fake", "fake", cell=Cell(CFG))
    # resume in a "new process": a fresh cell with the arm at home, its counters at zero
    out = run_session(d, "fake", "fake", resume=True, cell=Cell(CFG), subscribers=(StopAfter(11),))
    assert out.result.visits_done == 11  # Ctrl-C at the 11th checkpoint: that visit is already on disk
    out = run_session(d, "fake", "fake", resume=True, cell=Cell(CFG))
    assert out.result.finished and out.result.visits_done == 34 - 7 - 11
    assert csv_of(d, tmp_path / "r.csv") == reference[1]
    again = run_session(d, "fake", "fake", resume=True, cell=Cell(CFG))
    assert again.result is None and again.message.startswith("campaign complete: 34 of 34")
    info = session.info(d)
    assert [s["stop_reason"] for s in info["segments"]] == ["interrupted", "interrupted", "finished"]
    assert info["status"] == "complete" and session.verify(d)["ok"]


def test_protective_stops_end_the_campaign_and_resume_loses_nothing(reference, tmp_path: Path) -> None:
    d = tmp_path / "s"
    cell = Cell(CFG.replace(protective_stop_every=9))
    reasons = []
    for _ in range(10):
        out = run_session(d, "fake", "fake", plan=make_plan(), resume=True, cell=cell)
        if out.result is None or out.result.finished:
            break
        reasons.append(out.result.reason)
        assert "resume" in out.message
        cell.clear_protective_stop()  # the operator clears it on the pendant
    assert reasons and set(reasons) == {"protective_stop"}
    assert csv_of(d, tmp_path / "p.csv") == reference[1]
    assert len(session.info(d)["segments"]) == len(reasons) + 1


class FlakyTracker(FakeTracker):
    """Loses its link once at the n-th measurement, and fails measurements at some poses."""

    def __init__(self, cell: Cell, lose_at: int = -1, fail_at: tuple[int, ...] = ()) -> None:
        super().__init__(cell)
        self.calls, self.lose_at, self.fail_at = 0, lose_at, fail_at

    def measure(self, holder: int, n_samples: int = 50):
        self.calls += 1
        if self.calls == self.lose_at:
            raise ConnectionLost("tracker on fake:// stopped answering")
        if self.calls in self.fail_at:
            raise MeasurementFailed(f"holder {holder}: tracker reports beam_broken")
        return super().measure(holder, n_samples)


def _engine(plan: Plan, cell: Cell, tracker=None, **kw) -> tuple[Engine, list[Record]]:
    recs: list[Record] = []
    robot = FakeRobot(cell)
    robot.connect()
    tracker = tracker or FakeTracker(cell)
    tracker.connect()
    return Engine(plan, robot, tracker, (recs.append,), model=cell.model, **kw), recs


def test_a_lost_tracker_link_stops_and_retried_faults_are_recorded(tmp_path: Path) -> None:
    plan = make_plan(1)
    cell = Cell(CFG)
    eng, recs = _engine(plan, cell, FlakyTracker(cell, lose_at=20, fail_at=(5, 6, 13)))
    res = eng.run()
    assert res.reason == "connection_lost" and "stopped answering" in res.detail
    faults = [r.data for r in recs if r.topic == "/event" and r.data["kind"] == "fault"]
    assert len(faults) == 3 and "try 1 of 3" in faults[0]["detail"]
    assert res.poses_complete == 5  # 19 measurements + 3 retried ones: 5 complete poses, the 6th lost
    assert not res.skipped
    # resume on the same state continues at the first unmeasured pose and ends with every pose
    eng2, recs2 = _engine(plan, cell, state=eng.state)
    res2 = eng2.run()
    assert res2.finished and res2.poses_complete == plan.n_poses
    assert [r.data["pose"] for r in recs2 if r.topic == "/pose"] == list(range(5, plan.n_poses))


def test_tracker_faults_at_a_few_percent_are_retried_and_nothing_is_lost(tmp_path: Path) -> None:
    d = tmp_path / "s"
    cell = Cell(CFG.replace(beam_break_probability=0.04))
    out = run_session(d, "fake", "fake", plan=make_plan(), cell=cell)
    assert out.result.finished and out.result.faults > 0 and not out.result.skipped
    assert out.result.poses_complete == 34
    info = session.info(d)
    assert len(info["faults"]) == out.result.faults and "beam_broken" in info["faults"][0]["detail"]


def test_an_unreachable_or_unmeasurable_pose_is_skipped_with_its_reason(tmp_path: Path) -> None:
    plan = make_plan(1)
    plan.q_rad[3, 0] = plan.envelope_hi_rad[0] + 0.1  # outside the plan's envelope: refused before motion
    cell = Cell(CFG)
    eng, recs = _engine(plan, cell, FlakyTracker(cell, fail_at=(31, 32, 33)), options=RunOptions(retries=2))
    moves: list[np.ndarray] = []
    move = eng.robot.move_joints
    eng.robot.move_joints = lambda q, *a, **k: (moves.append(np.array(q)), move(q, *a, **k))[1]
    res = eng.run()
    assert res.finished and sorted(res.skipped) == [3, 11]  # pose 11: holder 1 failed three times
    assert "outside the envelope" in res.skipped[3] and "beam_broken" in res.skipped[11]
    assert not any(np.allclose(q, plan.q_rad[3]) for q in moves)  # never sent to the arm
    assert res.poses_complete == plan.n_poses - 2
    skips = [r.data for r in recs if r.topic == "/event" and r.data["kind"] == "skip"]
    assert [(s["pose"], s["fiducial"]) for s in skips] == [(3, 3), (11, 11)]
    assert eng.state.todo(plan) == [] and eng.state.todo(plan, with_skipped=True) == [3, 11]
    assert res.finished and not res.complete
    # a resume tries the skipped visits again: the tracker fault was transient, the envelope is not
    eng2, recs2 = _engine(plan, cell, state=eng.state)
    res2 = eng2.run()
    assert res2.finished and sorted(res2.skipped) == [3] and res2.poses_complete == plan.n_poses - 1
    assert [r.data["pose"] for r in recs2 if r.topic == "/pose"] == [11]


class WrongHolderTracker(FakeTracker):
    """The operator puts the SMR in holder 3 when asked for holder 2 at pose 4 (the first time)."""

    def __init__(self, cell: Cell) -> None:
        super().__init__(cell)
        self.pose = -1
        self.fooled = False

    def measure(self, holder: int, n_samples: int = 50):
        if holder == 2 and self.pose == 4 and not self.fooled:
            self.fooled = True
            m = super().measure(3, n_samples)
            return type(m)(m.point_mm, m.std_mm, m.n_samples, m.state, 2, m.samples_mm)
        return super().measure(holder, n_samples)


def test_manual_mode_prompts_waits_for_lock_and_asks_again_for_a_wrong_holder(tmp_path: Path) -> None:
    plan = make_plan(1, n_fiducials=6)
    cell = Cell(CFG)
    tracker = WrongHolderTracker(cell)
    prompts: list[str] = []
    eng, recs = _engine(plan, cell, tracker, options=RunOptions(smr="manual"), prompt=prompts.append)

    def follow(rec: Record) -> None:  # the test's operator: knows which pose the arm is at
        if rec.topic == CHECKPOINT and rec.data.get("pose") is not None:
            tracker.pose = rec.data["pose"] + 1

    tracker.pose = 0
    eng.subscribers.append(follow)
    res = eng.run()
    assert res.finished and res.poses_complete == plan.n_poses
    re = [r.data for r in recs if r.topic == "/event" and r.data["kind"] == "remeasure"]
    assert len(re) == 1 and re[0]["pose"] == 4 and re[0]["holder"] == 2 and "wrong holder" in re[0]["detail"]
    assert prompts[:3] == [f"pose 0 (target {plan.target[0]}, fiducial {plan.fiducial[0]}): put the SMR in "
                           f"holder {h}, press Enter" for h in HOLDERS]
    assert any(m.startswith("pose 4 (") and m.endswith("re-seat the SMR in holder 2, press Enter")
               for m in prompts)
    assert len(prompts) == 3 * plan.n_poses + 1  # target order: one SMR move per holder and pose, + 1
    # what was recorded at pose 4 fits the plate: the wrong point was not kept
    P = np.array([eng.state.smr[(4, h)]["point_mm"] for h in HOLDERS])
    H = cell.holders_mm
    assert abs(np.linalg.norm(P[1] - P[0]) - np.linalg.norm(H[1] - H[0])) < 0.2
    # waiting for lock uses no measurement: every other point is the one an automatic run records
    auto, _ = _engine(plan, Cell(CFG))
    assert auto.run().finished
    # (the misplaced SMR's reading was the cell's first of holder 3 at pose 4: only that one differs)
    same = [k for k in auto.state.smr if auto.state.smr[k]["point_mm"] == eng.state.smr[k]["point_mm"]]
    assert sorted(set(auto.state.smr) - set(same)) == [(4, 3)]


def test_holder_order_moves_the_smr_once_per_holder_and_target(tmp_path: Path) -> None:
    plan = make_plan(1, order="holder", n_fiducials=6)
    prompts: list[str] = []
    eng, _ = _engine(plan, Cell(CFG), options=RunOptions(smr="manual"), prompt=prompts.append)
    res = eng.run()
    assert res.finished and res.poses_complete == 7 and len(prompts) == 3


def test_the_cli_runs_a_campaign_and_refuses_what_it_documents(tmp_path: Path, capsys) -> None:
    from calib.plan import save_plan
    from collector.cli import main

    def cli(*args: str) -> int:
        with pytest.raises(SystemExit) as e:
            main(list(args))
        return int(e.value.code or 0)

    plan_file = save_plan(make_plan(1, n_fiducials=4), tmp_path / "p.json")
    d = tmp_path / "s"
    assert cli("run", str(d), "--plan", str(plan_file), "--robot", "fake", "--tracker", "fake", "--json") == 0
    out = json.loads(capsys.readouterr().out)
    assert out["result"]["poses_complete"] == 5 and out["result"]["reason"] == "finished"
    assert cli("run", str(d), "--robot", "fake", "--tracker", "fake") == 2
    assert "already holds 5 of 5 poses complete" in capsys.readouterr().err
    assert cli("run", str(d), "--robot", "fake", "--tracker", "fake", "--resume") == 0
    assert "campaign complete" in capsys.readouterr().out
    assert cli("session", "info", str(d), "--json") == 0
    info = json.loads(capsys.readouterr().out)
    assert info["poses_complete"] == 5 and info["segments"][0]["stop_reason"] == "finished"
    assert cli("session", "export-csv", str(d), "-o", str(tmp_path / "c.csv")) == 0
    capsys.readouterr()
    assert cli("eval", str(d), "--json") == 0  # the session's plan names its robot model
    from_session = json.loads(capsys.readouterr().out)
    assert from_session["robot"] == "ur10"
    assert cli("eval", str(tmp_path / "c.csv"), "--robot", "ur10", "--json") == 0
    from_csv = json.loads(capsys.readouterr().out)
    assert from_session["n_targets"] == from_csv["n_targets"] == 1
    for k in ("p_global_median_mm", "eta_global_median_deg", "p_local_median_mm"):  # CSV: 1 µm digits
        assert from_session[k] == pytest.approx(from_csv[k], rel=1e-3, abs=1e-4), k
    assert cli("run", str(d), "--robot", "fake", "--tracker", "fake", "--smr", "sideways") == 2
    assert "--smr must be one of auto, manual" in capsys.readouterr().err


def test_state_todo_skips_recorded_holders() -> None:
    plan = make_plan(1, order="holder", n_fiducials=2)
    st = CampaignState()
    st.smr[(0, 1)] = {}
    st.smr[(1, 1)] = {}
    todo = st.todo(plan)
    assert todo[0] == 2 and len(todo) == 3 * 3 - 2


def test_cell_measurements_depend_on_the_pose_and_rank_not_on_the_history() -> None:
    """What makes resume testable: the same commanded joints read the same, whatever came before."""
    q = targets(1)[0]
    a, b = Cell(CFG), Cell(CFG)
    b.command_joints(q + 0.03, 0.5, 1.0)
    b.measure(2, 5)
    b.measure(1, 5)
    for c in (a, b):
        c.command_joints(q, 0.5, 1.0)
    first = a.measure(2, 5)[0]
    np.testing.assert_array_equal(first, b.measure(2, 5)[0])
    second = a.measure(2, 5)[0]
    assert not np.allclose(first, second)  # the second measurement of a holder draws new noise
    np.testing.assert_array_equal(second, b.measure(2, 5)[0])
    a.command_joints(q, 0.5, 1.0)  # commanded again (a resume): the ranks start again
    np.testing.assert_array_equal(a.measure(2, 5)[0], first)
    np.testing.assert_array_equal(a.truth().flange_true, b.truth().flange_true)  # same repeatability draw


def test_a_plan_for_another_robot_is_refused_before_any_motion(tmp_path: Path) -> None:
    from calib.kinematics import RobotModel

    kuka = RobotModel.load("kuka-lwr4p")
    plan = plan_for_targets(kuka, np.zeros((1, 7)) + 0.3, n_fiducials=2)
    with pytest.raises(UserError, match="the plan is for kuka-lwr4p .7 joints., fake is a 6-joint robot"):
        run_session(tmp_path / "s", "fake", "fake", plan=plan, cell=Cell(CFG), force=True)
    assert not list((tmp_path / "s").glob("segment-*"))
