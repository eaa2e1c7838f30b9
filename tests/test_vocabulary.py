"""The project's vocabulary: the enums write the very strings the files and JSON always held, and the one
motion-time model, one `one_line` and one `software_version` are what every layer uses."""

from __future__ import annotations

import json
import signal
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from calib import errors, motion
from calib import plan as cplan
from calib import table as calib_table
from calib.kinematics import RobotModel
from collector import errors as collector_errors
from collector.campaign.engine import SMR_MODES, RunOptions, SmrMode, StopReason
from collector.reporting import report_html
from drivers import base, guard
from drivers.sim import cell as sim_cell
from drivers.sim import ur_controller

# the strings session files, `run --json` and plan.json have always held: the enums must not change them
STOP_REASONS = {"finished", "interrupted", "signal SIGTERM", "signal SIGHUP", "end_of_input",
                "protective_stop", "stopped_at_controller", "connection_lost", "tracker_unresponsive",
                "drift", "driver_error", "error"}


def test_stop_reasons_are_the_recorded_strings() -> None:
    assert {r.value for r in StopReason} == STOP_REASONS
    term = json.dumps({"stop_reason": StopReason.signal(signal.SIGTERM)})
    assert term == '{"stop_reason": "signal SIGTERM"}'
    assert f"{StopReason.CONNECTION_LOST}" == "connection_lost"
    assert StopReason("finished") is StopReason.FINISHED
    # every signal the run turns into a stop has its reason, and counts as interrupted (exit 130)
    for signum in base.STOP_SIGNALS:
        assert StopReason.signal(signum).interrupted
    assert StopReason.INTERRUPTED.interrupted
    assert not any(r.interrupted for r in StopReason if r not in (StopReason.INTERRUPTED, *map(
        StopReason.signal, base.STOP_SIGNALS)))


def test_smr_modes_and_visit_orders_are_the_option_and_file_strings(tmp_path: Path) -> None:
    assert SMR_MODES == ("auto", "manual") and RunOptions().smr == SmrMode.AUTO == "auto"
    assert cplan.ORDERS == ("target", "holder")
    model = RobotModel.load("ur10")
    rng = np.random.default_rng(3)
    targets = rng.uniform(-0.5, 0.5, (3, 6))
    for order in cplan.ORDERS:
        p = cplan.build_plan(model, targets, [1, 2, 3], cplan.pattern_offsets("ur6", 6), str(order))
        path = cplan.save_plan(p, tmp_path / f"{order}.json")
        assert json.loads(path.read_text())["order"] == order.value
        back = cplan.load_plan(path)
        assert back.order is cplan.VisitOrder(order.value) and back.order == order.value


def test_the_motion_time_model_is_one_function_everywhere() -> None:
    v, a = 1.0, 2.0  # v²/a = 0.5 rad: the profile is triangular below, trapezoidal above
    d = np.array([0.0, 0.125, 0.5, 2.0, -1.0])
    truth = np.array([0.0, 2 * np.sqrt(0.125 / a), 1.0, 2.0 / v + v / a, 0.0])  # closed forms
    assert np.allclose(motion.trapezoid_time_s(d, v, a), truth)
    assert cplan.trapezoid_duration is motion.trapezoid_time_s
    for x, t in zip(d, truth, strict=True):
        q0 = np.zeros(6)  # the guard takes the largest |joint change|: -1 rad is a 1 rad move
        expected = float(motion.trapezoid_time_s(abs(x), v, a))
        assert guard.move_time_s(q0, q0 + [0, 0, x, 0, 0, 0], v, a) == pytest.approx(expected)
        assert sim_cell._trapezoid_duration(float(x), v, a) == pytest.approx(t)
        # the simulated UR controller moves the cell's true trapezoid: the same time
        assert ur_controller.sim_move_time_s(float(x), v, a) == pytest.approx(t)


def test_the_simulated_cell_moves_for_the_model_time() -> None:
    cfg = sim_cell.CellConfig.default().replace(time_scale=1.0, protective_stop_every=0,
                                                protective_stop_probability=0.0)  # real time: the duration
    c = sim_cell.Cell(cfg)
    start = c.actual_joints()
    v, a = float(np.radians(30.0)), float(np.radians(60.0))
    target = start + np.radians([0, 0, 10.0, 0, 0, 0])
    duration = c.command_joints(target, v, a)
    c.close()
    assert duration == pytest.approx(float(motion.trapezoid_time_s(np.radians(10.0), v, a)), rel=1e-9)


def test_one_line_and_software_version_are_one_function() -> None:
    assert base.one_line is errors.one_line and collector_errors.one_line is errors.one_line
    assert errors.one_line(ValueError("a\n  b\tc ")) == "a b c" and errors.one_line(KeyError()) == "KeyError"
    assert errors.one_line("  two\nlines ") == "two lines" and errors.one_line("") == ""
    assert report_html.software_version is calib_table.software_version
    try:
        installed = metadata.version("localcal")
    except metadata.PackageNotFoundError:
        installed = "unknown"
    assert calib_table.software_version() == installed


def test_the_summary_types_name_every_key_the_evaluation_writes() -> None:
    """calib.summaries names the keys of evaluate()'s summaries (what report, figures and JSON read)."""
    from calib import evaluation, synthetic
    from calib.summaries import ComparisonSummary, HoldoutSummary, RigidBodySummary, TargetRow

    model = RobotModel.load("ur10")
    camp = synthetic.make_campaign(model, n_targets=4, n_fiducials=6, seed=2)
    d = evaluation.compare(camp.poses, model, plate=camp.plate).to_dict()
    assert set(d) == ComparisonSummary.__required_keys__
    assert set(d["targets"][0]) == TargetRow.__required_keys__
    assert set(d["rigid_body"]) == RigidBodySummary.__required_keys__  # a plate campaign: SMR triplets
    dense = synthetic.make_dense(model, 40, seed=1)
    h = evaluation.holdout_evaluation(dense.poses, model, H=5, seed=0, N=16).to_dict()
    assert set(h) == HoldoutSummary.__required_keys__
