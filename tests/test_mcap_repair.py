"""Torn segments (kill -9, power cut) become complete MCAP files that standard readers read whole, with
every record the tolerant reader found; a repair interrupted at any step is finished by the next one."""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import run, small_session
from mcap.exceptions import McapError
from mcap.reader import make_reader

from calib.plan import save_plan
from collector.campaign import session
from collector.campaign.mcap_io import (
    MAGIC,
    REPAIRING,
    TORN,
    RepairFailed,
    incomplete,
    read_segment,
    repair_segment,
)
from collector.campaign.runner import run_session
from collector.services.demo import choose_targets, plan_for_targets
from drivers.sim.cell import Cell, CellConfig

LOCALCAL = [sys.executable, "-m", "collector"]


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished session of 4 poses (1 target, 3 fiducials), 2 samples per SMR."""
    return small_session(tmp_path_factory.mktemp("small") / "s")


def _stream(path: Path) -> list[tuple]:
    """(topic, log time, data) of every complete message, as the tolerant reader finds them."""
    return [(r.topic, r.time_ns, r.data) for r in read_segment(path).records]


def _standard(path: Path) -> list[tuple]:
    """The same through mcap's standard reader (make_reader: indexed, with the summary), default order."""
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, json.loads(m.data)) for _s, c, m in make_reader(f).iter_messages()]


def _no_leftovers(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if p.name.endswith((TORN, REPAIRING))]


def test_a_segment_cut_anywhere_is_repaired_into_a_complete_file_with_every_record(small: Path,
                                                                                   tmp_path: Path) -> None:
    src = small / "segment-0001.mcap"
    data = src.read_bytes()
    full = _stream(src)
    ends = read_segment(src).record_ends
    cuts = [0, 5, len(MAGIC), 40, ends[0] - 3, ends[0], ends[len(ends) // 2] + 11, ends[-1] - 1, ends[-1],
            ends[-1] + 30, len(data) - 20, len(data) - 1]
    for cut in cuts:
        path = tmp_path / "segment-0001.mcap"
        path.write_bytes(data[:cut])
        before = _stream(path)
        assert before == full[:len(before)]  # the cut kept a prefix of what was written
        with pytest.raises((McapError, struct.error, OSError)), open(path, "rb") as f:  # users saw
            list(make_reader(f).iter_messages())
        assert incomplete(path)
        r = repair_segment(path)
        assert r is not None and r["messages_kept"] == len(before), cut
        assert r["bytes_before"] == cut and 0 <= r["bytes_cut"] <= cut
        assert r["bytes_cut"] == 0 or cut not in ends  # a cut at a record boundary cuts nothing
        assert not incomplete(path) and _standard(path) == before and _stream(path) == before, cut
        assert read_segment(path).finished and _no_leftovers(tmp_path)
        assert repair_segment(path) is None  # complete now: nothing to do
        path.unlink()
    # a cut in the summary loses no message at all, and the byte count says what was cut
    path.write_bytes(data[:len(data) - 20])
    r = repair_segment(path)
    assert r["messages_kept"] == len(full) and _standard(path) == full
    assert 0 < r["bytes_cut"] <= len(data) - 20 - ends[-1]


def test_a_repair_interrupted_at_any_step_is_finished_by_the_next_one(small: Path, tmp_path: Path) -> None:
    data = (small / "segment-0001.mcap").read_bytes()
    path = tmp_path / "segment-0001.mcap"
    torn, scratch = path.with_name(path.name + TORN), path.with_name(path.name + REPAIRING)
    cut = read_segment(small / "segment-0001.mcap").record_ends[30] + 5
    path.write_bytes(data[:cut])
    want = _stream(path)

    scratch.write_bytes(b"half a rewrite")  # killed while writing the new file: the original untouched
    assert repair_segment(path)["messages_kept"] == len(want) and _no_leftovers(tmp_path)

    path.write_bytes(data[:cut])
    os.link(path, torn)  # killed after keeping the original aside, before the swap
    assert repair_segment(path)["messages_kept"] == len(want) and _no_leftovers(tmp_path)
    assert _standard(path) == want

    torn.write_bytes(data[:cut])  # killed after the swap, before the last check: checked, then removed
    r = repair_segment(path)
    assert r["resumed"] and r["messages_kept"] == len(want) and _no_leftovers(tmp_path)

    torn.write_bytes(data[:cut - 400])  # a .torn that is not what the repaired file holds: kept, error
    with pytest.raises(RepairFailed):
        repair_segment(path)
    assert torn.exists() and _standard(path) == want

    foreign = tmp_path / "segment-0002.mcap"
    foreign.write_bytes(b"PK\x03\x04 not a recording")
    assert repair_segment(foreign) is None and foreign.read_bytes() == b"PK\x03\x04 not a recording"


def _wait_for_bytes(path: Path, min_bytes: int, p: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and p.poll() is None:
        if path.exists() and path.stat().st_size > min_bytes:
            return
        time.sleep(0.02)
    raise AssertionError(f"{path.name} did not grow to {min_bytes} bytes")


@pytest.mark.timeout(120)
def test_a_run_killed_with_sigkill_is_repaired_by_verify_and_resumes_into_complete_files(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cell = Cell(CellConfig.default())
    plan = plan_for_targets(cell.model, choose_targets(cell, 1, np.random.default_rng(3)), n_fiducials=16,
                            samples=4)
    plan_file = save_plan(plan, tmp_path / "plan.json")
    cell_file = tmp_path / "cell.toml"
    cell_file.write_text("[motion]\ntime_scale = 0.03\n")
    d = tmp_path / "s"
    args = [str(d), "--plan", str(plan_file), "--robot", "fake", "--tracker", "fake", "--cell",
            str(cell_file)]
    p = subprocess.Popen([*LOCALCAL, "run", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seg = d / "segment-0001.mcap"
    _wait_for_bytes(seg, 15_000, p, 60)
    p.send_signal(signal.SIGKILL)
    p.wait(10)
    assert p.returncode == -signal.SIGKILL
    with pytest.raises(McapError), open(seg, "rb") as f:  # RecordLengthLimitExceeded, at the footer
        list(make_reader(f).iter_messages())
    before = _stream(seg)
    assert len(before) > 20

    code, out, err = run(["session", "verify", str(d)], capsys)
    assert code == 1 and "segment-0001.mcap: cut at byte" in err and "--repair" in err, err
    code, out, err = run(["session", "verify", str(d), "--repair"], capsys)
    assert code == 0, err
    assert f"segment-0001.mcap: repaired, {len(before)} messages kept" in out
    assert _standard(seg) == before and _no_leftovers(d)  # nothing lost, readable by standard readers
    meta = json.loads((d / "session.json").read_text())
    assert meta["segments"][0]["repaired"]["messages_kept"] == len(before)
    info = session.info(d)
    assert info["segments"][0]["stop_reason"] == "killed (no stop record)"
    assert info["segments"][0]["repaired"]["messages_kept"] == len(before)
    code, out, err = run(["session", "verify", str(d)], capsys)
    assert code == 0 and "finished" in out and not err

    # kill -9 again, then what the runner does before a resume: repair, and run on
    p = subprocess.Popen([*LOCALCAL, "run", *args, "--resume"], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    _wait_for_bytes(d / "segment-0002.mcap", 8_000, p, 60)
    p.kill()
    p.wait(10)
    s = session.Session.open(d)
    torn = d / "segment-0002.mcap"
    before = _stream(torn)
    assert incomplete(torn)
    repaired = s.repair_torn_segments()
    assert [r["file"] for r in repaired] == ["segment-0002.mcap"] and _standard(torn) == before
    assert s.repair_torn_segments() == []
    out = run_session(d, "fake", "fake", resume=True, cell=Cell(CellConfig.default()))
    assert out.result.complete
    assert all(not incomplete(path) for path in session.Session.open(d).segment_paths())
    assert session.verify(d)["ok"]


def test_repair_refuses_a_session_another_process_is_running(small: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture) -> None:
    d = tmp_path / "s"
    shutil.copytree(small, d)
    seg = d / "segment-0001.mcap"
    seg.write_bytes(seg.read_bytes()[:5000])
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from collector.campaign.session import Session\n"
         f"with Session.open({str(d)!r}).hold():\n    print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        code, _, err = run(["session", "verify", str(d), "--repair"], capsys)
        assert code == 2 and f"is being run by pid {holder.pid}" in err
        assert incomplete(seg)  # a live segment is never rewritten under its writer
    finally:
        holder.kill()
        holder.wait(10)
    assert session.Session.open(d).repair_torn_segments()[0]["file"] == "segment-0001.mcap"
