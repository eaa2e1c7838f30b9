"""`localcal validate report`: series D's ISO 9283 accuracy against an independent computation, and a
table's prediction judged against the simulated truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import run
from scipy.spatial.transform import Rotation

from calib import synthetic
from calib.dataset import PoseSet
from calib.kinematics import RobotModel
from collector.data import IPA_UR10
from collector.services import offline, validate
from collector.services.demo import sim_cell_process

DATA = IPA_UR10
SERIES_D = DATA / "series_D_iso_cubes.csv"
SERIES_B = DATA / "series_B_joint_configurations.csv"


def _independent_series_d() -> tuple[np.ndarray, np.ndarray]:
    """Per pose AP_P (mm) and orientation deviation (deg), straight from the file and the data's README:
    goals in m and extrinsic roll-pitch-yaw (rad) in the controller frame (DH base turned 180° about z),
    probe poses in mm and intrinsic XYZ Euler degrees; best-fit registration by scipy's align_vectors and
    Rotation.mean, then a loop over poses."""
    lines = SERIES_D.read_text().replace(",", ".").splitlines()
    col = {name: i for i, name in enumerate(lines[0].split(";"))}
    rows = [[float(v) for v in line.split(";")] for line in lines[1:] if line.strip()]
    flip = Rotation.from_euler("z", np.pi)
    cmd_p, cmd_R, mes_p, mes_R = [], [], [], []
    for r in rows:
        g = np.array([r[col[f"Goal {k}"]] for k in "xyz"]) * 1000.0
        cmd_p.append(flip.apply(g))
        rpy = [r[col[f"Goal {k}"]] for k in ("roll", "pitch", "yaw")]
        cmd_R.append(flip * Rotation.from_euler("xyz", rpy))
        mes_p.append(np.array([r[col[f"measurement_{k}"]] for k in "xyz"]))
        mes_R.append(Rotation.from_euler("XYZ", [r[col[f"measurement_r{k}"]] for k in "xyz"], degrees=True))
    cmd_p, mes_p = np.array(cmd_p), np.array(mes_p)
    rot, _ = Rotation.align_vectors(cmd_p - cmd_p.mean(0), mes_p - mes_p.mean(0))
    t = cmd_p.mean(0) - rot.apply(mes_p.mean(0))
    tool = Rotation.concatenate([(rot * m).inv() * c for m, c in zip(mes_R, cmd_R, strict=True)]).mean()
    ap, ang = [], []
    for cp, cR, mp, mR in zip(cmd_p, cmd_R, mes_p, mes_R, strict=True):
        ap.append(np.linalg.norm(rot.apply(mp) + t - cp))
        ang.append(np.degrees((rot * mR * tool * cR.inv()).as_rotvec()))
    return np.array(ap), np.array(ang)


@pytest.fixture(scope="module")
def series_b_table(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("table") / "table.json"
    poses = offline.load_data(SERIES_B, preset="ipa-ur10")
    from calib import table as tbl

    tbl.save(offline.build(poses, RobotModel.load("ur10")), path)
    return path


def test_series_d_accuracy_matches_an_independent_computation(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture) -> None:
    code, out, err = run(["validate", "report", str(SERIES_D), "-o", str(tmp_path), "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    assert d == json.loads((tmp_path / "validation.json").read_text())
    nominal = d["blocks"][0]
    assert nominal["key"] == "nominal" and len(nominal["poses"]) == d["n_poses"] == 632
    ap, ang = _independent_series_d()
    ours = np.array([p["AP_P_mm"] for p in nominal["poses"]])
    assert np.abs(ours - ap).max() < 1e-6
    ours_abc = np.array([[p[f"AP_{k}_deg"] for k in "abc"] for p in nominal["poses"]])
    assert np.abs(ours_abc - ang).max() < 1e-6
    s = nominal["summary"]
    assert s["AP_P_mean_mm"] == pytest.approx(ap.mean()) and s["AP_P_max_mm"] == pytest.approx(ap.max())
    assert s["AP_P_median_mm"] == pytest.approx(np.median(ap))
    # the figures themselves (measured: mean 1.05 mm, max 2.25 mm; orientation within 0.2 deg)
    assert 0.5 < s["AP_P_mean_mm"] < 2.0 and s["AP_P_max_mm"] < 4.0 and s["AP_abc_max_deg"] < 0.5
    # one cycle per pose: no repeatability, and the page says why
    assert all(p["RP_l_mm"] is None and p["RP_a_deg"] is None for p in nominal["poses"])
    assert s["RP_l_max_mm"] is None and any("repeatability" in n for n in d["notes"])
    assert "best fit" in nominal["registration"]["method"]
    html = (tmp_path / "validation.html").read_text()
    assert "Registration: best fit" in html and "repeatability (RP) needs" in html and "RP_l" in html


def test_series_d_with_a_series_b_table_is_labelled_a_prediction(series_b_table: Path, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture) -> None:
    code, out, err = run(["validate", "report", str(SERIES_D), "-o", str(tmp_path), "--table",
                          str(series_b_table), "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    nominal, table = d["blocks"]
    assert table["key"] == "table" and table["label"] == "predicted by the table (nearest-local)"
    assert "not a run with corrected joints" in table["what"]
    # series D's joints are far from series B's (another set-up): the table cannot vouch for them, says so
    assert table["n_inside"] == 0
    assert any("632 of 632 poses" in n and "extrapolation" in n for n in d["notes"])
    assert "predicted by the table" in (tmp_path / "validation.html").read_text()


def test_the_global_corrector_predicts_the_nominal_pose(series_b_table: Path) -> None:
    """C(q) = I for the global calibration: its 'prediction' is the commanded pose, figures identical."""
    data = validate.read_commanded(SERIES_D)
    model = RobotModel.load("ur10")
    d = validate.offline_report(data, model, offline.load_table(series_b_table), "global")
    a, b = d["blocks"]
    assert [p["AP_P_mm"] for p in a["poses"]] == pytest.approx([p["AP_P_mm"] for p in b["poses"]], abs=1e-9)


def test_a_field_idw_table_predicts_the_true_pose_on_the_simulated_cell(ur10: RobotModel) -> None:
    """Known truth: poses near a dense training set, commanded with the nominal model and the table's tool
    (X0, as a controller's TCP would be set); the field's prediction of where the robot was is far closer
    to the measurement than the commanded pose (measured: 0.03 mm vs 0.9 mm median)."""
    train = synthetic.make_dense(ur10, 250, seed=5)
    rng = np.random.default_rng(6)
    q = train.poses.q_rad[:60] + rng.uniform(-1, 1, (60, 6)) * np.radians(2.0)
    _, S = synthetic.measure(train.truth, train.plate, train.holders_flange_mm, q, rng)
    poses = PoseSet(q, S, np.full(60, -1), np.zeros(60, dtype=int), source="sim")
    table = offline.build(train.poses, ur10, corrector="field-idw")
    data = validate.Commanded(poses, ur10.fk(q) @ table.X0, "sim")
    d = validate.offline_report(data, ur10, table, "field-idw")
    nominal, pred = (b["summary"] for b in d["blocks"])
    assert nominal["AP_P_median_mm"] > 0.3  # the hidden errors are visible after the rigid registration
    assert pred["AP_P_median_mm"] < 0.2 * nominal["AP_P_median_mm"]
    assert d["blocks"][1]["n_inside"] == 60 and len(d["notes"]) == 1


@pytest.fixture(scope="module")
def ur10() -> RobotModel:
    return RobotModel.load("ur10")


@pytest.mark.parametrize(("argv", "message"), [
    (["validate", "report", str(DATA / "series_B_calibration_handeye.csv"), "-o", "{tmp}"],
     "no commanded poses"),
    (["validate", "report", "{tmp}/missing.csv", "-o", "{tmp}"], "no such file"),
    (["validate", "report", str(SERIES_D), "-o", "{tmp}", "--corrector", "field"], "--corrector applies"),
    (["validate", "report", str(SERIES_D), "{tmp}", "-o", "{tmp}"], "not a session folder"),
    (["validate", "plan", "--nominal", "--cube", "auto", "-o", "{tmp}/s"], "give --table"),
    (["validate", "plan", "--table", "{table}", "--nominal", "--corrector", "field", "--cube", "auto", "-o",
      "{tmp}/s"], "either --nominal or --corrector"),
    (["validate", "plan", "--table", "{table}", "--nominal", "-o", "{tmp}/s"],
     "--cube auto or --cube-size-mm"),
    (["validate", "plan", "--table", "{table}", "--nominal", "--cube-size-mm", "200", "--plane", "C9", "-o",
      "{tmp}/s"], "diagonal plane 'C9'"),
    (["validate", "plan", "--table", "{table}", "--nominal", "--cube-size-mm", "200", "--cube-centre", "1,2",
      "-o", "{tmp}/s"], "--cube-centre"),
])
def test_bad_input_is_one_line(argv: list[str], message: str, tmp_path: Path, series_b_table: Path,
                               capsys: pytest.CaptureFixture) -> None:
    code, out, err = run([a.replace("{tmp}", str(tmp_path)).replace("{table}", str(series_b_table))
                          for a in argv], capsys)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "s").exists()  # nothing written


# ---- plan → run → report on the simulated cell (in-process fakes behind the CLI) -----------------------
CELL = Path(__file__).parent.parent / "drivers" / "sim" / "default_cell.toml"


@pytest.fixture(scope="module")
def sim_table(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A field table from an 8-target campaign on the simulated cell."""
    d = tmp_path_factory.mktemp("cal") / "s"
    assert main_ok(["plan", "--sample-targets", "8", "--seed", "0", "--samples", "4", "--settle-s", "0",
                    "-o", str(d)])
    assert main_ok(["run", str(d), "--robot", "fake", "--tracker", "fake", "--smr", "auto"])
    assert main_ok(["build", str(d), "--corrector", "field", "-o", str(d / "table.json")])
    return d / "table.json"


def main_ok(argv: list[str]) -> bool:
    from collector.cli import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    return not exc.value.code


def test_plan_run_report_nominal_and_corrected(sim_table: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture) -> None:
    from calib.plan import load_plan

    sessions = {}
    cube = ["--cube", "auto"]  # the corrected test picks the cube; the nominal one is asked for the same
    for mode in (["--corrector", "field"], ["--nominal"]):
        d = tmp_path / mode[-1].strip("-")
        code, out, err = run(["validate", "plan", "--table", str(sim_table), *mode, *cube,
                              "--cycles", "3", "--samples", "4", "--settle-s", "0", "--cell", str(CELL),
                              "-o", str(d)], capsys)
        assert code == 0, err
        plan = load_plan(d / "plan.json")
        v = plan.extra["validation"]
        assert v["kind"] == "iso9283" and v["cycles"] == 3 and plan.n_poses == 15
        assert all(c["ok"] for c in plan.checks.values())  # the campaign plan's checks, all passed
        # ISO order every cycle: P1, P5, P4, P3, P2; each cycle of a pose is its own plan pose
        assert [int(plan.target[p]) for p in plan.visit_pose] == [1, 5, 4, 3, 2] * 3
        assert sorted(map(int, plan.visit_pose)) == list(range(15))
        sessions[mode[-1]] = d
        c = v["cube"]
        cube = ["--cube-centre", ",".join(repr(float(x)) for x in c["centre_mm"]), "--cube-size-mm",
                repr(float(c["edge_mm"]))]
    # localcal run, a real process, against `localcal sim cell` (ur-rtde on loopback, tracker on a pty): the
    # same cell as the fakes the table was measured on (both built from the default cell file)
    with sim_cell_process(CELL) as (robot, tracker, _):
        for d in sessions.values():
            argv = ["run", str(d), "--robot", robot, "--tracker", tracker, "--smr", "auto"]
            r = subprocess.run([sys.executable, "-m", "collector", *argv], capture_output=True, text=True,
                               timeout=120)
            assert r.returncode == 0 and "15 of 15 poses" in r.stdout + r.stderr, r.stderr[-800:]
    # the same cube and poses in the base frame for both
    vn, vc = (load_plan(sessions[k] / "plan.json").extra["validation"] for k in ("--nominal", "field"))
    assert vn["cube"] == vc["cube"] and np.allclose(vn["poses_base"], vc["poses_base"])
    out_dir = tmp_path / "report"
    code, out, err = run(["validate", "report", str(sessions["--nominal"]), str(sessions["field"]), "-o",
                          str(out_dir), "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    nominal, corrected = d["blocks"]
    assert nominal["label"] == "nominal" and corrected["label"] == "corrected (field)"
    assert [p["cycles"] for p in corrected["poses"]] == [3] * 5 and d["cycles"] == 3
    ap_n = np.array([p["AP_P_mm"] for p in nominal["poses"]])
    ap_c = np.array([p["AP_P_mm"] for p in corrected["poses"]])
    # every cycle lands elsewhere on the simulated cell: RP_l > 0, about its configured 0.05 mm (3 cycles
    # per pose make each figure a rough estimate)
    rp = [p["RP_l_mm"] for b in (nominal, corrected) for p in b["poses"]]
    assert all(r is not None and r > 0.005 for r in rp) and 0.02 < np.median(rp) < 0.1, rp
    # the runner recorded what the UR controller reports; the report's header names it
    from collector.reporting import report_html

    seg = json.loads((sessions["field"] / "session.json").read_text())["segments"][0]
    assert seg["robot_controller_model"] == "UR10" and seg["robot_controller_version"].startswith("5.")
    h = report_html.header(str(sessions["field"]), "ur10", "shah", None, None)
    assert h["controller"].startswith(f"UR10, software {seg['robot_controller_version']} (ur://127.")
    # corrected AP below nominal by about the factor the table's cross-validation predicts, within its bound
    cv = json.loads(sim_table.read_text())["correctors"]["cross_validation"]
    factor = cv["field"]["p_median_mm"] / cv["global"]["p_median_mm"]
    assert np.median(ap_n) > 0.2
    assert np.median(ap_c) / np.median(ap_n) < 3 * factor
    assert np.median(ap_c) <= np.median(corrected["bound95_p_mm"])
    html = (out_dir / "validation.html").read_text()
    assert "corrected (field)" in html and "Per pose" in html and "RP_l" in html
