"""`localcal robot|tracker|sim ...` against the fakes, the pty emulator and bad input (one-line errors)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from collector import cli
from collector.cli import hardware as cli_hardware
from collector.cli import sim as cli_sim
from collector.errors import UserError
from collector.services import hardware
from drivers.base import DriverError
from drivers.registry import open_robot, open_tracker, shared_cell
from drivers.serial_tracker import SerialTracker

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture
def app() -> typer.Typer:
    root = typer.Typer(no_args_is_help=True, pretty_exceptions_enable=False)
    cli_hardware.register(root)
    cli_sim.register(root)
    return root


@pytest.fixture
def run_main(capsys: pytest.CaptureFixture):
    """The real collector.cli.main, as the console script runs it: returns (exit code, stdout, stderr)."""

    def run(*argv: str) -> tuple[int, str, str]:
        with pytest.raises(SystemExit) as exc:
            cli.main(list(argv))
        out = capsys.readouterr()
        return exc.value.code, out.out, out.err

    return run


@pytest.fixture(autouse=True)
def home_default_cell():
    """The process-wide fake cell starts every test at home, out of protective stop."""
    cell = shared_cell()
    cell.clear_protective_stop()
    cell.set_joints(np.radians(cell.config.home_deg))
    yield


def test_robot_status_json(app: typer.Typer) -> None:
    res = runner.invoke(app, ["robot", "status", "fake", "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["connected"] and d["safety"] == "normal" and d["mode"] == "idle"
    np.testing.assert_allclose(d["joints_deg"], shared_cell().config.home_deg, atol=1e-4)


def test_robot_status_text(app: typer.Typer) -> None:
    res = runner.invoke(app, ["robot", "status", "fake"])
    assert res.exit_code == 0 and "safety     normal" in res.stdout and "joints_deg -178.000" in res.stdout


def test_robot_move_then_tracker_sees_it(app: typer.Typer) -> None:
    before = json.loads(runner.invoke(app, ["tracker", "measure", "fake", "--holder", "1", "--json"]).stdout)
    home = shared_cell().config.home_deg
    target = [v + 1.0 for v in home]
    res = runner.invoke(app, ["robot", "move", "fake", "--joints", ",".join(map(str, target)), "--json"])
    assert res.exit_code == 0, res.output
    np.testing.assert_allclose(json.loads(res.stdout)["joints_deg"], target, atol=1e-4)
    limits = json.loads(res.stdout)["limits"]
    assert limits == "ur10 model joint limits; speed 0.1..30 deg/s, accel 0.1..60 deg/s^2"
    after = json.loads(runner.invoke(app, ["tracker", "measure", "fake", "--holder", "1", "--json"]).stdout)
    moved = np.linalg.norm([after[k] - before[k] for k in ("x_mm", "y_mm", "z_mm")])
    assert moved > 5.0


def test_tracker_measure_json_fields(app: typer.Typer) -> None:
    res = runner.invoke(app, ["tracker", "measure", "fake", "--holder", "2", "--samples", "30", "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["state"] == "ok" and d["n_samples"] == 30 and d["holder"] == 2
    truth = shared_cell().truth().smr_true_mm[1]
    assert np.linalg.norm(np.array([d["x_mm"], d["y_mm"], d["z_mm"]]) - truth) < 0.06
    assert 0.005 < d["std_x_mm"] < 0.04


def test_tracker_status_text(app: typer.Typer) -> None:
    res = runner.invoke(app, ["tracker", "status", "fake"])
    assert res.exit_code == 0 and "state         ok" in res.stdout and "SIMTRACKER" in res.stdout


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["robot", "move", "fake", "--joints", "0,-90,x,-90,-90,0"],
         "--joints '0,-90,x,-90,-90,0': expected one or more numbers"),
        (["robot", "move", "fake", "--joints", "1_0,-90,90,-90,-90,0"], "--joints '1_0,-90,90,-90,-90,0'"),
        (["robot", "move", "fake", "--joints", "0,-90,90"], "got 3 values, the robot has 6 joints"),
        (["robot", "move", "fake", "--joints", "0,-90,400,-90,-90,0"], "joint 3 (joint3) target 400.000 deg"),
        (["robot", "move", "fake", "--joints", "0,-90,90,-90,-90,0", "--speed-deg-s", "45"],
         "speed 45.000 deg/s is over the cap of 30.000 deg/s"),
        (["robot", "move", "fake", "--joints", "0,-90,90,-90,-90,0", "--speed-deg-s", "-5"],
         "--speed-deg-s must be a positive number of deg/s, got -5"),
        (["robot", "move", "fake", "--joints", "0,-90,90,-90,-90,0", "--accel-deg-s2", "0"],
         "--accel-deg-s2 must be a positive number of deg/s^2, got 0"),
        (["robot", "move", "fake", "--joints", "0,-90,90,-90,-90,0", "--speed-deg-s", "0.01"],
         "speed 0.01 deg/s is under the minimum of 0.1 deg/s"),
        (["robot", "status", "abb://1.2.3.4"], "unknown robot URL 'abb://1.2.3.4'"),
        (["tracker", "measure", "fake", "--holder", "4"], "--holder must be 1, 2 or 3"),
        (["tracker", "status", "serial:/dev/does-not-exist"], "cannot open serial port /dev/does-not-exist"),
        (["sim", "ur", "--host", "10.0.0.7"], "--host 10.0.0.7: the simulated UR controller binds to 127"),
        (["sim", "tracker", "--fault", "p_smoke=1"], "unknown fault setting 'p_smoke'"),
    ],
)
def test_errors_are_one_line_exit_2(run_main, argv: list[str], message: str) -> None:
    code, out, err = run_main(*argv)
    assert code == 2
    assert err.startswith("localcal: error: ") and message in err, err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_real_robot_move_asks_and_refuses_on_no(run_main, monkeypatch: pytest.MonkeyPatch) -> None:
    asked = []
    monkeypatch.setattr(typer, "confirm", lambda text: asked.append(text) or False)
    monkeypatch.setattr(sys.stdin, "isatty", lambda: True)
    code, _, err = run_main("robot", "move", "ur://192.168.1.10", "--joints", "0,-90,90,-90,-90,0")
    assert code == 1 and err == "localcal: aborted\n"  # declined: exit 1, as at end of input
    assert asked and "REAL robot at 192.168.1.10" in asked[0]


def test_real_robot_move_with_yes_skips_the_question(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(typer, "confirm", lambda text: pytest.fail("must not ask with --yes"))
    import drivers.registry as registry

    opened = []

    def fake_open_robot(url, *, confirm=None, **_options):
        opened.append(confirm("192.168.1.10"))
        raise DriverError("stop here")

    monkeypatch.setattr(hardware, "open_robot", fake_open_robot)
    assert registry.open_robot is not fake_open_robot
    with pytest.raises(DriverError, match="stop here"):
        hardware.robot_move("ur://192.168.1.10", "0,-90,90,-90,-90,0", confirm=lambda h: True)
    assert opened == [True]


def test_tracker_with_no_answer_is_one_line(run_main) -> None:
    master, slave = os.openpty()
    try:
        code, _, err = run_main("tracker", "status", f"serial:{os.ttyname(slave)}")
    finally:
        os.close(master)
        os.close(slave)
    assert code == 2 and "no answer from tracker" in err


def test_parse_faults() -> None:
    plan = cli_sim.parse_faults(["seed=4", "p_drop=0.25", "at_command=3:disconnect"])
    assert plan.seed == 4 and plan.p_drop == 0.25 and plan.at_command == {3: "disconnect"}
    assert cli_sim.parse_faults([]) is None
    with pytest.raises(UserError, match="use KEY=VALUE"):
        cli_sim.parse_faults(["p_drop"])


@pytest.mark.sim
def test_sim_tracker_serves_a_pty_until_killed(tmp_path: Path) -> None:
    """`localcal sim tracker --state F` in its own process: measure it, and it sees our in-process arm."""
    from drivers.sim.cell import Cell, CellConfig

    state = tmp_path / "cell.state"
    arm = Cell(CellConfig.default(), shared_state=state)
    arm.set_joints(arm.actual_joints() + np.radians(0.5))
    code = "import sys; from collector.cli import main; main(sys.argv[1:])"
    proc = subprocess.Popen([sys.executable, "-c", code, "sim", "tracker", "--state", str(state)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/"), proc.stderr.read() if proc.poll() is not None else path
        with SerialTracker(path) as tracker:
            m = tracker.measure(3, 20)
        assert np.linalg.norm(m.point_mm - arm.truth().smr_true_mm[2]) < 0.06
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        arm.close()
    assert proc.returncode in (0, -15)


@pytest.mark.sim
@pytest.mark.timeout(60)
def test_sim_cell_serves_ur_and_tracker_on_one_arm() -> None:
    """`localcal sim cell`: move through ur-rtde, measure through the pty; both see one simulated arm."""
    pytest.importorskip("rtde_control")
    from drivers.sim.cell import Cell, CellConfig

    host = "127.0.0.93"
    code = "import sys; from collector.cli import main; main(sys.argv[1:])"
    proc = subprocess.Popen([sys.executable, "-c", code, "sim", "cell", "--host", host], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        tracker_line, robot_line, ready = (proc.stdout.readline().strip() for _ in range(3))
        assert tracker_line.startswith("tracker serial:/dev/"), proc.stderr.read() if proc.poll() else ""
        assert robot_line == f"robot ur://{host}" and ready.startswith("ur_controller: ready")
        twin = Cell(CellConfig.default())  # same config and seed: the same hidden errors as the served arm
        q = twin.actual_joints() + np.radians([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
        with open_robot(robot_line.split()[1]) as robot, open_tracker(tracker_line.split()[1]) as tracker:
            robot.move_joints(q, 0.2, 0.5)
            measured = np.stack([tracker.measure(h, 20).point_mm for h in (1, 2, 3)])
        twin.set_joints(q)
        assert np.abs(measured - twin.truth().smr_true_mm).max() < 0.1  # noise + repeatability
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:  # never leave it behind; a hang on SIGTERM is a failure
            proc.kill()
            proc.wait(timeout=5)
    assert proc.returncode in (0, -15), proc.stderr.read()


@pytest.mark.parametrize("signum, q, start", [
    (None, np.radians([1.0, 2, 3, 4, 5, 6]),
     "interrupted (Ctrl-C): the arm was stopped: read back at rest at joints_deg 1.000, 2.000, 3.000, 4.000, "
     "5.000, 6.000"),
    (1, None, "stopped by SIGHUP: a stop was sent, but the arm could not be read back at rest (the link to "
              "the robot is down within 2 s); it may still be moving: keep clear"),
])
def test_an_interrupted_move_says_only_what_was_read(signum: int | None, q: np.ndarray | None,
                                                     start: str) -> None:
    stop = hardware.MoveInterrupted(signum, q, "the link to the robot is down within 2 s")
    assert str(stop).startswith(start) and "\n" not in str(stop)
    assert stop.exit_code == 128 + (signum or 2)
    assert ("the arm was stopped" in str(stop)) == (q is not None)
    assert "measured" not in str(stop)
