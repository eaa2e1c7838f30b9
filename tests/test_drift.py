"""Drift checks: `plan --drift-check` inserts reference visits, the simulated tracker drifts (cell TOML
[tracker] drift_mm_per_h), `run` catches it (a drift event; --on-drift record | pause | stop), `session
info` and `eval --json` show it, and `build --drift-correct` gives the drift-free calibration back."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import run

from calib import drift, se3, table
from calib.errors import InputError
from calib.plan import load_plan, parse_drift_every
from collector.campaign.engine import CampaignState, Engine, RunOptions
from collector.campaign.session import Session, drift_clock, unit_time_s
from drivers.fake import FakeRobot, FakeTracker
from drivers.sim.cell import Cell, CellConfig

pytestmark = [pytest.mark.sim, pytest.mark.timeout(180)]
RATE_MM_PER_H = np.array([12.0, -8.0, 6.0])
MOTION = "[motion]\ntime_scale = 0.01\nsettle_s = 0.0\n"  # simulated time = wall time / 0.01


def test_drift_is_placed_by_the_measurement_stamps_and_older_sessions_by_the_log_time() -> None:
    """Every reference visit stamped: measured_ns is the drift clock, and a unit without one (recorded by
    an older localcal before a resume) falls back on its log time; one visit unstamped: the log time."""
    state = CampaignState(drift={0: {"time_ns": 10, "measured_ns": 7}, 1: {"time_ns": 20, "measured_ns": 17}})
    assert drift_clock(state) == "measured_ns"
    assert unit_time_s({"time_ns": 5_000_000_000, "measured_ns": 4_000_000_000}, "measured_ns") == 4.0
    assert unit_time_s({"time_ns": 5_000_000_000}, "measured_ns") == 5.0
    del state.drift[1]["measured_ns"]
    assert drift_clock(state) == "time_ns"
    assert unit_time_s({"time_ns": 5_000_000_000, "measured_ns": 4_000_000_000}, "time_ns") == 5.0


def test_drift_at_is_linear_between_reference_visits_and_held_outside() -> None:
    t_ref = np.array([0.0, 10.0, 30.0])
    off = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 0.5], [1.0, 2.0, 0.5]])
    got = drift.drift_at([-5.0, 0.0, 5.0, 10.0, 20.0, 30.0, 99.0], t_ref, off)
    want = [[0, 0, 0], [0, 0, 0], [0.5, -1, 0.25], [1, -2, 0.5], [1, 0, 0.5], [1, 2, 0.5], [1, 2, 0.5]]
    np.testing.assert_allclose(got, want, atol=1e-12)
    P = np.ones((2, 3, 3))
    np.testing.assert_allclose(drift.remove(P, np.full((2, 3), 5.0), t_ref, off)[0, 0], [0.5, 2.0, 0.75])
    with pytest.raises(ValueError):
        drift.drift_at([1.0], [2.0, 1.0], off[:2])


@pytest.mark.parametrize(("text", "want"), [("every:2-targets", (2, "targets")),
                                           ("every:15-min", (15, "min"))])
def test_drift_every_parses(text: str, want: tuple) -> None:
    assert parse_drift_every(text) == want


@pytest.mark.parametrize("argv", [["--drift-check", "every:0-targets"], ["--drift-check", "2-targets"],
                                  ["--drift-check", "every:3-hours"], ["--reference-pose", "1,2,3,4,5,6"],
                                  ["--drift-check", "every:1-targets", "--reference-pose", "1,2"],
                                  ["--drift-check", "every:1-targets", "--smr", "manual"],
                                  ["--drift-check", "every:1-targets", "--drift-tol-mm", "0,0.1"],
                                  ["--drift-check", "every:1-targets", "--reference-pose", "0,-90,0,0,0,0"],
                                  ["--drift-nest", "600,0,-300"],
                                  ["--drift-check", "every:1-targets", "--drift-nest", "600,0"],
                                  ["--drift-check", "every:1-targets", "--drift-nest", "600,0,-300",
                                   "--reference-pose", "0,-90,0,0,0,0"],
                                  ["--drift-check", "every:1-targets", "--drift-nest", "0,0,0"]])
def test_bad_drift_options_are_one_line(argv: list[str], capsys: pytest.CaptureFixture) -> None:
    code, _, err = run(["plan", "--sample-targets", "1", "--dry-run", *argv], capsys)
    assert code != 0 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def _plans(tmp_path: Path, capsys: pytest.CaptureFixture) -> tuple[Path, Path]:
    """One plan with drift checks after every target, in two session folders (drifting, drift-free)."""
    a = tmp_path / "drifting"
    code, out, err = run(["plan", "--sample-targets", "2", "--seed", "3", "--samples", "50", "--settle-s",
                          "0", "--drift-check", "every:1-targets", "-o", str(a)], capsys)
    assert code == 0, err
    assert "3 reference visits (drift check every 1-targets, tolerance 0.05 mm RMS, 0.1 mm max)" in out
    plan = load_plan(a / "plan.json")
    assert plan.drift["before_visits"] == [0, 17, 34]
    assert plan.checks["reference_paths"]["ok"] and plan.checks["reference_pose"]["ok"]
    assert np.allclose(plan.drift["q_deg"], np.degrees(plan.q_rad[0]))  # default: the first pose
    b = tmp_path / "free"
    b.mkdir()
    shutil.copy(a / "plan.json", b / "plan.json")
    return a, b


def test_an_edited_drift_schedule_is_read_or_refused_at_load(tmp_path: Path, capsys: pytest.CaptureFixture
                                                             ) -> None:
    """plan.json's drift.every is the planner's N-targets or M-min: an edited M-min plan runs by the clock
    (Plan.drift_minutes), anything else is refused in one line when the plan is loaded, before a run."""
    a, _ = _plans(tmp_path, capsys)
    assert load_plan(a / "plan.json").drift_minutes is None  # every 1-targets
    doc = json.loads((a / "plan.json").read_text())
    doc["drift"]["every"] = "15-min"
    (a / "plan.json").write_text(json.dumps(doc))
    assert load_plan(a / "plan.json").drift_minutes == 15
    for bad in ("3-hours", "x-min", "0-targets"):
        doc["drift"]["every"] = bad
        (a / "plan.json").write_text(json.dumps(doc))
        with pytest.raises(InputError, match=r"drift\.every must be N-targets or M-min"):
            load_plan(a / "plan.json")
        code, _, err = run(["session", "info", str(a)], capsys)
        assert code != 0 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_a_drifting_tracker_is_caught_and_drift_correct_gives_the_drift_free_calibration(
        tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    """Drift is placed in time by each measurement's own stamp (Measurement.measured_ns), not by when it was
    recorded: a recorder 20 ms late with every SMR (a loaded machine, a slow disk) changes nothing. Placed
    by the log time, that lag tilted the corrected Y by 3.6e-3 deg and shifted it 0.06 mm here."""
    emit = Engine.emit

    def late(self: Engine, topic: str, data: dict) -> None:
        if topic == "/smr":
            time.sleep(0.02)  # the scenario's slow recorder, not a wait
        emit(self, topic, data)

    monkeypatch.setattr(Engine, "emit", late)
    drifting, free = _plans(tmp_path, capsys)
    cell_d, cell_f = tmp_path / "drift.toml", tmp_path / "free.toml"
    # no repeatability draw: each arrival at the reference pose lands the same, so what a reference visit
    # sees is the tracker's drift alone (a real arm adds its RP, ~0.05 mm, to every comparison)
    still = "[robot]\nrepeatability_mm = 0.0\n"
    cell_d.write_text(f"{still}[tracker]\ndrift_mm_per_h = {RATE_MM_PER_H.tolist()}\n{MOTION}")
    cell_f.write_text(still + MOTION)
    for folder, cell in ((drifting, cell_d), (free, cell_f)):
        code, out, err = run(["run", str(folder), "--robot", "fake", "--tracker", "fake", "--cell", str(cell),
                              "--json"], capsys)
        assert code == 0 and json.loads(out)["result"]["poses_complete"] == 34, err

    rec = Session.open(drifting).read()
    assert sorted(rec.state.drift) == [0, 1, 2]
    events = [e for e in rec.events if e["kind"] == "drift"]
    assert len(events) >= 1 and "tolerance 0.05 mm RMS, 0.1 mm max" in events[0]["detail"]
    assert all(not rec.state.drift[e["reference"]]["ok"] for e in events)
    last = rec.state.drift[2]
    moved = np.asarray(last["d_mm"]).mean(axis=0)  # the three SMRs moved together, along the drift rate
    cos = moved @ RATE_MM_PER_H / np.linalg.norm(moved) / np.linalg.norm(RATE_MM_PER_H)
    assert cos > 0.99 and last["rms_mm"] > 0.05  # along the drift (point noise ~0.01 mm tilts it a little)
    # drift-free: within the tracker's noise (each arrival draws its own), never out of tolerance
    free_drift = Session.open(free).read().state.drift
    assert all(free_drift[k]["rms_mm"] < 0.04 and free_drift[k]["ok"] for k in (1, 2))

    code, out, _ = run(["session", "info", str(drifting), "--json"], capsys)
    info = json.loads(out)["drift"]
    assert info["planned"] == info["recorded"] == 3 and info["out_of_tolerance"] == len(events)

    tabs = {}
    for name, folder, extra in (("free", free, []), ("raw", drifting, []),
                                ("corrected", drifting, ["--drift-correct"])):
        code, out, err = run(["build", str(folder), "-o", str(tmp_path / f"{name}.json"), *extra], capsys)
        assert code == 0, err
        tabs[name] = table.load(tmp_path / f"{name}.json")
        if extra:
            assert "drift removed: up to" in out and "global residual" in out and " after" in out
    X_free, Y_free = tabs["free"].X0, tabs["free"].Y0
    raw, cor = tabs["raw"], tabs["corrected"]
    dX = lambda t: float(np.linalg.norm(t.X0[:3, 3] - X_free[:3, 3]))  # noqa: E731
    assert dX(raw) > 0.1  # the drift distorts the calibration ...
    # ... and removing it gives the drift-free X back, within the noise of the reference visits the
    # correction is interpolated from (~0.01 mm per point, each arrival its own draw): 0.013-0.016 mm
    # measured with the recorder 0-50 ms late, while the raw distortion grew 0.27 -> 4.6 mm with the run's
    # wall time (the simulated drift runs on it)
    assert dX(cor) < 0.03 and dX(cor) < dX(raw) / 5
    assert np.degrees(se3.relative_angle(cor.X0[:3, :3], X_free[:3, :3])) < 1e-3  # measured < 4e-5
    # Y may keep a constant shift: the drift before the first reference visit (a tracker placed elsewhere),
    # along the drift rate in the tracker frame; across it, Y is the drift-free one (0.008-0.0095 mm)
    dY = cor.Y0[:3, 3] - Y_free[:3, 3]
    axis = Y_free[:3, :3] @ RATE_MM_PER_H / np.linalg.norm(RATE_MM_PER_H)
    assert np.linalg.norm(dY - (dY @ axis) * axis) < 0.02
    assert np.degrees(se3.relative_angle(cor.Y0[:3, :3], Y_free[:3, :3])) < 1e-3  # measured < 1e-4

    code, out, err = run(["eval", str(drifting), "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)["drift"]
    times = [r["t_s"] for r in d["reference_visits"]]
    sizes = [np.linalg.norm(r["offset_mm"]) for r in d["reference_visits"]]
    assert times == sorted(times) and times[0] == 0 and sizes[0] == 0 and sizes[2] > sizes[1] > 0
    assert not d["corrected"]

    csv = tmp_path / "drifting.csv"  # a CSV has no reference visits nor times: one line, no table
    assert run(["session", "export-csv", str(drifting), "-o", str(csv)], capsys)[0] == 0
    code, _, err = run(["build", str(csv), "-o", str(tmp_path / "x.json"), "--drift-correct"], capsys)
    assert code != 0 and "needs a session folder" in err and not (tmp_path / "x.json").exists()


def test_on_drift_stop_stops_and_resume_goes_on(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    drifting, _ = _plans(tmp_path, capsys)
    cell = tmp_path / "drift.toml"
    cell.write_text(f"[tracker]\ndrift_mm_per_h = {(RATE_MM_PER_H * 3).tolist()}\n{MOTION}")
    base = ["run", str(drifting), "--robot", "fake", "--tracker", "fake", "--cell", str(cell)]
    code, out, err = run([*base, "--on-drift", "stop", "--json"], capsys)
    res = json.loads(out)["result"]
    assert code == 1 and res["reason"] == "drift" and "--on-drift stop" in res["detail"]
    assert res["poses_complete"] == 17  # stopped at the reference visit after the first target
    code, out, err = run([*base, "--resume", "--json"], capsys)  # default --on-drift record: goes on
    assert code == 0 and json.loads(out)["result"]["poses_complete"] == 34, err
    code, _, err = run([*base, "--resume", "--on-drift", "wait"], capsys)
    assert code != 0 and "--on-drift" in err and "Traceback" not in err


def test_on_drift_pause_asks_the_operator(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    drifting, _ = _plans(tmp_path, capsys)
    plan = load_plan(drifting / "plan.json")
    cell = Cell(CellConfig.default().replace(drift_mm_per_h=(RATE_MM_PER_H * 20).tolist()))
    asked: list[str] = []
    recs: list = []
    with FakeRobot(cell) as robot, FakeTracker(cell) as tracker:
        res = Engine(plan, robot, tracker, (recs.append,), RunOptions(on_drift="pause"),
                     prompt=asked.append, model=cell.model).run()
    assert res.complete  # time_scale 0: simulated time is the sum of the moves and settles
    kinds = [r.data["kind"] for r in recs if r.topic == "/event"]
    assert kinds.count("drift") == len(asked) >= 1
    assert "press Enter to go on" in asked[0] and "drift" in asked[0]
