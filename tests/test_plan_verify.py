"""verify_plan: the re-check before motion, on plans as `localcal plan` writes them and as hands edit them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import run

from calib import plan as cplan
from collector.campaign import planning
from collector.campaign.planning import PlanVerdict, verify_plan


@pytest.fixture(scope="module")
def plan_doc(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A sampled plan as its file holds it (order holder: visits at the same pose repeat)."""
    plan = planning.sample_plan(None, 3, seed=2, order="holder")
    path = cplan.save_plan(plan, tmp_path_factory.mktemp("p") / "plan.json")
    return json.loads(path.read_text())


def verdict(doc: dict) -> PlanVerdict:
    return verify_plan(cplan.Plan.from_json(json.loads(json.dumps(doc))))


def edited(doc: dict) -> dict:
    return json.loads(json.dumps(doc))


def test_a_clean_plan_is_ok(plan_doc: dict) -> None:
    v = verdict(plan_doc)
    assert v.ok and v.problems == [] and v.failed_checks == []
    with pytest.raises(AttributeError):
        v.problems = ["x"]  # type: ignore[misc]  # frozen


def test_a_changed_pose_is_a_problem(plan_doc: dict) -> None:
    d = edited(plan_doc)
    d["poses"][7]["q_deg"][1] += 0.25
    v = verdict(d)
    t, f = d["poses"][7]["target"], d["poses"][7]["fiducial"]
    assert not v.ok and any(f"pose 7 (target {t}, fiducial {f}) differs by 0.25°" in p for p in v.problems)
    d = edited(plan_doc)  # a target moved, its poses kept: every pose of it differs
    d["targets"][0]["q_deg"][0] += 1.0
    assert len([p for p in verdict(d).problems if "differs by 1°" in p]) == 5  # five shown ...
    assert any("17 poses differ" in p for p in verdict(d).problems)  # ... and the count


def test_a_widened_envelope_is_a_problem(plan_doc: dict) -> None:
    d = edited(plan_doc)
    d["envelope"]["q_max_deg"][3] += 5.0
    (p,) = verdict(d).problems
    assert p.startswith("the envelope of joint 4 [") and "wider than the poses' box + 2°" in p
    d = edited(plan_doc)  # narrowed below a pose: the guard would refuse it mid-campaign
    d["envelope"]["q_min_deg"][0] = max(q["q_deg"][0] for q in d["poses"]) - 0.1
    assert any("outside the plan's envelope" in p for p in verdict(d).problems)


def test_visits_and_poses_inconsistent(plan_doc: dict) -> None:
    d = edited(plan_doc)
    del d["visits"][4]
    (p,) = verdict(d).problems
    assert "visits do not measure every pose with each holder exactly once (missing [(" in p
    d = edited(plan_doc)
    d["visits"][4]["holders"] = [1] if d["visits"][4]["holders"] != [1] else [2]
    assert any("exactly once" in p and "1 repeated" in p for p in verdict(d).problems)
    d = edited(plan_doc)
    d["poses"][3]["fiducial"] = d["poses"][4]["fiducial"]
    assert any("exactly once" in p for p in verdict(d).problems)
    d = edited(plan_doc)
    d["poses"][3]["target"] = 99
    assert verdict(d).problems == ["poses name target(s) [99] that targets does not list"]


def test_stored_results_that_differ_from_the_rerun(plan_doc: dict) -> None:
    d = edited(plan_doc)
    d["checks"]["planes"] = {"ok": False, "poses": [2], "detail": "1 pose(s) too near a plane"}
    (p,) = verdict(d).problems
    assert p == "check planes: the plan records FAIL at poses [2] but re-run it is ok"
    d = edited(plan_doc)
    del d["checks"]["paths"]
    assert verdict(d).problems == ["check paths is not recorded in the plan (re-run: ok)"]
    d["checks"]["paths"] = "ok"
    assert verdict(d).problems == ["check paths is not recorded in the plan (re-run: ok)"]
    d = edited(plan_doc)
    d["checks"]["no_such_check"] = {"ok": True, "poses": [], "detail": ""}
    assert verdict(d).problems == ["the plan records a check 'no_such_check' that this localcal does not run"]
    d = edited(plan_doc)  # the inputs of the checks lose the mounting plane
    d["check_setup"]["planes"] = d["check_setup"]["planes"][1:]
    assert any("lacks the robot's mounting plane" in p for p in verdict(d).problems)
    d = edited(plan_doc)
    del d["check_setup"]
    assert any("records no check_setup" in p for p in verdict(d).problems)
    d = edited(plan_doc)
    d["check_setup"]["path_step_deg"] = "fine"
    assert any("check_setup.path_step_deg must be a number" in p for p in verdict(d).problems)


def test_an_edited_pose_into_the_floor_fails_its_checks(plan_doc: dict) -> None:
    """A target edited consistently (its poses and the envelope too) still has to pass the re-run checks:
    here its upper arm hangs below the mounting plane."""
    d = edited(plan_doc)
    k = d["poses"][0]["target"]
    delta = 90.0 - next(t for t in d["targets"] if t["target"] == k)["q_deg"][1]
    for e in [*d["targets"], *d["poses"]]:
        if e["target"] == k:
            e["q_deg"][1] += delta
    q = np.array([e["q_deg"] for e in d["poses"]])
    d["envelope"] = {"q_min_deg": (q.min(0) - 2).tolist(), "q_max_deg": (q.max(0) + 2).tolist()}
    d["check_setup"]["start_deg"] = None  # the start is outside the new box: the envelope stays tight
    v = verdict(d)
    assert any(f.startswith("planes: ") and "below the mounting plane" in f for f in v.failed_checks)
    assert "check planes: the plan records ok but re-run it is FAIL at poses [0, 1, " in " ".join(v.problems)


def test_a_forced_plan_lists_its_failed_checks(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    targets = tmp_path / "T.csv"
    # target 1 sits on the wrist singularity (q5 = 0.5 deg), target 2 has its elbow on the mounting plane
    targets.write_text("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n"
                       "1,20,-70,80,-60,0.5,0\n2,20,20,60,-60,60,0\n")
    code, _, err = run(["plan", str(targets), "--robot", "ur10", "-o", str(tmp_path / "s")], capsys)
    assert code == 2 and "planes" in err and "configuration" in err
    code, _, err = run(["plan", str(targets), "--robot", "ur10", "--force", "-o", str(tmp_path / "s")],
                       capsys)
    assert code == 0, err
    v = verify_plan(cplan.load_plan(tmp_path / "s" / "plan.json"))
    assert v.problems == [] and not v.ok
    names = [f.split(":")[0] for f in v.failed_checks]
    assert "configuration" in names and "planes" in names
    assert any("pose 0 (target 1" in f for f in v.failed_checks)


def test_verify_changes_nothing(plan_doc: dict) -> None:
    plan = cplan.Plan.from_json(edited(plan_doc))
    before = json.dumps(plan.to_json())
    assert verify_plan(plan).ok
    assert json.dumps(plan.to_json()) == before


def test_a_plan_without_a_tracker_verifies_with_skipped_visibility(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture) -> None:
    targets = tmp_path / "T.csv"
    targets.write_text("target,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n5,20,-70,80,-60,60,0\n")
    code, _, err = run(["plan", str(targets), "--robot", "ur10", "--start-deg", "0,-90,90,-90,-90,0",
                        "-o", str(tmp_path / "s")], capsys)
    assert code == 0, err
    plan = cplan.load_plan(tmp_path / "s" / "plan.json")
    assert plan.checks["line_of_sight"]["skipped"] and plan.check_setup["tracker"] is None
    assert plan.check_setup["start_deg"] == [0, -90, 90, -90, -90, 0]
    assert verify_plan(plan).ok
    plan.check_setup["start_deg"] = [0, 90, 90, -90, -90, 0]  # a start with the upper arm hanging down
    v = verify_plan(plan)
    assert any("paths" in p and "re-run it is FAIL" in p for p in v.problems)
    assert any("transit start → visit 0 (pose 0)" in f for f in v.failed_checks)
