"""A real tracker's beam is on one SMR at a time: the campaign aims it (the plan's tracker pose, plate and
forward kinematics), the TPI tracker points there (GoPosition, FindReflector within the search radius) and
the emulator locks only onto an SMR that is there; drift checks on a fixed nest SMR (no motion) and
every:M-min checks by the run clock (a clock the test drives)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import run, stop_process, write_targets

from calib import se3
from collector.campaign import session
from collector.campaign.engine import CampaignState, Engine, RunOptions, StopReason
from collector.campaign.planning import sample_plan
from collector.campaign.records import CHECKPOINT, Record
from collector.campaign.runner import run_session
from collector.errors import UserError
from drivers.base import NEST_HOLDER, Aim, MeasurementFailed, TrackerState
from drivers.fake import FakeRobot, FakeTracker
from drivers.registry import open_tracker
from drivers.sim.cell import NEST, Cell, CellConfig
from drivers.sim.tpi_emulator import TpiEmulator, TpiServer, parse_faults

pytestmark = [pytest.mark.sim, pytest.mark.timeout(120)]
REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}
NEST_MM = [600.0, 50.0, -300.0]  # tracker frame: near the tracker, far from every plate SMR


def test_the_emulator_locks_only_onto_a_reflector_within_the_search_radius() -> None:
    cell = Cell(CellConfig.default().replace(nest_mm=NEST_MM))
    cell.set_joints(sample_plan(cell.config, 1, 4, samples=2).q_rad[0])  # every SMR seen
    emulator = TpiEmulator(cell, parse_faults(["lost@3"]), initialized=True)
    with TpiServer(emulator, "127.0.0.1", 0) as server, open_tracker(server.url + "?timeout_s=2") as tracker:
        assert tracker.aims
        truth = cell.reflectors_mm()
        for h in (3, 1):  # aimed 4 mm off the SMR: found within 10 mm, whichever holder the label says
            m = tracker.measure(h, 20, Aim(truth[h] + [4.0, 0.0, 0.0], 10.0))
            assert np.linalg.norm(m.point_mm - truth[h]) < 0.2
        with pytest.raises(MeasurementFailed, match="reflector not found within 10 mm") as err:
            tracker.measure(2, 20, Aim(truth[2] + [0.0, 15.0, 0.0], 10.0))  # 15 mm off: nothing there
        assert err.value.state is TrackerState.NOT_LOCKED
        with pytest.raises(MeasurementFailed, match="reflector not found"):  # lost@3: GoPosition 3
            tracker.measure(2, 20, Aim(truth[2], 10.0))
        m = tracker.measure(2, 20, Aim(truth[2], 10.0))  # the next aim finds it
        assert np.linalg.norm(m.point_mm - truth[2]) < 0.2
        nest = tracker.measure(NEST_HOLDER, 20, Aim(np.array(NEST_MM), 5.0))
        assert np.linalg.norm(nest.point_mm - NEST_MM) < 0.2 and emulator.aims == 6
        assert emulator.search_radius_mm == 5.0  # SetSearchParams followed the aim's radius
    assert cell.locate(truth[1], 1.0) == 1 and cell.locate(np.array(NEST_MM), 1.0) == NEST
    assert cell.locate(truth[1] + 50.0, 25.0) is None


def test_the_serial_tracker_accepts_and_ignores_an_aim() -> None:
    from drivers.serial_tracker import SerialTracker
    from drivers.sim import tracker_emulator

    cell = Cell(CellConfig.default())
    cell.set_joints(sample_plan(cell.config, 1, 4, samples=2).q_rad[0])
    url = tracker_emulator.bind("aim-ignored", tracker_emulator.TrackerEmulator(cell))
    with SerialTracker(url, timeout_s=0.5) as t:
        assert not t.aims
        far = Aim(np.array([1e4, 0.0, 0.0]), 1.0)  # nowhere near an SMR: a labelled holder is measured
        m = t.measure(2, 10, far)
    assert np.linalg.norm(m.point_mm - cell.reflectors_mm()[2]) < 0.3


def _clocked_engine(plan: object, cell: Cell, state: CampaignState, now: list[float],
                    stop_after: int | None = None) -> Engine:
    """An engine on the aiming fakes whose clock advances 50 s with every visit done (a checkpoint)."""
    done = [0]

    def tick(rec: Record) -> None:
        if rec.topic == CHECKPOINT and rec.data.get("visit") is not None:
            now[0] += 50.0
            done[0] += 1
            if stop_after is not None and done[0] == stop_after:
                raise KeyboardInterrupt

    return Engine(plan, FakeRobot(cell), FakeTracker(cell, aims=True), [tick], RunOptions(), state,
                  model=cell.model, clock=lambda: now[0])


def test_every_m_min_checks_come_by_the_run_clock_and_at_once_after_an_overdue_resume() -> None:
    cell = Cell(CellConfig.default())
    plan = sample_plan(cell.config, 1, 4, samples=2, settle_s=0.0, drift_check="every:2-min")
    V = len(plan.visit_pose)
    assert V >= 8
    now, state = [1.7e9], CampaignState()
    engine = _clocked_engine(plan, cell, state, now, stop_after=5)
    with engine.robot, engine.tracker:
        assert engine.run().reason is StopReason.INTERRUPTED
    # 50 s a visit, a check every 120 s: before visit 0 (the baseline) and visit 3 (150 s on)
    assert [r["before_visit"] for r in state.drift.values()] == [0, 3]
    now[0] += 600.0  # the campaign waited 10 min: overdue, the resumed run checks first
    engine = _clocked_engine(plan, cell, state, now)
    with engine.robot, engine.tracker:
        result = engine.run()
    assert result.finished and result.poses_complete == plan.n_poses
    before = [r["before_visit"] for r in state.drift.values()]
    want = [0, 3, 5, *range(8, V, 3), V]  # the resume's first (at once), then every 3 visits, the end
    assert before == want, (before, V)
    times = [r["time_ns"] / 1e9 for r in state.drift.values()]
    assert times[2] - times[1] == pytest.approx(700.0)  # visits 3, 4 done, then the 10-minute wait


def test_a_timed_campaign_stopped_before_its_closing_check_is_not_complete_until_a_resume_does_it(
        tmp_path: Path) -> None:
    """Stopped (injected Ctrl-C) right after its last visit was recorded: the session is partial with no
    visit left, the resume does the closing drift check only, and only then is the campaign complete."""
    cell = Cell(CellConfig.default())
    plan = sample_plan(cell.config, 1, 4, samples=2, settle_s=0.0, drift_check="every:2-min")
    V = len(plan.visit_pose)
    now = [1.7e9]

    def tick(rec: Record) -> None:
        if rec.topic == CHECKPOINT and rec.data.get("visit") is not None:
            now[0] += 50.0
            if rec.data["visit"] == V - 1 and now[0] < 2e9:
                now[0] = 2e9
                raise KeyboardInterrupt  # after the last visit is on disk, before the closing check

    d = tmp_path / "s"
    out = run_session(d, "fake", "fake", plan=plan, cell=cell, subscribers=(tick,), clock=lambda: now[0])
    assert out.result is not None and out.result.interrupted and out.result.poses_complete == plan.n_poses
    info = session.info(d)
    assert info["status"] == "partial" and info["visits_todo"] == 0
    assert not info["drift"]["closing_check_done"]
    assert V not in [r["before_visit"] for r in session.Session.open(d).read().state.drift.values()]
    out = run_session(d, "fake", "fake", cell=cell, resume=True, subscribers=(tick,), clock=lambda: now[0])
    assert out.result is not None and out.result.complete and out.result.visits_done == 0, out.message
    drift = session.Session.open(d).read().state.drift
    last = drift[max(drift)]
    assert last["before_visit"] == V and last["time_ns"] == 2e18  # the check of now, by the run clock
    info = session.info(d)
    assert info["status"] == "complete" and info["drift"]["closing_check_done"]
    out = run_session(d, "fake", "fake", cell=cell, resume=True, clock=lambda: now[0])
    assert out.result is None and "nothing to resume" in out.message


def test_a_nest_needs_an_aiming_tracker_and_catches_a_drifting_one_without_moving_the_robot(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rate = np.array([30.0, -20.0, 10.0])  # mm/h; simulated time runs with the moves (time_scale 0)
    cfg = CellConfig.default().replace(nest_mm=NEST_MM, drift_mm_per_h=rate.tolist())
    plan = sample_plan(cfg, 2, 5, samples=2, settle_s=0.0, drift_check="every:1-targets",
                       drift_nest_mm=NEST_MM)
    assert plan.drift["nest_mm"] == NEST_MM and "q_deg" not in plan.drift
    with pytest.raises(UserError, match="nest SMR .*cannot aim"):
        run_session(tmp_path / "serial", "fake", "fake", plan=plan, cell=Cell(cfg))
    assert not list((tmp_path / "serial").glob("segment-*"))  # refused before anything was opened
    code, _, err = run(["run", str(tmp_path / "serial"), "--robot", "fake", "--tracker", "fake"], capsys)
    assert code == 2 and "cannot aim at" in err and len(err.strip().splitlines()) == 1, err  # bad input
    cell = Cell(cfg)
    out = run_session(tmp_path / "s", "fake", "fake://?aim=1", plan=plan, cell=cell)
    assert out.result.finished and out.result.poses_complete == plan.n_poses
    drifts = session.Session.open(tmp_path / "s").read().state.drift
    assert len(drifts) == len(plan.drift["before_visits"]) == 3
    d = np.array([r["d_mm"][0] for r in drifts.values()])
    assert drifts[0]["baseline"] and not drifts[2]["ok"]
    final = d[-1]  # the drift since the baseline, along the cell's drift direction
    cos = np.dot(final, rate) / (np.linalg.norm(final) * np.linalg.norm(rate))
    assert np.linalg.norm(final) > 0.05 and cos > 0.99
    for r in list(drifts.values())[1:]:  # the robot did not move for the nest: it is where the visit left it
        last = plan.q_rad[int(plan.visit_pose[r["before_visit"] - 1])]
        assert r["nest_mm"] == NEST_MM and np.abs(np.radians(r["q_deg"]) - last).max() < 1e-3


def _serve_cell(cell_file: Path, host: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "collector", "sim", "cell", "--host", host, "--cell",
                             str(cell_file), "--tracker", "tpi", "--tpi-port", "7701"], cwd=REPO, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert line.startswith("tracker tpi://"), proc.stderr.read() if proc.poll() is not None else line
    assert proc.stdout.readline().startswith("robot ur://")
    return proc


def test_a_campaign_through_sim_cell_aims_catches_nest_drift_and_records_a_wrong_aim(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """`localcal run --tracker tpi://…` against `sim cell --tracker tpi`, in their own processes: every SMR
    aimed from the plan; the nest checks catch the cell's drift; a plan whose tracker pose is 40 mm off
    aims where no SMR is ("reflector not found", every visit recorded as skipped, nothing else), and the
    same plan searched wider (--aim-radius-mm 80) on --resume measures the poses of the drift-free run."""
    pytest.importorskip("rtde_control")
    cell_file = tmp_path / "cell.toml"
    cell_file.write_text(f"[tracker]\nnest_mm = {NEST_MM}\ndrift_mm_per_h = [40.0, 0.0, 0.0]\n"
                         "[motion]\nsettle_s = 0.0\n")
    a = tmp_path / "nest"
    code, _, err = run(["plan", "--sample-targets", "1", "--seed", "2", "--cell", str(cell_file), "--samples",
                        "4", "--settle-s", "0", "--drift-check", "every:1-targets", "--drift-nest",
                        ",".join(map(str, NEST_MM)), "-o", str(a)], capsys)
    assert code == 0, err
    cfg = CellConfig.load(cell_file)
    Y = se3.make(np.eye(3), [40.0, 0.0, 0.0]) @ Cell(cfg).Y  # the tracker pose, 40 mm off along base x
    pose = [*Y[:3, 3], *np.degrees(se3.rotvec_of(Y[:3, :3]))]
    targets = tmp_path / "targets.csv"
    plan_a = session.Session.open(a).plan
    write_targets(targets, plan_a)
    b = tmp_path / "wrong"
    code, _, err = run(["plan", str(targets), "--robot", "ur10", "--tracker-pose", ",".join(map(str, pose)),
                        "--samples", "4", "--settle-s", "0", "-o", str(b)], capsys)
    assert code == 0, err
    host = f"127.{30 + os.getpid() % 200}.9.{7 + os.getpid() % 200}"
    proc = _serve_cell(cell_file, host)
    try:
        base = ["--robot", f"ur://{host}", "--tracker", f"tpi://{host}:7701"]
        r = subprocess.run([sys.executable, "-m", "collector", "run", str(a), *base], cwd=REPO, env=ENV,
                           capture_output=True, text=True, timeout=90)
        assert r.returncode == 0 and "campaign complete" in r.stdout, r.stderr[-800:]
        r = subprocess.run([sys.executable, "-m", "collector", "run", str(b), *base, "--aim-radius-mm", "20"],
                           cwd=REPO, env=ENV, capture_output=True, text=True, timeout=90)
        assert "skipped" in r.stdout + r.stderr, r.stderr[-800:]
        info = session.info(b)
        assert info["status"] != "complete" and not session.Session.open(b).read().state.smr
        r = subprocess.run([sys.executable, "-m", "collector", "run", str(b), *base, "--aim-radius-mm", "80",
                            "--resume"], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=90)
        assert r.returncode == 0 and "campaign complete" in r.stdout, r.stderr[-800:]
    finally:
        stop_process(proc)
    skips = [e for e in session.Session.open(b).read().events if e.get("kind") == "skip"
             and e.get("segment", "").startswith("segment-0")]
    assert len(skips) == len(plan_a.visit_pose) and all("reflector not found within 20 mm" in e["detail"]
                                                        for e in skips)
    drifts = session.Session.open(a).read().state.drift
    assert len(drifts) == 2 and not drifts[1]["ok"] and drifts[1]["d_mm"][0][0] > 0.05
    got, want = session.read_poses(b).smr_mm, session.read_poses(a).smr_mm
    assert got.shape == want.shape
    diff = got - want  # the same SMRs; the cell drifted on between the runs, by about the same everywhere
    assert np.abs(diff).max() < 3.0 and np.abs(diff - diff.mean(axis=(0, 1))).max() < 0.3
