"""Session folders: truncated recordings keep every complete pose; corrupt files are one line, exit 2."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
from helpers import small_session

from collector.campaign import session
from collector.campaign.mcap_io import read_segment, read_stream
from collector.campaign.runner import run_session
from collector.services.demo import choose_targets, plan_for_targets
from drivers.sim.cell import Cell, CellConfig


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished session of 4 poses (1 target, 3 fiducials), 2 samples per SMR."""
    return small_session(tmp_path_factory.mktemp("small") / "s")


def test_a_recording_cut_at_every_byte_of_its_last_pose_keeps_all_earlier_poses(small: Path) -> None:
    path = small / "segment-0001.mcap"
    data = path.read_bytes()
    seg = read_segment(path)
    assert seg.finished and not seg.cut
    last_visit = max(i for i, r in enumerate(seg.records) if r.topic == "/joints")
    start = seg.record_ends[last_visit - 1]  # the last pose's records begin here
    end_of_pose = seg.record_ends[max(i for i, r in enumerate(seg.records) if r.topic == "/pose")]
    seen = set()
    # every byte of the last pose's records, then every 13th byte of the summary and footer
    for cut in [*range(start, end_of_pose + 1), *range(end_of_pose + 1, len(data), 13)]:
        s = read_stream(io.BytesIO(data[:cut]), path, cut)
        rec = session.merge([s], 4)
        complete = [p for p in range(4) if rec.state.complete(p)]
        assert complete[:3] == [0, 1, 2], cut  # every earlier pose recovered, at every offset
        assert s.finished or "cut at byte" in s.cut
        assert s.complete_bytes <= cut
        seen.add(len(complete))
        if cut >= end_of_pose:
            assert complete == [0, 1, 2, 3]
    assert seen == {3, 4}


def test_verify_and_info_report_a_cut_segment_and_resume_continues(small: Path, tmp_path: Path) -> None:
    import shutil

    d = tmp_path / "s"
    shutil.copytree(small, d)
    seg = d / "segment-0001.mcap"
    data = seg.read_bytes()
    cut = read_segment(seg).record_ends[20] + 7  # in the middle of a record
    seg.write_bytes(data[:cut])
    v = session.verify(d)
    assert not v["ok"] and v["segments"][0]["complete_bytes"] < cut
    assert f"cut at byte {v['segments'][0]['complete_bytes']} of {cut}" in v["segments"][0]["cut"]
    n = v["poses_complete"]
    assert 0 < n < 4
    info = session.info(d)
    assert info["segments"][0]["stop_reason"] == "killed (no stop record)" and info["status"] == "partial"
    out = run_session(d, "fake", "fake", resume=True, cell=Cell(CellConfig.default()))
    assert out.result.finished and out.result.poses_complete == 4
    assert [p.name for p in session.Session.open(d).segment_paths()] == ["segment-0001.mcap",
                                                                         "segment-0002.mcap"]
    assert session.verify(d)["duplicates_ignored"] == 0


@pytest.mark.parametrize("what, content, message", [
    ("plan.json", "{not json", "plan.json: invalid JSON at line 1"),
    ("plan.json", json.dumps({"schema": "other"}), "not a localcal plan"),
    ("session.json", "\x00\x01garbage", "session.json: not a valid session file"),
    ("session.json", json.dumps({"schema": "localcal.table"}), "not a localcal session file"),
])
def test_a_corrupt_plan_or_session_file_is_one_line_and_exit_2(small: Path, tmp_path: Path, capsys,
                                                               what: str, content: str, message: str) -> None:
    import shutil

    from collector.cli import main

    d = tmp_path / "s"
    shutil.copytree(small, d)
    (d / what).write_text(content)
    build = ["build", str(d), "--robot", "ur10", "-o", str(tmp_path / "t.json")]
    for cmd in (["session", "info", str(d)], ["session", "verify", str(d)], build):
        with pytest.raises(SystemExit) as e:
            main(cmd)
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and err.startswith("localcal: error: ") and message in err
        assert "\n" not in err


def test_a_plan_changed_after_the_recordings_began_is_refused(small: Path, tmp_path: Path) -> None:
    import shutil

    from collector.errors import UserError

    d = tmp_path / "s"
    shutil.copytree(small, d)
    plan = json.loads((d / "plan.json").read_text())
    plan["samples"] = 7
    (d / "plan.json").write_text(json.dumps(plan))
    with pytest.raises(UserError, match="plan.json: changed since its recordings began"):
        session.Session.open(d)


def test_verify_exits_1_saying_what_is_wrong_and_0_when_all_is_well(small: Path, tmp_path: Path,
                                                                     capsys) -> None:
    import shutil

    from helpers import run

    code, out, err = run(["session", "verify", str(small)], capsys)
    assert code == 0 and not err and "4 of 4 poses complete" in out
    d = tmp_path / "s"
    shutil.copytree(small, d)
    seg = d / "segment-0001.mcap"
    seg.write_bytes(seg.read_bytes()[:read_segment(seg).record_ends[12] + 3])
    for argv in (["session", "verify", str(d)], ["session", "verify", str(d), "--json"]):
        code, out, err = run(argv, capsys)
        assert code == 1, argv
        assert err.startswith("localcal: verify: segment-0001.mcap: cut at byte") and "--repair" in err
    assert json.loads(out)["ok"] is False and len(json.loads(out)["problems"]) == 2


def test_info_on_a_hand_edited_plan_still_reports_and_says_how_to_recover(small: Path, tmp_path: Path,
                                                                          capsys) -> None:
    import shutil

    from helpers import run

    d = tmp_path / "s"
    shutil.copytree(small, d)
    plan = json.loads((d / "plan.json").read_text())
    plan["samples"] = 7
    (d / "plan.json").write_text(json.dumps(plan))
    meta = (d / "session.json").read_bytes()
    code, out, err = run(["session", "info", str(d)], capsys)
    assert code == 0 and "4 of 4 poses complete" in out
    assert err.startswith("localcal: warning: ") and "changed since its recordings began" in err
    assert "restore the original plan file" in err and "`localcal plan ... -o NEW_SESSION`" in err
    assert "--force" in err and err.count("\n") == 1
    code, _, err = run(["session", "verify", str(d)], capsys)
    assert code == 1 and "changed since its recordings began" in err
    assert (d / "session.json").read_bytes() == meta  # read-only: nothing written back
    with pytest.raises(session.UserError, match="restore the original plan file"):
        run_session(d, "fake", "fake", resume=True, cell=Cell(CellConfig.default()))


def test_info_counts_skipped_visits_as_to_do_and_shows_faults_tracker_retries_reconnects(
        tmp_path: Path, capsys) -> None:
    import numpy as np
    from helpers import run

    from collector.campaign.engine import Engine, RunOptions
    from collector.campaign.mcap_io import SegmentWriter
    from drivers.base import MeasurementFailed
    from drivers.fake import FakeRobot, FakeTracker

    cell = Cell(CellConfig.default())
    plan = plan_for_targets(cell.model, choose_targets(cell, 1, np.random.default_rng(2)), n_fiducials=5,
                            samples=2)  # 6 poses, one visit each
    s = session.Session.create(tmp_path / "s", plan)
    engine: list[Engine] = []

    class Flaky(FakeTracker):
        """Fails every measurement at poses 1 and 4; reports 2 retried line faults at pose 2 (as the
        engine does for tracker-line garbage it recovered from) and a robot reconnect before pose 3."""

        def measure(self, holder: int, n_samples: int = 50):
            p = int(np.flatnonzero(np.all(np.isclose(plan.q_rad, cell.actual_joints()), axis=1))[0])
            if p in (1, 4):
                raise MeasurementFailed(f"holder {holder}: tracker reports beam_broken")
            if p == 2 and holder == 1:
                engine[0].event("tracker_fault", "2 garbled replies, retried", count=2, pose=p)
            if p == 3 and holder == 1:
                engine[0].event("reconnect", "robot link re-established", device="robot")
            return super().measure(holder, n_samples)

    robot, tracker = FakeRobot(cell), Flaky(cell)
    robot.connect()
    tracker.connect()
    w = SegmentWriter(s.next_segment_path(), {"file": "segment-0001.mcap"})
    engine.append(Engine(plan, robot, tracker, (w,), RunOptions(retries=0), model=cell.model))
    res = engine[0].run()
    w.close()
    assert res.finished and sorted(res.skipped) == [1, 4]
    d = session.info(s.folder)
    assert d["status"] == "partial" and d["poses_complete"] == 4 and d["visits_todo"] == 2
    assert [x["visit"] for x in d["skipped"]] == [1, 4]
    assert d["counts"] == {"faults": 2, "skips": 2, "tracker_faults_retried": 2, "reconnects": 1}
    assert {f["kind"] for f in d["faults"]} == {"fault", "skip", "tracker_fault", "reconnect"}
    code, out, _ = run(["session", "info", str(s.folder)], capsys)
    assert code == 0 and "partial, 4 of 6 poses complete, 2 visits to do (2 of them skipped" in out
    assert "faults 2, skipped visits 2, tracker faults retried 2, robot reconnects 1" in out


def test_the_tf_of_a_recorded_session_is_one_tree_joining_flange_and_plate(tmp_path: Path) -> None:
    """With the plan's tracker pose and the session's calibration, base -> tracker -> plate and base ->
    flange -> plate_calibrated land on the same plate pose (an error-free cell: they must agree)."""
    import shutil

    import numpy as np
    from mcap.reader import make_reader
    from scipy.spatial.transform import Rotation

    from calib import evaluation, table
    from calib.kinematics import RobotModel
    from collector.campaign.engine import Engine
    from collector.campaign.mcap_io import SegmentWriter
    from collector.campaign.records import tracker_in_base
    from drivers.fake import FakeRobot, FakeTracker

    cfg = CellConfig.default().replace(
        joint_offset_std_deg=0.0, link_length_std_mm=0.0, twist_std_deg=0.0, compliance_deg_per_nm=0.0,
        repeatability_mm=0.0, point_noise_mm=0.0, ppm=0.0, sample_noise_mm=0.0)
    cell = Cell(cfg)
    plan = plan_for_targets(cell.model, choose_targets(cell, 2, np.random.default_rng(4)), n_fiducials=16,
                            samples=2)
    rv = np.degrees(Rotation.from_matrix(cell.Y[:3, :3]).as_rotvec())
    plan.extra["tracker_pose"] = [*cell.Y[:3, 3], *rv]  # as `localcal plan --tracker-pose` records it
    for extra in ({"tracker_pose": plan.extra["tracker_pose"]},
                  {"tracker_position_mm": cfg.tracker_position_mm, "tracker_rpy_deg": cfg.tracker_rpy_deg},
                  {"tracker_in_base": {"t_mm": list(cell.Y[:3, 3]), "rotvec_deg": list(rv)}}):
        np.testing.assert_allclose(tracker_in_base(extra), cell.Y, atol=1e-9)
    for extra in ({}, {"tracker_position_mm": [1, 2, 3]}, {"tracker_pose": "2200,400"}):
        assert tracker_in_base(extra) is None  # a position alone is not a pose; free-form junk is no pose

    # a first campaign and its calibration table, kept in the session folder
    a = tmp_path / "a"
    assert run_session(a, "fake", "fake", plan=plan, cell=Cell(cfg)).result.complete
    ps = session.read_poses(a)
    t, _ = evaluation.build_and_compare(ps, RobotModel.load("ur10"), ps.meta["plate"], provenance="x")
    b = session.Session.create(tmp_path / "b", plan)
    table.save(t, b.folder / "table.json")
    assert session.Session.open(a).calibration_mm() is None
    X = b.calibration_mm()
    np.testing.assert_allclose(X, cell.X, atol=1e-3)

    # a campaign recorded with the plan and the calibration: one tree, rooted at base
    robot, tracker = FakeRobot(cell), FakeTracker(cell)
    robot.connect()
    tracker.connect()
    path = b.next_segment_path()
    w = SegmentWriter(path, {"file": path.name}, plan=b.plan, calibration_mm=X)
    assert Engine(b.plan, robot, tracker, (w,), model=cell.model).run().complete
    w.close()
    with open(path, "rb") as f:
        tfs = [json.loads(m.data) for _s, c, m in make_reader(f).iter_messages() if c.topic == "/tf"]
    parents: dict[str, set[str]] = {}
    for tf in tfs:
        parents.setdefault(tf["child_frame_id"], set()).add(tf["parent_frame_id"])
    assert all(len(p) == 1 for p in parents.values()), parents  # each frame has one parent
    roots = {p for ps_ in parents.values() for p in ps_} - set(parents)
    assert roots == {"base"} and set(parents) == {"flange", "tracker", "plate", "plate_calibrated"}

    def pose(tf: dict) -> np.ndarray:
        T = np.eye(4)
        r, t_ = tf["rotation"], tf["translation"]
        T[:3, :3] = Rotation.from_quat([r["x"], r["y"], r["z"], r["w"]]).as_matrix()
        T[:3, 3] = [1000.0 * t_[k] for k in "xyz"]
        return T

    static = {tf["child_frame_id"]: pose(tf) for tf in tfs[:2]}
    assert set(static) == {"tracker", "plate_calibrated"}  # written first, at the segment's start
    by_time: dict[tuple, dict[str, np.ndarray]] = {}
    for tf in tfs[2:]:
        at = (tf["timestamp"]["sec"], tf["timestamp"]["nsec"])
        by_time.setdefault(at, {})[tf["child_frame_id"]] = pose(tf)
    pairs = [v for v in by_time.values() if {"flange", "plate"} <= set(v)]
    assert len(pairs) == plan.n_poses
    for v in pairs:
        via_tracker = static["tracker"] @ v["plate"]
        via_flange = v["flange"] @ static["plate_calibrated"]
        assert np.abs(via_tracker[:3, 3] - via_flange[:3, 3]).max() < 0.01  # mm
        assert np.abs(via_tracker[:3, :3] - via_flange[:3, :3]).max() < 1e-5
    shutil.rmtree(a)


def test_the_foxglove_layout_shows_the_recorded_frames_and_joints() -> None:
    from collector.campaign.records import BASE, FLANGE, JSON_SCHEMAS, PLATE, TRACKER

    doc = json.loads((Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())
    panels = doc["configById"]
    three_d = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert three_d["followTf"] == BASE
    assert {f"frame:{f}" for f in (BASE, FLANGE, TRACKER, PLATE)} <= set(three_d["transforms"])
    plot = next(v for k, v in panels.items() if k.startswith("Plot!"))
    fields = {p["value"].split("[")[0] for p in plot["paths"]}
    assert fields == {"/joints.q_act_deg"} and "q_act_deg" in JSON_SCHEMAS["/joints"]["properties"]
    ids = json.dumps(doc["layout"])
    assert all(k in ids for k in panels)  # every configured panel is placed in the layout
