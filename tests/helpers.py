"""Small helpers shared by several test modules (pytest puts tests/ on sys.path)."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from collector.cli import main


def run(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    """main() as the console script runs it: exit code, stdout, stderr."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out = capsys.readouterr()
    return int(exc.value.code or 0), out.out, out.err


def dashboard(host: str, command: str) -> str:
    """One command on the (simulated) UR dashboard server, its one-line answer."""
    with socket.create_connection((host, 29999), timeout=5) as s:
        f = s.makefile("rw")
        f.readline()
        f.write(command + "\n")
        f.flush()
        return f.readline().strip()


def small_session(folder: Path) -> Path:
    """A finished campaign of 4 poses (1 target, 3 fiducials), 2 samples per SMR, on the fakes of a fresh
    default cell, in folder (created)."""
    import numpy as np

    from collector.campaign.runner import run_session
    from collector.services.demo import choose_targets, plan_for_targets
    from drivers.sim.cell import Cell, CellConfig

    cell = Cell(CellConfig.default())
    plan = plan_for_targets(cell.model, choose_targets(cell, 1, np.random.default_rng(2)), n_fiducials=3,
                            samples=2)
    assert run_session(folder, "fake", "fake", plan=plan, cell=cell).result.finished
    return folder

