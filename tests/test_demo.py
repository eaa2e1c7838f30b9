"""The demo's job on the simulated cell: corrected moves land where told, measured by the tracker."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from rich.console import Console

from calib import se3, table, triplet
from calib.kinematics import RobotModel
from collector.errors import UserError
from collector.services.demo import (
    ISO_CYCLES,
    SIM_START_S,
    drive_jobs,
    land,
    plan_for_targets,
    run_demo,
    sim_cell_process,
)
from drivers.base import MeasurementFailed
from drivers.sim.cell import Cell, CellConfig

REPO = Path(__file__).resolve().parents[1]


def test_plan_is_in_joint_space_with_the_papers_offsets() -> None:
    targets = np.radians([[10.0, -80, 90, -90, -90, 0], [20, -70, 80, -100, -90, 10]])
    plan = plan_for_targets(RobotModel.load("ur10"), targets)
    assert plan.q_rad.shape == (34, 6)
    assert np.array_equal(plan.fiducial[:17], np.arange(17))
    d = np.degrees(plan.q_rad[1:17] - targets[0])
    assert np.allclose(np.abs(d), [2, 2, 2, 3, 3, 4])  # Sect. 4.1: [2, -2, ±2, ±3, ±3, ±4]
    assert np.all(d[:, 0] > 0) and np.all(d[:, 1] < 0)
    assert np.all(plan.q_rad >= plan.envelope_lo_rad) and np.all(plan.q_rad <= plan.envelope_hi_rad)


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo")
    console = Console(file=io.StringIO(), width=140)
    # 6 targets: with 5 the ISO cube's poses lie 20-48 deg from every fiducial, the arm trend is pinned by 5
    # clusters only and the field rightly keeps the global orientation at 4 of the 5 (AP 0.75 -> 0.19 mm)
    figures = run_demo(out, n_targets=6, seed=3, n_samples=10, console=console, in_process=True)
    return out, figures | {"printed": console.file.getvalue()}


def test_the_demo_ends_with_an_iso_test_nominal_vs_corrected(demo) -> None:
    """Section 5: the ISO 9283 test planned by the validate service and recorded as sessions; the corrected
    joints land far closer than the nominal ones, both repeat at the cell's configured repeatability."""
    out, figures = demo
    iso = figures["iso9283"]
    nominal, corrected = iso["blocks"]
    assert (nominal["key"], corrected["key"]) == ("nominal", "corrected") and iso["cycles"] == ISO_CYCLES
    assert [p["cycles"] for b in (nominal, corrected) for p in b["poses"]] == [ISO_CYCLES] * 10
    for b in (nominal, corrected):  # recorded sessions, reportable by `localcal validate report`
        folder = out / f"iso-{b['key']}"
        assert b["session"] == str(folder) and (folder / "plan.json").is_file()
    assert (out / "iso9283" / "validation.html").is_file()
    ap_n, ap_c = (np.median([p["AP_P_mm"] for p in b["poses"]]) for b in (nominal, corrected))
    assert ap_n > 0.2 and ap_c < ap_n / 4  # the simulated UR10's ~1 mm of hidden error, corrected
    # every cycle lands elsewhere: RP_l near the cell's 0.05 mm (3 cycles: a rough estimate)
    rp = [p["RP_l_mm"] for b in (nominal, corrected) for p in b["poses"]]
    assert all(r > 0.005 for r in rp) and 0.02 < np.median(rp) < 0.1, rp
    text = figures["printed"]
    assert "ISO 9283 pose accuracy and repeatability" in text and "corrected RP_l_mm" in text
    for words in ("AP_P_mm: pose accuracy", "RP_l_mm: position repeatability", "p_mm: position error",
                  "eta_deg: orientation error"):  # every printed table says what its columns are
        assert words in " ".join(text.split()), words


def test_local_calibration_lands_the_true_robot_where_told(demo) -> None:
    out, figures = demo
    land_ = figures["landing"]
    # the simulated UR10 has ~1 mm of hidden kinematic and gravity error: global keeps it, local removes it
    assert land_["global"]["p_median_mm"] > 0.4
    assert land_["local"]["p_median_mm"] < 0.1
    assert land_["local"]["p_median_mm"] < land_["global"]["p_median_mm"] / 5
    assert land_["local"]["eta_median_deg"] < land_["global"]["eta_median_deg"]
    camp = figures["campaign"]
    assert camp["p_local_median_mm"] < camp["p_global_median_mm"] / 5
    assert sorted(table.load(out / "table.json").target_id.tolist()) == [0, 1, 2, 3, 4, 5]
    assert (out / "campaign.csv").read_text().startswith("target,fiducial,q1_deg")
    assert figures["run"]["poses_complete"] == 102 and (out / "session" / "segment-0001.mcap").is_file()


def test_jobs_never_drive_to_an_unconverged_ik_and_compare_on_the_same_poses(demo) -> None:
    """A stub robot records every commanded joint vector; a job pose out of reach is never driven to, and
    a job pose lost under one calibration is left out of both."""
    out, _ = demo
    tab = table.load(out / "table.json")
    model = RobotModel.load("ur10")
    cell = Cell(CellConfig.default())
    truth = cell.truth()
    seeds = tab.q_centre_rad[:3]
    T_cmd = se3.inv(truth.Y) @ cell.true_flange(seeds) @ truth.X
    T_cmd[2, :3, 3] += 1e5  # 100 m away: no IK converges
    commanded: list[np.ndarray] = []
    state = {"n": 0}

    def move_joints(q, speed, accel):
        commanded.append(np.array(q))
        state["n"] += 1
        return q

    def measure(holder, n):
        if state["n"] == 4:  # job pose 1 under the global calibration
            raise MeasurementFailed("beam broken")
        T = se3.inv(truth.Y) @ cell.true_flange(commanded[-1])
        return SimpleNamespace(point_mm=se3.apply(T, cell.holders_mm[holder - 1]))

    robot, tracker = SimpleNamespace(move_joints=move_joints), SimpleNamespace(measure=measure)
    console = Console(record=True, width=200)
    plate = triplet.PlateGeometry.from_nominal(cell.holders_mm)
    jobs = drive_jobs(robot, tracker, tab, model, T_cmd, seeds, plate, 3, console)
    assert jobs["solved"].tolist() == [True, True, False]
    assert len(commanded) == 4  # local and global of jobs 0 and 1, nothing for job 2
    q_bad, ok_bad = model.ik(tab.Y0 @ T_cmd[2:] @ se3.inv(tab.X0), seeds[2:])
    assert not ok_bad[0] and not any(np.allclose(q, q_bad[0]) for q in commanded)
    assert jobs["got"].tolist() == [True, False]  # job 1 measured under local only: out of both
    assert len(jobs["T_local"]) == len(jobs["T_global"]) == len(jobs["T_want"]) == 1
    text = console.export_text()
    assert "job pose 2: skipped (IK through the local and global calibration did not converge)" in text
    assert "job pose 1 (global): skipped (beam broken)" in text


def test_an_unmeasurable_job_pose_is_skipped_with_its_reason() -> None:
    """land(): a broken beam at one pose loses that pose (reported), never the others or the demo."""
    holders = np.array([[45.0, 0.0, 40.0], [-25.0, 40.0, 40.0], [-20.0, -45.0, 40.0]])
    plate = triplet.PlateGeometry.from_nominal(holders)
    truth = se3.from_rotvec(np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 0.0], [-0.3, 0.1, 0.0]]),
                            np.array([[1000.0, 0, 0], [0, 1000.0, 0], [0, 0, 1000.0]]))
    at = {"i": 0}

    def move_joints(q, speed, accel):
        at["i"] = int(q[0])
        return q

    def measure(holder, n):
        if at["i"] == 1:
            raise MeasurementFailed("beam broken")
        p = se3.apply(truth[at["i"]], plate.points_mm[holder - 1])  # SMR centres, sensor frame
        return SimpleNamespace(point_mm=p)

    robot, tracker = SimpleNamespace(move_joints=move_joints), SimpleNamespace(measure=measure)
    console = Console(record=True, width=120)
    T, ok = land(robot, tracker, np.arange(3.0)[:, None] * np.ones(6), plate, 5, console, "local")
    assert ok.tolist() == [True, False, True]
    assert np.isnan(T[1]).all()
    np.testing.assert_allclose(T[[0, 2]], truth[[0, 2]], atol=1e-9)
    assert "job pose 1 (local): skipped (beam broken)" in console.export_text()


def test_piped_demo_output_keeps_long_lines_whole(tmp_path: Path) -> None:
    """Off a terminal (a pipe, a log) the demo soft-wraps: a long message stays one line, not hard-wrapped
    at rich's default of 80 columns; tables stay within the piped width."""
    from collector.cli.output import PIPED_WIDTH

    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "FORCE_COLOR", "TTY_COMPATIBLE")}
    proc = subprocess.run([sys.executable, "-m", "collector", "demo", "--in-process", "--targets", "2",
                           "--samples", "1", "-o", str(tmp_path / "demo")], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    # two targets are too few for the ISO cube: its reason, longer than 80 columns, is one line
    skipped = [s for s in lines if s.startswith("ISO 9283 test skipped:")]
    assert len(skipped) == 1 and skipped[0].endswith("(a larger campaign, --targets 12 or more)")
    assert len(skipped[0]) > 100
    legend = [s for s in lines if s.startswith("eta_deg: orientation error, the angle between the commanded")]
    assert len(legend) == 1 and legend[0].endswith("in the tracker frame)")
    boxes = [s for s in lines if s[:1] in "┏┃┡│└┌"]
    assert boxes and max(map(len, boxes)) <= PIPED_WIDTH


def test_a_sim_cell_that_cannot_start_fails_at_once_with_its_reason(tmp_path: Path) -> None:
    """sim_cell_process waits for the cell's ready line with a generous deadline, but a simulator that
    exits first is reported at once, with what it said on stderr."""
    bad = tmp_path / "cell.toml"
    bad.write_text("[motion\n")
    t0 = time.monotonic()
    with (pytest.raises(UserError, match=r"`localcal sim cell` exited \(code 2\) before `tracker`: "
                        r"localcal: error: .*cell\.toml: not valid TOML"),
          sim_cell_process(bad, timeout_s=SIM_START_S)):
        pass
    assert time.monotonic() - t0 < SIM_START_S / 2  # not the deadline: the exit
