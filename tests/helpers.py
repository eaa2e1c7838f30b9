"""Small helpers shared by several test modules (pytest puts tests/ on sys.path)."""

from __future__ import annotations

import signal
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest

from calib.plan import Plan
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



def write_targets(path: Path, plan: Plan) -> Path:
    """A targets CSV (target,q1_deg,...) of a plan's targets, at full precision: re-planning from it
    gives the same targets."""
    ids, q = plan.target_id, np.degrees(plan.target_q_rad)
    header = "target," + ",".join(f"q{i + 1}_deg" for i in range(q.shape[1]))
    rows = [f"{int(t)}," + ",".join(f"{v:.9f}" for v in row) for t, row in zip(ids, q, strict=True)]
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def stop_process(proc: subprocess.Popen) -> None:
    """SIGTERM a simulator process and reap it; SIGKILL if it has not ended within 10 s."""
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)
