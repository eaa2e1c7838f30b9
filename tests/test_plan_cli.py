"""`localcal plan | teach` end to end in temporary folders, and their one-line errors."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from calib.plan import load_plan
from collector.campaign import planning
from collector.cli import main
from drivers import registry
from drivers.sim.cell import DEFAULT_CONFIG, Cell, CellConfig


def run(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    """main() as the console script runs it: exit code, stdout, stderr."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out = capsys.readouterr()
    return int(exc.value.code or 0), out.out, out.err


def one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("localcal: error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def visible_targets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A TARGETS.csv of four targets the default cell's tracker sees with all their fiducials."""
    plan = planning.sample_plan(None, 4, seed=11)
    path = tmp_path_factory.mktemp("targets") / "TARGETS.csv"
    rows = ["target," + ",".join(f"q{i}_deg" for i in range(1, 7))]
    rows += [f"{10 + k}," + ",".join(f"{v:.9f}" for v in np.degrees(q))
             for k, q in enumerate(plan.target_q_rad)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_plan_from_targets_writes_a_checked_plan(tmp_path: Path, visible_targets: Path,
                                                 capsys: pytest.CaptureFixture) -> None:
    session = tmp_path / "s1"
    code, out, err = run(["plan", str(visible_targets), "--robot", "ur10", "--cell", str(DEFAULT_CONFIG),
                          "--order", "holder", "-o", str(session)], capsys)
    assert code == 0, err
    plan = load_plan(session / "plan.json")
    assert sorted(plan.target_id) == [10, 11, 12, 13] and plan.n_poses == 4 * 17 and plan.order == "holder"
    assert all(c["ok"] and not c.get("skipped") for c in plan.checks.values())
    assert "ordering saves" in out and "wrote" in out
    assert Cell(CellConfig.default()).smr_visible(plan.q_rad).all()
    # written again into a folder without recordings: replaced, with a note
    code, _, err = run(["plan", str(visible_targets), "--robot", "ur10", "--cell", str(DEFAULT_CONFIG),
                        "-o", str(session)], capsys)
    assert code == 0 and "replaced the previous plan" in err
    assert load_plan(session / "plan.json").order == "target"
    # a folder with recordings keeps its plan
    (session / "segment-000.mcap").write_bytes(b"")
    before = (session / "plan.json").read_text()
    code, _, err = run(["plan", str(visible_targets), "--robot", "ur10", "-o", str(session)], capsys)
    assert code == 2 and "has recordings" in one_line_error(err)
    assert (session / "plan.json").read_text() == before


def test_dry_run_json_writes_nothing(tmp_path: Path, visible_targets: Path,
                                     capsys: pytest.CaptureFixture) -> None:
    code, out, err = run(["plan", str(visible_targets), "--robot", "ur10", "--tracker-pose",
                          "2200,400,600,0,0,170", "--dry-run", "--json", "-o", str(tmp_path / "s")], capsys)
    assert code == 0, err
    s = json.loads(out)
    assert s["poses"] == 68 and s["visits"] == 68 and s["targets"] == 4
    assert s["smr_moves"] == 3 * 68 and s["smr_moves_other_order"] == 3 * 4
    assert s["travel_saved_deg"] >= 0 and s["duration_s"] > 0 and s["ok"]
    assert not (tmp_path / "s").exists()
    # without a tracker pose the visibility checks are skipped, not passed
    code, out, _ = run(["plan", str(visible_targets), "--robot", "ur10", "--dry-run", "--json",
                        "--smr", "auto"], capsys)
    s = json.loads(out)
    assert code == 0 and s["checks"]["line_of_sight"].get("skipped") and s["estimate"]["operator_s"] == 0


def test_sample_targets(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    code, out, err = run(["plan", "--sample-targets", "3", "--seed", "5", "-o", str(tmp_path / "s")], capsys)
    assert code == 0, err
    plan = load_plan(tmp_path / "s" / "plan.json")
    assert len(plan.target_id) == 3 and all(c["ok"] for c in plan.checks.values())
    assert plan.extra["sampled"]["seed"] == 5
    code, _, err = run(["plan", "--sample-targets", "3", "--robot", "ur5e", "--dry-run"], capsys)
    assert code == 2 and "not the cell's robot" in one_line_error(err)


def test_failed_checks_need_force(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    targets = tmp_path / "T.csv"
    # target 1 sits on the wrist singularity (q5 = 0.5 deg), target 2 is ordinary
    targets.write_text("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n"
                       "1,20,-70,80,-60,0.5,0\n2,20,-70,80,-60,60,0\n")
    code, _, err = run(["plan", str(targets), "--robot", "ur10", "-o", str(tmp_path / "s")], capsys)
    line = one_line_error(err)
    assert code == 2 and "configuration" in line and "pose 0 (target 1" in line
    assert not (tmp_path / "s").exists()
    code, out, err = run(["plan", str(targets), "--robot", "ur10", "--force", "-o", str(tmp_path / "s")],
                         capsys)
    assert code == 0, err
    checks = load_plan(tmp_path / "s" / "plan.json").checks
    plan = load_plan(tmp_path / "s" / "plan.json")
    bad = checks["configuration"]["poses"]
    assert not checks["configuration"]["ok"] and set(plan.target[bad]) == {1}


@pytest.mark.parametrize(("content", "message"), [
    ("target,q1,q2,q3,q4,q5,q6\n1,0,0,0,0,0,0\n", "T.csv:1: header must be target,q1_deg"),
    ("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n1,0,0,x,0,0,0\n", "T.csv:2: column q3_deg"),
    ("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n1,0,0,0,0,0,0\n1,1,0,0,0,0,0\n",
     "T.csv:3: target 1 repeats"),
    ("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg\n1,0,0,0,0,0\n", "6 joints"),
    ("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n1.5,0,0,0,0,0,0\n", "T.csv:2: column target"),
])
def test_bad_targets_file(tmp_path: Path, content: str, message: str, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "T.csv"
    path.write_text(content)
    code, _, err = run(["plan", str(path), "--robot", "ur10", "--dry-run"], capsys)
    assert code == 2 and message in one_line_error(err)


def test_bad_options(tmp_path: Path, visible_targets: Path, capsys: pytest.CaptureFixture) -> None:
    t = str(visible_targets)
    cases = [
        (["plan", "--robot", "ur10", "--dry-run"], "either TARGETS"),
        (["plan", t, "--robot", "ur10"], "-o SESSION"),
        (["plan", t, "--dry-run"], "which robot"),
        (["plan", t, "--robot", "ur10", "--pattern", "paper", "--dry-run"], "7-joint"),
        (["plan", t, "--robot", "ur10", "--pattern", "nope.csv", "--dry-run"], "nope.csv"),
        (["plan", t, "--robot", "ur10", "--order", "random", "--dry-run"], "--order"),
        (["plan", t, "--robot", "ur10", "--tracker-pose", "1,2,3", "--dry-run"], "--tracker-pose"),
        (["plan", t, "--robot", "ur10", "--start-deg", "1,2", "--dry-run"], "--start-deg"),
        (["plan", t, "--robot", "ur10", "--smr", "two", "--dry-run"], "--smr"),
        (["plan", t, "--robot", "ur10", "--cell", str(DEFAULT_CONFIG), "--tracker-pose", "0,0,0,0,0,0",
          "--dry-run"], "not both"),
    ]
    for argv, message in cases:
        code, _, err = run(argv, capsys)
        assert code == 2 and message in one_line_error(err), (argv, err)
    bad_plate = tmp_path / "plate.toml"
    bad_plate.write_text("holders_mm = [[0, 0, 30], [1, 2, 3]]\n")
    code, _, err = run(["plan", t, "--robot", "ur10", "--plate", str(bad_plate), "--dry-run"], capsys)
    assert code == 2 and "plate.toml: holders_mm must be three" in one_line_error(err)
    code, out, err = run(["plan", t, "--robot", "ur10", "--speed-deg-s", "90", "--dry-run", "--json"], capsys)
    assert code == 0 and "capped" in err
    assert np.isclose(json.loads(out)["motion"]["speed_deg_s"], np.degrees(0.5))  # the guard's cap


def test_plate_and_acceptance_change_the_visibility_check(tmp_path: Path, visible_targets: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    base = ["plan", str(visible_targets), "--robot", "ur10", "--cell", str(DEFAULT_CONFIG), "--dry-run",
            "--json"]
    code, out, _ = run(base + ["--acceptance-deg", "5"], capsys)  # a 5 deg cone: SMRs face away
    assert code == 2 and len(json.loads(out)["checks"]["incidence"]["poses"]) > 0
    plate = tmp_path / "plate.toml"  # the SMRs look sideways (flange x): away from the tracker
    plate.write_text("holders_mm = [[70, 0, 30], [-35, 62, 30], [-42, -50, 30]]\nsmr_facing = [1, 0, 0]\n")
    code, out, _ = run(base + ["--plate", str(plate)], capsys)
    assert code == 2 and not json.loads(out)["checks"]["incidence"]["ok"]
    plate.write_text("holders_mm = [[70, 0, 30], [-35, 62, 30], [-42, -50, 30]]\n")  # the cell's plate
    code, out, _ = run(base + ["--plate", str(plate)], capsys)
    assert code == 0 and json.loads(out)["ok"]


def test_pattern_file(tmp_path: Path, visible_targets: Path, capsys: pytest.CaptureFixture) -> None:
    pattern = tmp_path / "p.csv"
    pattern.write_text("q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n2,0,0,0,0,3\n-2,0,0,0,0,-3\n0,2,2,2,2,2\n")
    code, out, err = run(["plan", str(visible_targets), "--robot", "ur10", "--pattern", str(pattern),
                          "-o", str(tmp_path / "s"), "--force"], capsys)
    assert code == 0, err
    plan = load_plan(tmp_path / "s" / "plan.json")
    assert plan.n_poses == 4 * 4 and plan.pattern == "p.csv"
    want = [[2, 0, 0, 0, 0, 3], [-2, 0, 0, 0, 0, -3], [0, 2, 2, 2, 2, 2]]
    assert np.allclose(np.degrees(plan.offsets_rad), want)
    # the shipped example by name
    code, out, err = run(["plan", str(visible_targets), "--robot", "ur10", "--pattern", "ur6-8", "--dry-run",
                          "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["poses"] == 4 * 9
    pattern.write_text("q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n2,0,0,0,0,3\n0,0,0,0,0,0\n")
    code, _, err = run(["plan", str(visible_targets), "--robot", "ur10", "--pattern", str(pattern),
                        "--dry-run"], capsys)
    assert code == 2 and "p.csv:3" in one_line_error(err)


# ---- teach ----------------------------------------------------------------------------------------
def test_teach_appends_what_the_robot_reads(tmp_path: Path) -> None:
    cell = registry.shared_cell()
    taught = np.radians([[10.0, -80, 70, -40, 60, 5], [-20.0, -90, 100, -60, 45, 30]])
    answers = iter(["", "", "q"])
    echoed: list[str] = []

    def prompt(text: str) -> str:
        answer = next(answers)
        k = len([e for e in echoed if e.startswith("target")])
        if answer == "" and k < len(taught):
            cell.set_joints(taught[k])  # the operator jogged the arm
        return answer

    path = tmp_path / "TARGETS.csv"
    with registry.open_robot("fake", read_only=True) as robot:
        rows = planning.teach(robot, path, prompt, echoed.append)
        assert [r["target"] for r in rows] == [0, 1] and np.allclose([r["q_deg"] for r in rows],
                                                                     np.degrees(taught), atol=1e-5)
        ids, q = planning.read_targets(path, 6)
        assert list(ids) == [0, 1] and np.allclose(q, taught, atol=1e-7)
        # a second session continues the numbering; end of input ends it like q
        answers = iter([""])
        echoed.clear()

        def prompt2(text: str) -> str:
            try:
                return next(answers)
            except StopIteration:
                raise EOFError from None

        cell.set_joints(taught[0] + 0.1)
        assert len(planning.teach(robot, path, prompt2, echoed.append)) == 1
    ids, q = planning.read_targets(path, 6)
    assert list(ids) == [0, 1, 2] and np.allclose(q[2], taught[0] + 0.1, atol=1e-7)


def test_teach_cli(tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    first, second = [5.0, -85, 75, -45, 55, 10], [8.0, -85, 75, -45, 55, 10]
    registry.shared_cell().set_joints(np.radians(first))
    monkeypatch.setattr("sys.stdin", io.StringIO("\n\nq\n"))  # Enter twice without jogging
    path = tmp_path / "T.csv"
    code, out, err = run(["teach", str(path), "--robot", "fake"], capsys)
    assert code == 0, err
    ids, q = planning.read_targets(path, 6)
    assert list(ids) == [0] and np.allclose(np.degrees(q[0]), first)
    assert "not recorded: the same joints as the last target recorded (target 0)" in out
    assert "1 target(s) added" in out
    # the file it wrote plans as it is
    code, _, err = run(["plan", str(path), "--robot", "ur10", "--dry-run", "--force"], capsys)
    assert code == 0, err
    registry.shared_cell().set_joints(np.radians(second))  # jogged: a new target
    monkeypatch.setattr("sys.stdin", io.StringIO("\n"))  # --json: prompts on stderr, JSON on stdout
    code, out, err = run(["teach", str(path), "--robot", "fake", "--json"], capsys)
    assert code == 0 and json.loads(out)["added"][0]["target"] == 1 and "Enter to record" in err
    # back at the first target's joints (not the last row): a duplicate of target 0, refused too
    registry.shared_cell().set_joints(np.radians(first) + np.radians(0.004))  # within the tolerance
    monkeypatch.setattr("sys.stdin", io.StringIO("\n"))
    code, out, err = run(["teach", str(path), "--robot", "fake", "--json"], capsys)
    assert code == 0 and json.loads(out)["added"] == [] and "a duplicate of target 0" in err
    assert list(planning.read_targets(path, 6)[0]) == [0, 1]
    path.write_text("target,q1_deg\n0,1\n")
    code, _, err = run(["teach", str(path), "--robot", "fake"], capsys)
    assert code == 2 and "header must be" in one_line_error(err)


# ---- defaults and hints ---------------------------------------------------------------------------
def test_smr_default_is_runs(visible_targets: Path, capsys: pytest.CaptureFixture) -> None:
    """plan and run default to the same --smr (auto): the dry-run estimate is what a default run does."""
    import inspect

    from collector.cli_campaign import run as cmd_run
    from collector.cli_plan import cmd_plan

    run_default = inspect.signature(cmd_run).parameters["smr"].default
    assert inspect.signature(cmd_plan).parameters["smr"].default == run_default == "auto"
    code, out, err = run(["plan", str(visible_targets), "--robot", "ur10", "--dry-run", "--json"], capsys)
    s = json.loads(out)
    assert code == 0, err
    assert s["estimate"]["smr"] == "auto" and s["estimate"]["operator_s"] == 0 and "no SMR moves" in \
        s["operator_actions"][0]
    code, out, _ = run(["plan", str(visible_targets), "--robot", "ur10", "--dry-run", "--json", "--smr",
                        "manual"], capsys)
    assert json.loads(out)["estimate"]["operator_s"] == 3 * 68 * 20.0


def test_radians_and_separator_hints(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "T.csv"
    path.write_text("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n1,0.35,-1.22,1.4,-1.05,1.05,0.1\n")
    code, _, err = run(["plan", str(path), "--robot", "ur10", "--dry-run", "--force"], capsys)
    assert code == 0 and "T.csv: every joint value is within ±6.28°: are the joints in radians?" in err
    path.write_text("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n1,20,-70,80,-60,60,0\n")
    code, _, err = run(["plan", str(path), "--robot", "ur10", "--dry-run"], capsys)
    assert code == 0 and "radians" not in err
    # a spreadsheet's semicolons and decimal commas: the hint names plan's own options, which read it
    path.write_text("target;q1_deg;q2_deg;q3_deg;q4_deg;q5_deg;q6_deg\n1;20;-70;80;-60;60,5;0\n")
    code, _, err = run(["plan", str(path), "--robot", "ur10", "--dry-run"], capsys)
    line = one_line_error(err)
    assert code == 2 and "give `plan --separator ';'` (and --decimal ','" in line
    code, out, err = run(["plan", str(path), "--robot", "ur10", "--dry-run", "--json", "--separator", ";",
                          "--decimal", ","], capsys)
    assert code == 0, err
    assert json.loads(out)["poses"] == 17
    code, _, err = run(["plan", str(path), "--robot", "ur10", "--dry-run", "--separator", ";;"], capsys)
    assert code == 2 and "separator" in one_line_error(err)


def test_mount_clearance_option(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "T.csv"
    path.write_text("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n1,20,-70,80,-60,60,0\n")
    code, out, _ = run(["plan", str(path), "--robot", "ur10", "--dry-run", "--json"], capsys)
    assert code == 0 and json.loads(out)["checks"]["planes"]["ok"]
    plan = planning.plan_from_targets(path, planning.RobotModel.load("ur10"), None,
                                      planning.resolve_setup(), planning.Options())
    low = plan.checks["planes"]["lowest_mm"]
    code, out, err = run(["plan", str(path), "--robot", "ur10", "--dry-run", "--json",
                          "--mount-clearance-mm", str(low + 1.0)], capsys)
    s = json.loads(out)
    assert code == 2 and not s["checks"]["planes"]["ok"] and f"(clearance {low + 1.0:g} mm)" in \
        s["checks"]["planes"]["detail"]
    code, out, _ = run(["plan", str(path), "--robot", "ur10", "--dry-run", "--json",
                        "--mount-clearance-mm", str(low - 1.0)], capsys)
    assert code == 0 and json.loads(out)["ok"]
