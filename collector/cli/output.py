"""What every command prints besides its tables: the --json document on stdout, warnings on stderr."""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from rich.console import Console

PIPED_WIDTH = 120  # columns of tables off a terminal (as collector.reporting.report.print_renderable)


def emit_json(obj: object) -> None:
    """The result as JSON on stdout (collector.services.offline.to_json: numpy arrays and floats as plain
    JSON), nothing else: scripts parse it."""
    from collector.services.offline import to_json  # imported here: `localcal --help` stays fast

    typer.echo(to_json(obj))


def warn(warnings: Iterable[str]) -> None:
    """Each warning as one `localcal: warning: ...` line on stderr."""
    for w in warnings:
        typer.echo(f"localcal: warning: {w}", err=True)


def readable_console() -> Console:
    """The console of a command's readable output on stdout. On a terminal: rich's own (the terminal's
    width, its wrapping). Off one (a pipe, a file, a CI log): tables PIPED_WIDTH columns wide (COLUMNS
    if set) and soft wrap, so that a long line stays one line for grep and a log reader instead of being
    hard-wrapped at rich's default of 80 columns."""
    from rich.console import Console  # imported here: `localcal --help` stays fast

    console = Console()
    if console.is_terminal:
        return console
    return Console(width=None if os.environ.get("COLUMNS", "").isdigit() else PIPED_WIDTH, soft_wrap=True)
