"""6DoF probe campaigns end to end: `plan --probe 6dof` -> `run --tracker tpi://` against `localcal sim cell
--tracker tpi` (its own process: ur-rtde and the TPI client over loopback) -> `session export-csv` (the
canonical 6-DOF CSV) -> `build`, whose X and Y are the simulated cell's within the noise."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import run

from calib import se3, table
from calib.plan import load_plan
from collector.campaign.records import probe_pose
from collector.campaign.session import Session
from collector.services.demo import sim_cell_process
from drivers.sim.cell import Cell, CellConfig

pytestmark = [pytest.mark.sim, pytest.mark.timeout(180)]

# No hidden kinematic errors: the nominal model is the true arm, so a global calibration must give the
# cell's own X and Y (only the tracker's noise, 0.01 mm and 0.002 deg per result, is left).
EXACT_ARM = """
[robot]
joint_offset_std_deg = 0.0
link_length_std_mm = 0.0
twist_std_deg = 0.0
compliance_deg_per_nm = 0.0
repeatability_mm = 0.0
"""


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(se3.relative_angle(A[:3, :3], B[:3, :3])))


def test_a_6dof_campaign_through_tpi_builds_the_cells_x_and_y(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    cell_file = tmp_path / "cell.toml"
    cell_file.write_text(EXACT_ARM)
    session = tmp_path / "s"
    code, out, err = run(["plan", "--sample-targets", "2", "--seed", "3", "--cell", str(cell_file),
                          "--probe", "6dof", "--samples", "2", "--settle-s", "0", "-o", str(session)], capsys)
    assert code == 0, err
    plan = load_plan(session / "plan.json")
    assert plan.sixdof and all(h == () for h in plan.visit_holders) and len(plan.visit_pose) == plan.n_poses
    assert "6DoF probe measurements" in out

    with sim_cell_process(cell_file, tracker="tpi") as (robot, tracker, _sim):
        assert tracker.startswith("tpi://127.")
        code, out, err = run(["run", str(session), "--robot", robot, "--tracker", tracker, "--json"], capsys)
    assert code == 0, err[-800:]
    result = json.loads(out)["result"]
    assert result["poses_complete"] == plan.n_poses and result["reason"] == "finished"

    # the recording: one /pose per visit with the probe's pose and std, /tf tracker -> probe, /env
    s = Session.open(session)
    rec = s.read()
    assert sorted(rec.state.probe) == list(range(plan.n_poses))
    r0 = rec.state.probe[0]
    assert len(r0["std_mm"]) == 3 and len(r0["std_deg"]) == 3 and r0["n_samples"] == 2
    records = [r for seg in rec.segments for r in seg.records]
    tfs = [r.data for r in records if r.topic == "/tf" and r.data["child_frame_id"] == "probe"]
    assert len(tfs) == plan.n_poses and tfs[0]["parent_frame_id"] == "tracker"
    assert len(rec.env) == plan.n_poses and rec.env[0]["temperature_c"] == 20.0
    assert rec.env[0]["pressure_mbar"] == 1013.25 and rec.env[0]["source"] == "measurement"

    # the recorded probe poses are the cell's truth Y^-1 T_flange X within the tracker's noise
    cell = Cell(CellConfig.load(cell_file))
    q = np.radians([rec.state.probe[p]["q_deg"] for p in range(plan.n_poses)])
    want = se3.inv(cell.Y) @ cell.true_flange(q) @ cell.X
    got = np.array([probe_pose(rec.state.probe[p]) for p in range(plan.n_poses)])
    assert np.abs(got[:, :3, 3] - want[:, :3, 3]).max() < 0.1

    csv = tmp_path / "s.csv"
    code, out, err = run(["session", "export-csv", str(session), "-o", str(csv)], capsys)
    assert code == 0, err
    assert csv.read_text().splitlines()[0].endswith("x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg")
    code, out, err = run(["build", str(csv), "--robot", "ur10", "-o", str(tmp_path / "t.json")], capsys)
    assert code == 0, err
    tab = table.load(tmp_path / "t.json")
    assert np.linalg.norm(tab.X0[:3, 3] - cell.X[:3, 3]) < 0.1 and _angle_deg(tab.X0, cell.X) < 0.01
    assert np.linalg.norm(tab.Y0[:3, 3] - cell.Y[:3, 3]) < 0.1 and _angle_deg(tab.Y0, cell.Y) < 0.01

    code, out, err = run(["session", "info", str(session), "--json"], capsys)
    info = json.loads(out)
    assert info["probe"] == "6dof" and info["status"] == "complete"
    assert info["env"]["temperature_c"] == {"min": 20.0, "max": 20.0, "n": plan.n_poses}


def test_the_demo_runs_through_the_tpi_emulator(tmp_path: Path) -> None:
    """`localcal demo --tracker tpi`: `sim cell --tracker tpi`, the campaign and the job moves measured
    through the tpi:// client."""
    from rich.console import Console

    from collector.services.demo import run_demo

    console = Console(file=open(tmp_path / "demo.txt", "w"), width=120)  # noqa: SIM115 - closed below
    try:
        figures = run_demo(tmp_path / "demo", n_targets=2, n_samples=2, console=console, sim_tracker="tpi")
    finally:
        console.file.close()
    assert figures["run"]["poses_complete"] == figures["run"]["poses_planned"] == 34
    assert figures["landing"] is not None
    assert figures["landing"]["local"]["p_median_mm"] < figures["landing"]["global"]["p_median_mm"]
    meta = json.loads((tmp_path / "demo" / "session" / "session.json").read_text())
    assert meta["segments"][0]["tracker_url"].startswith("tpi://127.")
    assert "--tracker tpi" in (tmp_path / "demo.txt").read_text()


def test_the_declared_tool_offset_is_applied_on_export(tmp_path: Path) -> None:
    """plan --tool-mm: the exported end-effector pose is the probe's pose times the tool offset (the engine
    on the fake robot, the tpi:// client on an in-process TPI server, both on one cell)."""
    from collector.campaign.engine import Engine
    from collector.campaign.mcap_io import SegmentWriter
    from collector.campaign.planning import Options, make_plan, setup_from_cell
    from collector.services.demo import choose_targets
    from drivers.fake import FakeRobot
    from drivers.sim.tpi_emulator import TpiEmulator, TpiServer
    from drivers.tpi.client import TpiTracker

    cell = Cell(CellConfig.default())
    tool = [1.0, -2.0, 30.0, 0.0, 0.0, 90.0]
    opts = Options(probe="6dof", tool_mm=tool, samples=2, settle_s=0.0, smrs=3, optimize=False)
    targets = choose_targets(cell, 1, np.random.default_rng(1))
    offs = np.radians([[2, 0, 0, 0, 0, 0], [0, -2, 2, 0, 0, 0], [0, 0, 0, 3, 3, 4]])
    plan = make_plan(cell.model, np.arange(1), targets, "custom", offs, setup_from_cell(cell.config), opts)
    assert plan.probe == {"kind": "6dof", "tool_mm": tool}
    s = Session.create(tmp_path / "s", plan)
    with (TpiServer(TpiEmulator(cell, init_s=0.0), "127.0.0.1", 0) as server, FakeRobot(cell) as robot,
          TpiTracker.from_url(server.url + "?mode=6dof") as tracker):
        w = SegmentWriter(s.next_segment_path(), {"file": "segment-0001.mcap"}, plan=plan)
        try:
            assert Engine(plan, robot, tracker, (w,), model=cell.model).run().complete
        finally:
            w.close()
    poses = Session.open(tmp_path / "s").pose_set()
    assert poses.smr_mm is None and len(poses) == 4
    T_tool = se3.from_rotvec(np.radians(tool[3:]), tool[:3])
    want = se3.inv(cell.Y) @ cell.true_flange(poses.q_rad) @ cell.X @ T_tool
    assert np.abs(poses.S[:, :3, 3] - want[:, :3, 3]).max() < 0.1
    assert np.degrees(se3.relative_angle(poses.S[:, :3, :3], want[:, :3, :3])).max() < 0.01
