"""One run per session: an flock on SESSION/run.lock held by a real process refuses a second holder,
naming its pid; `session info` says the campaign is running; kill -9 of the holder frees it at once."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import run, small_session

from collector.campaign import session
from collector.errors import UserError

# a run in miniature: hold the session, start the next segment, write a record, say so, wait for stdin
HOLDER = """
import sys
from collector.campaign.mcap_io import SegmentWriter
from collector.campaign.records import Record
from collector.campaign.session import Session
s = Session.open(sys.argv[1])
with s.hold():
    w = SegmentWriter(s.next_segment_path(), {"file": "live"})
    w(Record("/event", {"kind": "start", "detail": "1 of 4 visits to do"}))
    w.sync()
    print("held", flush=True)
    sys.stdin.read()
"""


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished session of 4 poses (1 target, 3 fiducials), 2 samples per SMR."""
    return small_session(tmp_path_factory.mktemp("small") / "s")


def _holder(d: Path) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(d)], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"  # waits for the event, however loaded the machine
    return p


def test_a_held_session_refuses_a_second_run_info_says_running_and_kill_9_frees_it(
        small: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    d = tmp_path / "s"
    shutil.copytree(small, d)
    p = _holder(d)
    try:
        with pytest.raises(UserError) as e:
            with session.Session.open(d).hold():
                pass
        assert str(e.value) == f"{d} is being run by pid {p.pid}; wait for it or stop it"
        info = session.info(d)
        assert info["running_pid"] == p.pid
        assert [s["stop_reason"] for s in info["segments"]] == ["finished", f"running (pid {p.pid})"]
        code, out, _ = run(["session", "info", str(d)], capsys)
        assert code == 0 and f"running (pid {p.pid})" in out and "killed" not in out
        v = session.verify(d)  # the segment being written is not a fault of the session
        assert v["ok"] and v["segments"][1]["being_written_by"] == p.pid
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    t = time.monotonic()
    with session.Session.open(d).hold() as s:  # the kernel dropped the lock with the process
        assert time.monotonic() - t < session.HOLD_WAIT_S  # at once, not after waiting
        assert s.running_pid() is not None  # this process holds it now
        assert (d / session.LOCK_FILE).read_text().split()[0] == str(__import__("os").getpid())
    info = session.info(d)
    assert info["running_pid"] is None
    assert info["segments"][1]["stop_reason"] == "killed (no stop record)"
    assert not session.verify(d)["ok"]  # the holder's torn segment, now that nobody writes it


def test_hold_is_reentrant_for_its_session_and_exclusive_between_open_files(small: Path,
                                                                             tmp_path: Path) -> None:
    import os

    d = tmp_path / "s"
    shutil.copytree(small, d)
    a = session.Session.open(d)
    with a.hold(), a.hold():  # the runner holds it, repair_torn_segments inside takes it again
        assert a.repair_torn_segments() == []
        with pytest.raises(UserError, match=f"being run by pid {os.getpid()}"):
            with session.Session.open(d).hold():
                pass
    assert session.holder(d) is None
    assert (d / session.LOCK_FILE).read_text() == ""  # released: no pid left behind
