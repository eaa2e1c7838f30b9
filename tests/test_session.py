"""Session folders: truncated recordings keep every complete pose; corrupt files are one line, exit 2."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from collector.campaign import session
from collector.campaign.mcap_io import read_segment, read_stream
from collector.campaign.runner import run_session
from collector.demo import choose_targets, plan_for_targets
from drivers.sim.cell import Cell, CellConfig


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished session of 4 poses (1 target, 3 fiducials), 2 samples per SMR."""
    import numpy as np

    cell = Cell(CellConfig.default())
    plan = plan_for_targets(cell.model, choose_targets(cell, 1, np.random.default_rng(2)), n_fiducials=3,
                            samples=2)
    d = tmp_path_factory.mktemp("small") / "s"
    assert run_session(d, "fake", "fake", plan=plan, cell=cell).result.finished
    return d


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
