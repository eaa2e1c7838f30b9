"""Real processes: `localcal run` killed with SIGKILL at random instants, then resumed until done, records
what an uninterrupted run records, row for row; against `localcal sim cell`, protective stops, dropped
connections and a kill -9 mid-campaign lose nothing either."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import dashboard

from calib.plan import save_plan
from collector.campaign import session
from collector.campaign.mcap_io import incomplete
from collector.campaign.runner import run_session
from collector.formats.campaign_csv import write_campaign_csv
from collector.services.demo import choose_targets, plan_for_targets, sim_cell_process
from drivers.sim.cell import Cell, CellConfig

LOCALCAL = [sys.executable, "-m", "collector"]


def _csv(folder: Path, out: Path) -> list[str]:
    write_campaign_csv(session.read_poses(folder), out)
    return out.read_text().splitlines()


def _plan(tmp_path: Path, n_targets: int, n_fiducials: int, samples: int, settle_s: float = 0.0) -> Path:
    cell = Cell(CellConfig.default())
    targets = choose_targets(cell, n_targets, np.random.default_rng(11))
    plan = plan_for_targets(cell.model, targets, n_fiducials=n_fiducials, samples=samples, settle_s=settle_s)
    return save_plan(plan, tmp_path / "plan.json")


def _run(args: list[str], timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([*LOCALCAL, "run", *args], capture_output=True, text=True, timeout=timeout_s)


def test_kill_9_at_random_instants_then_resume_equals_an_uninterrupted_run(tmp_path: Path) -> None:
    plan_file = _plan(tmp_path, 3, 16, 4)
    cell_file = tmp_path / "cell.toml"
    cell_file.write_text("[motion]\ntime_scale = 0.03\n")
    ref = tmp_path / "ref"
    assert run_session(ref, "fake", "fake", plan=plan_file, cell=Cell(CellConfig.load(cell_file).replace(
        time_scale=0.0))).result.finished
    want = _csv(ref, tmp_path / "ref.csv")
    d = tmp_path / "s"
    args = [str(d), "--plan", str(plan_file), "--robot", "fake", "--tracker", "fake",
            "--cell", str(cell_file), "--resume"]
    rng = random.Random(os.getpid())
    killed = 0
    for _ in range(10):
        p = subprocess.Popen([*LOCALCAL, "run", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            p.wait(rng.uniform(0.35, 1.1))
        except subprocess.TimeoutExpired:
            p.kill()
            killed += 1
        p.wait(10)
    assert killed >= 8
    for _ in range(4):
        r = _run(args)
        assert r.returncode == 0, r.stderr[-500:]
        if "campaign complete" in r.stdout:
            break
    assert _csv(d, tmp_path / "s.csv") == want  # no pose lost, none duplicated, same values
    v = session.verify(d)
    assert v["poses_complete"] == 51 and v["duplicates_ignored"] == 0
    assert "complete" in _run(args).stdout  # --resume after a finished campaign says so
    # the torn segments (if a resume has not repaired them already): verify says so, --repair mends them
    torn = [p.name for p in session.Session.open(d).segment_paths() if incomplete(p)]
    r = subprocess.run([*LOCALCAL, "session", "verify", str(d)], capture_output=True, text=True, timeout=60)
    assert r.returncode == (1 if torn else 0) and all(f"verify: {name}" in r.stderr for name in torn)
    r = subprocess.run([*LOCALCAL, "session", "verify", str(d), "--repair"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and [x.split(":")[0] for x in r.stdout.splitlines() if "repaired" in x] == torn
    assert not [p for p in session.Session.open(d).segment_paths() if incomplete(p)]
    assert _csv(d, tmp_path / "s2.csv") == want  # the repair lost nothing


def _wait_for_bytes(folder: Path, n_segments: int, min_bytes: int, p: subprocess.Popen,
                    timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and p.poll() is None:
        segs = sorted(folder.glob("segment-*.mcap"))
        if len(segs) >= n_segments and segs[-1].stat().st_size > min_bytes:
            return
        time.sleep(0.02)
    raise AssertionError(f"segment {n_segments} did not grow to {min_bytes} bytes")


@pytest.mark.timeout(120)
def test_against_sim_cell_protective_stop_dropped_link_and_kill_9_lose_nothing(tmp_path: Path) -> None:
    cell_file = tmp_path / "cell.toml"
    cell_file.write_text("[motion]\ntime_scale = 0.01\n")
    plan_file = _plan(tmp_path, 1, 16, 4, settle_s=0.01)  # 17 poses: each interruption leaves work to do
    a, b = tmp_path / "a", tmp_path / "b"
    # the reference on a simulator of its own: a second run on the same one would be every pose's second
    # arrival, which draws its own repeatability (as a real arm does)
    with sim_cell_process(cell_file) as (robot, tracker, _):
        r = _run([str(a), "--plan", str(plan_file), "--robot", robot, "--tracker", tracker])
        assert r.returncode == 0 and "campaign complete: 17 of 17" in r.stdout, r.stderr[-800:]
    want = _csv(a, tmp_path / "a.csv")
    with sim_cell_process(cell_file) as (robot, tracker, sim):
        host = robot[len("ur://"):]
        base = ["--robot", robot, "--tracker", tracker]

        # protective stop (the controller's SIGUSR1) mid-campaign: the run stops and says how to go on
        p = subprocess.Popen([*LOCALCAL, "run", str(b), "--plan", str(plan_file), *base],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _wait_for_bytes(b, 1, 20_000, p, 30)
        os.kill(sim.pid, signal.SIGUSR1)
        _, err = p.communicate(timeout=30)
        assert p.returncode == 1 and "protective_stop" in err and "--resume" in err, err[-800:]
        assert dashboard(host, "unlock protective stop").lower().startswith("protective stop releasing")

        # kill -9 mid-campaign, then every connection dropped (SIGUSR2) during the resumed run
        p = subprocess.Popen([*LOCALCAL, "run", str(b), *base, "--resume"], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        _wait_for_bytes(b, 2, 12_000, p, 30)
        p.kill()
        p.wait(10)
        p = subprocess.Popen([*LOCALCAL, "run", str(b), *base, "--resume"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        _wait_for_bytes(b, 3, 8_000, p, 30)
        os.kill(sim.pid, signal.SIGUSR2)
        out, err = p.communicate(timeout=60)
        assert p.returncode in (0, 1), err[-800:]  # reconnected within its bound, or stopped: documented
        for _ in range(3):
            if "campaign complete" in out:
                break
            r = _run([str(b), *base, "--resume"])
            out, err = r.stdout, r.stderr
            assert r.returncode == 0, err[-800:]
        assert _csv(b, tmp_path / "b.csv") == want
        reasons = [s["stop_reason"] for s in session.info(b)["segments"]]
        assert reasons[0] == "protective_stop" and reasons[1] == "killed (no stop record)"
        assert reasons[-1] == "finished"



def test_sigterm_stops_the_run_records_why_and_resume_finishes(tmp_path: Path) -> None:
    plan_file = _plan(tmp_path, 1, 16, 4)
    cell_file = tmp_path / "cell.toml"
    cell_file.write_text("[motion]\ntime_scale = 0.03\n")
    d = tmp_path / "s"
    args = [str(d), "--plan", str(plan_file), "--robot", "fake", "--tracker", "fake",
            "--cell", str(cell_file)]
    p = subprocess.Popen([*LOCALCAL, "run", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_bytes(d, 1, 15_000, p, 30)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 130 and "signal SIGTERM" in err and "--resume" in err, err[-800:]
    seg = session.info(d)["segments"][0]
    assert seg["stop_reason"] == "signal SIGTERM" and seg["finished"]  # the file was closed properly
    r = _run([*args, "--resume"])
    assert r.returncode == 0 and "campaign complete: 17 of 17" in r.stdout, r.stderr[-800:]
