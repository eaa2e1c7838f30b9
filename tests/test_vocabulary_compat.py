"""The probe kind and the robot mode are enums (drivers.base.TrackerMode, RobotMode) inside, and the very
words they were before in plans, sessions and recordings: a plan written with the words loads, and what a
run records reads back as the same plain strings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from calib.plan import load_plan, save_plan
from collector.campaign import session
from collector.campaign.planning import Options, sample_plan, summary
from collector.campaign.runner import run_session
from collector.errors import UserError
from drivers.base import RobotMode, TrackerMode
from drivers.fake import FakeRobot
from drivers.sim.cell import Cell, CellConfig
from drivers.tpi.client import TpiTracker
from drivers.ur.robot import _robot_mode

pytestmark = pytest.mark.sim


def test_the_probe_word_becomes_a_tracker_mode_and_plans_keep_the_word(tmp_path: Path) -> None:
    assert Options(probe="6dof").capped().probe is TrackerMode.POSE_6DOF
    assert Options().capped().probe is TrackerMode.POINT_3D
    with pytest.raises(UserError, match="--probe must be one of 3d, 6dof, got '5dof'"):
        Options(probe="5dof").capped()
    cfg = CellConfig.default()
    plan = sample_plan(cfg, 1, 2, samples=2, probe="6dof", smrs=1)
    path = save_plan(plan, tmp_path / "plan.json")
    assert json.loads(path.read_text())["probe"] == {"kind": "6dof"}  # the word, as before
    old = json.loads(path.read_text())  # a plan file as the earlier version wrote it: words only
    (tmp_path / "old.json").write_text(json.dumps(old))
    again = load_plan(tmp_path / "old.json")
    assert again.sixdof and summary(again)["probe"] is TrackerMode.POSE_6DOF
    assert TpiTracker("127.0.0.1", mode="6dof").mode is TrackerMode.POSE_6DOF
    with pytest.raises(ValueError, match="mode must be one of 3d, 6dof, got '5dof'"):
        TpiTracker("127.0.0.1", mode="5dof")


def test_a_session_records_the_plain_words_and_reads_them_back(tmp_path: Path) -> None:
    cell = Cell(CellConfig.default())
    plan = sample_plan(cell.config, 1, 2, samples=2, settle_s=0.0)
    d = tmp_path / "s"
    assert run_session(d, "fake", "fake", plan=plan, cell=cell).result.complete
    info = session.info(d)
    assert info["probe"] == "3d" and '"probe": "3d"' in json.dumps(info)
    start = next(e for e in session.Session.open(d).read().events if e["kind"] == "start")
    assert type(start["probe"]) is str and start["probe"] == "3d"  # the recording holds the word
    assert "probe" not in json.loads((d / "plan.json").read_text())  # SMR plans: no entry, as before
    robot = FakeRobot(cell)
    with robot:
        st = robot.status()
        assert st.mode is RobotMode.IDLE and json.dumps(st.mode) == '"idle"'
        assert robot.info().controller_state in (RobotMode.IDLE, RobotMode.RUNNING)
    assert robot.status().mode is RobotMode.DISCONNECTED
    assert _robot_mode(7) is RobotMode.RUNNING and _robot_mode(3) is RobotMode.POWER_OFF
    assert _robot_mode(42) is RobotMode.UNKNOWN  # a controller newer than the RTDE guide we know
