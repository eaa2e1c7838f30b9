"""Small helpers shared by several test modules (pytest puts tests/ on sys.path)."""

from __future__ import annotations

import socket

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
