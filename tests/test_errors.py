"""The error vocabulary: a LocalcalError (or OSError) is one line and exit 2; anything else is a bug,
shown as its traceback and one line asking for a report, exit 1 — so a bug never looks like bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from helpers import run

from calib.errors import DataError, DeviceError, InputError, LocalcalError, one_line
from calib.handeye import DegenerateCalibration
from calib.kinematics import KinematicsError, RobotModel
from collector import cli
from collector.errors import UserError
from collector.services import offline
from drivers.base import ConnectionLost, DriverError, MeasurementOverdue

CAMPAIGN = Path(__file__).parent / "data" / "campaign_small.csv"


def test_the_hierarchy_keeps_valueerror_catchers_working() -> None:
    assert UserError is InputError
    for cls in (InputError, DataError):
        assert issubclass(cls, LocalcalError) and issubclass(cls, ValueError)
    assert issubclass(DeviceError, LocalcalError) and not issubclass(DeviceError, ValueError)
    for cls in (DriverError, ConnectionLost, MeasurementOverdue):
        assert issubclass(cls, DeviceError) and issubclass(cls, RuntimeError)
    assert issubclass(KinematicsError, DataError) and issubclass(DegenerateCalibration, DataError)
    with pytest.raises(KinematicsError, match="no-such-robot"):
        RobotModel.load("no-such-robot")


def _import_raising(monkeypatch: pytest.MonkeyPatch, exc: BaseException) -> None:
    def load_data(*args: object, **kwargs: object) -> None:
        raise exc

    monkeypatch.setattr(offline, "load_data", load_data)


@pytest.mark.parametrize("exc", [InputError("plate.toml:3: holder 2 is missing"),
                                 DataError("only 2 poses (at least 3 needed)"),
                                 DeviceError("tracker: no answer within 5 s"),
                                 ConnectionLost("robot: connection lost\n after pose 7"),
                                 PermissionError(13, "Permission denied", "data.csv")],
                         ids=lambda e: type(e).__name__)
def test_a_known_failure_is_one_line_and_exit_2(exc: BaseException, monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    _import_raising(monkeypatch, exc)
    code, out, err = run(["import", str(CAMPAIGN), "--out", str(tmp_path / "n.csv")], capsys)
    assert code == 2
    assert err == f"localcal: error: {one_line(exc)}\n"
    assert "Traceback" not in err and cli.BUG_LINE not in err


@pytest.mark.parametrize("exc", [ValueError("operands could not be broadcast together with shapes (3,) (4,)"),
                                 KeyError("pos_rms_mm"), IndexError("index 7 is out of bounds")],
                         ids=lambda e: type(e).__name__)
def test_anything_else_is_a_bug_with_its_traceback(exc: BaseException, monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    _import_raising(monkeypatch, exc)
    code, out, err = run(["import", str(CAMPAIGN), "--out", str(tmp_path / "n.csv")], capsys)
    assert code == 1
    lines = err.strip().splitlines()
    assert lines[0] == "Traceback (most recent call last):"
    assert "in load_data" in err  # the frame that raised it, for the report
    assert lines[-2] == f"{type(exc).__name__}: {exc}"
    assert lines[-1] == f"localcal: {cli.BUG_LINE}"
    assert "issue tracker" in cli.BUG_LINE and "localcal: error:" not in err
    assert not (tmp_path / "n.csv").exists()


def test_a_real_bug_in_a_real_process_is_exit_1_with_the_bug_line(tmp_path: Path) -> None:
    # the console script's own path (no pytest around it): a ValueError from inside a command
    code = ("import sys; from collector import cli; from collector.services import offline\n"
            "def boom(*a, **k): raise ValueError('a bug, not the user')\n"
            "offline.load_data = boom\n"
            f"cli.main(['import', {str(CAMPAIGN)!r}, '--out', {str(tmp_path / 'n.csv')!r}])\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 1, p.stderr
    assert p.stderr.startswith("Traceback (most recent call last):")
    assert p.stderr.rstrip().endswith(cli.BUG_LINE)
    assert "ValueError: a bug, not the user" in p.stderr


def test_real_bad_input_is_still_one_line(tmp_path: Path) -> None:
    """A real InputError end to end (no monkeypatch): a table that is not JSON."""
    bad = tmp_path / "t.json"
    bad.write_text('{"schema_version": 1,')
    p = subprocess.run([sys.executable, "-m", "collector", "eval", str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and p.stderr.startswith("localcal: error: ")
    assert "invalid JSON" in p.stderr
