"""collector.cli.main as the console script: Ctrl-C, a closed or broken stdout, warnings, start-up cost.

Ctrl-C and stdout are real-process behaviour, so these run `python -c …` subprocesses (a few, each
bounded by a timeout); the SIGINT is a real signal sent by the process to itself inside a command.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from collector.cli import main

ROOT = Path(__file__).parent.parent
CAMPAIGN = ROOT / "tests" / "data" / "campaign_small.csv"
INTERRUPTED = "localcal: interrupted"


def python(code: str, **kw: object) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "LOCALCAL_DEBUG"}
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, timeout=60, capture_output=True,
                          text=True, **kw)


def test_ctrl_c_inside_a_command_is_one_line_and_exit_130() -> None:
    """typer turns KeyboardInterrupt into a silent exit code 130: main() must still say it."""
    code = (
        "import os, signal\n"
        "from collector import offline\n"
        "def interrupted(*a, **k):\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    raise AssertionError('SIGINT was not delivered')\n"
        "offline.load_data = interrupted\n"
        "from collector.cli import main\n"
        f"main(['eval', {str(CAMPAIGN)!r}, '--robot', 'ur10'])\n"
    )
    r = python(code)
    assert r.returncode == 130, r.stderr
    assert r.stderr.strip() == INTERRUPTED
    assert r.stdout == ""


def test_ctrl_c_in_process(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    from collector import offline

    def interrupted(*a: object, **k: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(offline, "load_data", interrupted)
    with pytest.raises(SystemExit) as exc:
        main(["eval", str(CAMPAIGN), "--robot", "ur10"])
    assert exc.value.code == 130
    assert capsys.readouterr().err.strip() == INTERRUPTED


def test_closed_stdout_is_an_error_not_a_lost_result(tmp_path: Path) -> None:
    """`localcal eval … >&-`: nothing could be printed, so nothing is done and the exit code says so."""
    code = f"from collector.cli import main; main(['eval', {str(CAMPAIGN)!r}, '--robot', 'ur10'])"
    r = subprocess.run(f"exec {sys.executable} -c \"{code}\" >&-", shell=True, cwd=ROOT, timeout=60,
                       capture_output=False, stderr=subprocess.PIPE, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("localcal: error: stdout is closed"), r.stderr


def test_broken_pipe_is_an_error_on_stderr() -> None:
    """`localcal eval … | head -c0`: the reader is gone; the error is on stderr, the exit code non-zero."""
    code = f"from collector.cli import main; main(['eval', {str(CAMPAIGN)!r}, '--robot', 'ur10', '--json'])"
    env = {k: v for k, v in os.environ.items() if k != "LOCALCAL_DEBUG"}
    p = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    p.stdout.close()  # the reader goes away before anything is written
    err = p.stderr.read()
    assert p.wait(timeout=60) == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "broken pipe" in lines[0] and lines[0].startswith("localcal: error:"), err


def test_numpy_warnings_do_not_reach_stderr(monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture,
                                            tmp_path: Path) -> None:
    """A RuntimeWarning inside a command (here a 0/0 forced into the import summary) is not shown."""
    import numpy as np

    from collector import report

    real = report.data_summary

    def noisy(poses: object) -> dict:
        np.array([0.0]) / np.array([0.0])
        return real(poses)

    monkeypatch.setattr(report, "data_summary", noisy)
    with pytest.raises(SystemExit) as exc:
        main(["import", str(CAMPAIGN), "-o", str(tmp_path / "n.csv"), "--json"])
    assert exc.value.code == 0
    assert "Warning" not in capfd.readouterr().err


def test_help_does_not_import_the_numerics() -> None:
    """`localcal --help` must stay fast: with every command registered, no numpy, scipy, pinocchio,
    matplotlib or mcap is imported (the commands import their services when they run). Its time is
    measured by the before-stop check and quoted in the README, not asserted here."""
    code = (
        "import sys\n"
        "from collector import cli\n"
        "cli._register()\n"
        "sys.argv = ['localcal', '--help']\n"
        "try:\n"
        "    cli.app()\n"
        "except SystemExit:\n"
        "    pass\n"
        "heavy = [m for m in ('numpy', 'scipy', 'pinocchio', 'matplotlib', 'mcap') if m in sys.modules]\n"
        "print('HEAVY=' + ','.join(heavy))\n"
    )
    r = python(code)
    assert r.returncode == 0, r.stderr
    assert "run" in r.stdout and "report" in r.stdout  # the help lists the commands
    assert r.stdout.strip().splitlines()[-1] == "HEAVY="
