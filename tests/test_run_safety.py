"""`localcal run` as an operator meets it: confirmation of a real robot, the plan checked again, the stop
reasons of the controller and of the prompt, recoverable faults counted, plain progress off a terminal."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_campaign import CFG, make_plan

from calib.plan import save_plan
from collector.campaign import session
from collector.campaign.engine import Engine
from collector.campaign.records import Record
from collector.campaign.runner import run_session
from drivers.base import Measurement, MeasurementOverdue, ProgramStopped
from drivers.fake import FakeRobot, FakeTracker
from drivers.sim.cell import Cell

ROOT = Path(__file__).resolve().parents[1]


def localcal(*args: str, stdin: int | None = subprocess.DEVNULL, timeout: float = 120
             ) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "collector", *args], cwd=ROOT, stdin=stdin,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture()
def small_plan(tmp_path: Path) -> Path:
    return save_plan(make_plan(2, n_fiducials=4), tmp_path / "plan.json")


def test_a_real_robot_is_never_driven_without_a_confirmation(tmp_path: Path, small_plan: Path) -> None:
    d = tmp_path / "s"
    # .invalid never resolves: were the confirmation skipped, the connection would fail, not reach a robot
    r = localcal("run", str(d), "--plan", str(small_plan), "--robot", "ur://real-robot.invalid",
                 "--tracker", "fake")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "only --yes confirms" in r.stderr, r.stderr
    assert not list(d.glob("segment-*"))  # refused before the first connection: nothing recorded
    r = localcal("run", "--help")
    assert "--yes" in r.stdout and "--force" in r.stdout


def test_end_of_input_at_a_prompt_stops_the_campaign_as_ctrl_c_does(tmp_path: Path, small_plan: Path) -> None:
    d = tmp_path / "s"
    r = localcal("run", str(d), "--plan", str(small_plan), "--robot", "fake", "--tracker", "fake",
                 "--smr", "manual")
    assert r.returncode == 1, r.stderr
    assert r.stdout == ""  # prompts, progress and the summary are on stderr
    first = [ln for ln in r.stderr.splitlines() if ln.startswith(">>> ")]
    assert first == [">>> pose 0 (target 0, fiducial 0): put the SMR in holder 1, press Enter"]
    assert "end of input at the prompt" in r.stderr and "--resume" in r.stderr
    info = session.info(d)
    assert info["segments"][-1]["stop_reason"] == "end_of_input"


def test_off_a_terminal_progress_is_one_plain_line_per_target(tmp_path: Path, small_plan: Path) -> None:
    d = tmp_path / "s"
    r = localcal("run", str(d), "--plan", str(small_plan), "--robot", "fake", "--tracker", "fake")
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("target ")]
    assert [ln.split()[1] for ln in lines] == ["0", "1"], r.stderr
    assert "10 poses complete" in lines[-1] and "reconnects 0" in lines[-1]
    assert max(map(len, lines)) > 80  # never cut to a console width
    assert "\x1b[" not in r.stderr  # no terminal control codes in a log


def test_a_forced_plan_runs_only_with_force_and_says_its_failures(tmp_path: Path) -> None:
    targets = tmp_path / "targets.csv"
    targets.write_text("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n"
                       "0,43.17,-112.63,-23.47,138.21,-44.87,75.92\n")
    d = tmp_path / "s"
    behind = "--tracker-pose=-2500,-1000,600,0,0,0"  # a tracker behind the plate: every SMR faces away
    r = localcal("plan", str(targets), "--robot", "ur10", behind, "-o", str(d))
    assert r.returncode == 2 and "incidence" in r.stderr, r.stderr
    assert localcal("plan", str(targets), "--robot", "ur10", behind, "-o", str(d), "--force").returncode == 0
    r = localcal("run", str(d), "--robot", "fake", "--tracker", "fake")
    assert r.returncode == 2 and "fails its checks" in r.stderr and "--force" in r.stderr, r.stderr
    assert not list(d.glob("segment-*"))
    r = localcal("run", str(d), "--robot", "fake", "--tracker", "fake", "--force")
    assert r.returncode == 0, r.stderr  # (the simulated tracker sees through the robot)
    assert "warning: run with a failed plan check (--force)" in r.stderr
    assert list(d.glob("segment-*"))


def test_a_hand_edited_plan_is_refused_before_motion(tmp_path: Path, small_plan: Path) -> None:
    d = tmp_path / "s"
    r = localcal("run", str(d), "--plan", str(small_plan), "--robot", "fake", "--tracker", "fake")
    assert r.returncode == 0, r.stderr
    doc = json.loads((d / "plan.json").read_text())
    doc["envelope"]["q_max_deg"] = [v + 20 for v in doc["envelope"]["q_max_deg"]]
    e = tmp_path / "e"
    e.mkdir()
    (e / "plan.json").write_text(json.dumps(doc))
    r = localcal("run", str(e), "--robot", "fake", "--tracker", "fake")
    assert r.returncode == 2 and "was changed after planning" in r.stderr, r.stderr
    assert not list(e.glob("segment-*"))


class _StoppedAtPendant(FakeRobot):
    """The operator presses Stop on the pendant while the third move runs."""

    def __init__(self, cell: Cell) -> None:
        super().__init__(cell)
        self.moves = 0

    def move_joints(self, q_rad, speed_rad_s, accel_rad_s2, timeout_s=60.0):  # noqa: ANN001
        self.moves += 1
        if self.moves == 3:
            raise ProgramStopped("the program was stopped at the controller (pendant or dashboard Stop)")
        return super().move_joints(q_rad, speed_rad_s, accel_rad_s2, timeout_s)


class _Reconnecting(FakeRobot):
    """Re-establishes its link before every second move (as URRobot does after a dropped link)."""

    def __init__(self, cell: Cell) -> None:
        super().__init__(cell)
        self.reconnects = 0
        self.moves = 0

    def move_joints(self, q_rad, speed_rad_s, accel_rad_s2, timeout_s=60.0):  # noqa: ANN001
        self.moves += 1
        self.reconnects += self.moves % 2 == 0
        return super().move_joints(q_rad, speed_rad_s, accel_rad_s2, timeout_s)


class _RetryingTracker(FakeTracker):
    """Every measurement needed two retried lines (as the serial client reports them)."""

    def measure(self, holder: int, n_samples: int = 50) -> Measurement:
        m = super().measure(holder, n_samples)
        return dataclasses.replace(m, faults=("line 3: bad checksum", "line 9: bad checksum"))


def _run(robot: FakeRobot, tracker: FakeTracker, n_fiducials: int = 2) -> tuple:
    plan = make_plan(1, n_fiducials=n_fiducials)
    recs: list[Record] = []
    robot.connect()
    tracker.connect()
    res = Engine(plan, robot, tracker, (recs.append,), model=robot.cell.model).run()
    return res, [r.data for r in recs if r.topic == "/event"]


def test_a_stop_at_the_pendant_is_an_operator_stop_recorded_as_such() -> None:
    cell = Cell(CFG)
    res, events = _run(_StoppedAtPendant(cell), FakeTracker(cell))
    assert res.reason == "stopped_at_controller" and res.detail.startswith("stopped at the controller")
    assert not res.finished and res.poses_complete == 2
    assert events[-1]["kind"] == "stop" and events[-1]["reason"] == "stopped_at_controller"


def test_retried_tracker_lines_and_reconnects_are_events_and_counts() -> None:
    cell = Cell(CFG)
    res, events = _run(_Reconnecting(cell), _RetryingTracker(cell))
    n_poses = 3
    assert res.complete and res.faults == 0
    assert res.tracker_faults == 2 * 3 * n_poses
    assert sum(e["kind"] == "tracker_fault" for e in events) == 3 * n_poses
    assert res.reconnects == 1 == sum(e["kind"] == "reconnect" for e in events)


class _Babbling(FakeTracker):
    """Talks without measuring: every measurement misses its deadline."""

    def __init__(self, cell: Cell) -> None:
        super().__init__(cell)
        self.calls = 0

    def measure(self, holder: int, n_samples: int = 50) -> Measurement:
        self.calls += 1
        raise MeasurementOverdue("tracker: deadline of 1.2 s passed with 0 of 4 valid samples",
                                 ("noise",) * 5, 1.2)


def test_a_tracker_missing_its_deadlines_stops_the_campaign_without_retries() -> None:
    cell = Cell(CFG)
    tracker = _Babbling(cell)
    res, events = _run(FakeRobot(cell), tracker)
    assert res.reason == "tracker_unresponsive" and "2 measurements in a row" in res.detail
    assert tracker.calls == 2 and list(res.skipped) == [0]  # no retries: visit 0 skipped, visit 1 stops


def test_build_of_a_session_with_another_model_needs_force(tmp_path: Path, small_plan: Path) -> None:
    d = tmp_path / "s"
    assert localcal("run", str(d), "--plan", str(small_plan), "--robot", "fake", "--tracker", "fake"
                    ).returncode == 0
    out = tmp_path / "t.json"
    r = localcal("build", str(d), "--robot", "ur5e", "-o", str(out))
    assert r.returncode == 2 and "planned and measured for ur10" in r.stderr and not out.exists()
    r = localcal("build", str(d), "--robot", "ur10", "-o", str(out))
    assert r.returncode == 0, r.stderr


def test_correct_writes_a_csv_that_starts_with_its_header(tmp_path: Path) -> None:
    from collector.services.offline import write_corrections

    out = tmp_path / "c.csv"
    write_corrections({"warnings": ["pose 1 lies outside every local domain"],
                       "poses": [{"x_mm": 1.0, "entry": 3}]}, out)
    assert out.read_text().splitlines() == ["x_mm,entry", "1.000000000,3"]


def test_a_plan_for_another_model_is_refused_by_what_the_controller_reports(tmp_path: Path) -> None:
    from test_campaign import targets

    from calib.kinematics import RobotModel
    from collector.errors import UserError
    from collector.services.demo import plan_for_targets

    ur5e = RobotModel.load("ur5e")  # six joints, like the UR10 of the cell: only the model tells them apart
    plan = plan_for_targets(ur5e, targets(1), n_fiducials=2)
    with pytest.raises(UserError, match="the plan is for ur5e, but the controller at fake reports a ur10"):
        run_session(tmp_path / "s", "fake", "fake", plan=plan, cell=Cell(CFG), force=True)
    assert not list((tmp_path / "s").glob("segment-*"))


ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\r")


def test_at_a_terminal_each_prompt_has_its_own_line_and_ctrl_d_stops(tmp_path: Path, small_plan: Path
                                                                       ) -> None:
    """--smr manual in a pseudo-terminal: the progress bar pauses for each prompt, which starts a line of its
    own and names the pose and holder; Enter answers it, Ctrl-D (end of input) stops the campaign."""
    master, slave = os.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "collector", "run", str(tmp_path / "s"), "--plan",
                             str(small_plan), "--robot", "fake", "--tracker", "fake", "--smr", "manual"],
                            cwd=ROOT, stdin=slave, stdout=slave, stderr=slave, start_new_session=True,
                            env={**os.environ, "COLUMNS": "120"})
    os.close(slave)
    out = bytearray()

    def screen_until(pattern: str, timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = ANSI.sub("", out.decode(errors="replace"))
            if re.search(pattern, text):
                return text
            if select.select([master], [], [], 0.1)[0]:
                try:
                    out.extend(os.read(master, 65536))
                except OSError:
                    break
        raise AssertionError(f"no {pattern!r} on the terminal: {ANSI.sub('', out.decode(errors='replace'))}")

    try:
        for h in (1, 2):
            text = screen_until(rf"(?m)^>>> pose 0 \(target 0, fiducial 0\): put the SMR in holder {h}, "
                                r"press Enter")
            os.write(master, b"\n")
        text = screen_until(r"(?m)^>>> pose 0 \(target 0, fiducial 0\): put the SMR in holder 3")
        os.write(master, b"\x04")  # Ctrl-D: end of input
        text = screen_until(r"--resume")
        assert proc.wait(timeout=30) == 1
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    assert "end of input at the prompt" in text
    assert session.info(tmp_path / "s")["segments"][-1]["stop_reason"] == "end_of_input"
