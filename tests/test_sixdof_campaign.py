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
